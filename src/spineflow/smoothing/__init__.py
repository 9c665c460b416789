"""Vertebra smoothing: smoothing kernels, bounded fairing, contact selection, presets."""
