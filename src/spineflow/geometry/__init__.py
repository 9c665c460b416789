"""Triangle-mesh kernels in world mm shared by every step (measures, distances)."""
