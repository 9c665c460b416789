"""Vertebra smoothing: smoothing kernels, bounded fairing, tangential relaxation (the
quality step), contact selection, presets."""
