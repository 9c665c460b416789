"""Endplate contact selection: vertebra vertices close to an adjacent disc surface.

Distances are point-to-surface (open3d ``RaycastingScene``, float32 queries), not
vertex-to-vertex: on marching-cubes meshes the two differ by up to ~0.2 mm. Only the
vertices inside the disc's bounding box grown by the threshold are queried: no other
vertex can be that close.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..geometry.distance import SurfaceIndex, surface_distance
from ..io.ply import SurfaceMesh

TOLERANCE_MM = 1e-5  # float32 rounding of the distance query at spine coordinates


def contact_mask(
    vertices: np.ndarray, discs: Sequence[SurfaceMesh | SurfaceIndex], threshold_mm: float
) -> np.ndarray:
    """Endplate contact vertices: within ``threshold_mm`` of any of ``discs``.

    Parameters
    ----------
    vertices : (n, 3) float64, the vertebra's vertices, world mm.
    discs : the adjacent disc meshes (above and below), or their
        :class:`spineflow.geometry.distance.SurfaceIndex` (one per disc, shared by its vertebrae).
    threshold_mm : the level's contact threshold (mm), inclusive (up to float32
        rounding, :data:`TOLERANCE_MM`).

    Returns
    -------
    (n,) bool, True for contact vertices; all False without discs.
    """
    if threshold_mm < 0:
        raise ValueError(f"threshold_mm must be >= 0, got {threshold_mm}")
    selected = np.zeros(len(vertices), dtype=bool)
    reach = threshold_mm + TOLERANCE_MM
    for disc in discs:
        index = SurfaceIndex(disc) if isinstance(disc, SurfaceMesh) else disc
        near = np.flatnonzero(
            np.all((vertices >= index.lower_mm - reach) & (vertices <= index.upper_mm + reach), axis=1)
        )
        selected[near[surface_distance(vertices[near], index) <= reach]] = True
    return selected
