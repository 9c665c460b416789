"""Synthetic spines with ground truth and the fidelity scoring used by tests and benchmarks."""
