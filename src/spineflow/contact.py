"""Endplate contact selection: vertebra vertices close to an adjacent disc surface.

Distances are point-to-surface (open3d ``RaycastingScene``, float32 queries), not
vertex-to-vertex: on marching-cubes meshes the two differ by up to ~0.2 mm.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import open3d as o3d

from .geometry import surface_distance
from .mesh import SurfaceMesh

Scene = o3d.t.geometry.RaycastingScene
TOLERANCE_MM = 1e-5  # float32 rounding of the distance query at spine coordinates


def contact_mask(vertices: np.ndarray, discs: Sequence[SurfaceMesh | Scene],
                 threshold_mm: float) -> np.ndarray:
    """Endplate contact vertices: within ``threshold_mm`` of any of ``discs``.

    Parameters
    ----------
    vertices : (n, 3) float64, the vertebra's vertices, world mm.
    discs : the adjacent disc meshes (above and below), or their scenes from
        :func:`spineflow.geometry.surface_scene` (build each once and pass it to both of its vertebrae).
    threshold_mm : the level's contact threshold (mm), inclusive (up to float32
        rounding, :data:`TOLERANCE_MM`).

    Returns
    -------
    (n,) bool, True for contact vertices; all False without discs.
    """
    if threshold_mm < 0:
        raise ValueError(f"threshold_mm must be >= 0, got {threshold_mm}")
    selected = np.zeros(len(vertices), dtype=bool)
    for disc in discs:
        selected |= surface_distance(vertices, disc) <= threshold_mm + TOLERANCE_MM
    return selected
