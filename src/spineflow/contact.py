"""Endplate contact selection: vertebra vertices close to an adjacent disc surface.

Distances are point-to-surface (open3d ``RaycastingScene``, float32 queries), not
vertex-to-vertex: on marching-cubes meshes the two differ by up to ~0.2 mm. Only the
vertices inside the disc's bounding box grown by the threshold are queried: no other
vertex can be that close.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .geometry import surface_distance, surface_scene
from .mesh import SurfaceMesh

if TYPE_CHECKING:
    from .geometry import Scene

TOLERANCE_MM = 1e-5  # float32 rounding of the distance query at spine coordinates


@dataclass(frozen=True)
class SurfaceIndex:
    """A disc's raycasting scene and bounding box (world mm), built once and queried by
    both of its vertebrae."""

    scene: "Scene"
    lower_mm: np.ndarray  # (3,)
    upper_mm: np.ndarray  # (3,)


def surface_index(mesh: SurfaceMesh) -> SurfaceIndex:
    """The :class:`SurfaceIndex` of one mesh."""
    return SurfaceIndex(surface_scene(mesh), mesh.vertices.min(axis=0), mesh.vertices.max(axis=0))


def contact_mask(vertices: np.ndarray, discs: Sequence[SurfaceMesh | SurfaceIndex],
                 threshold_mm: float) -> np.ndarray:
    """Endplate contact vertices: within ``threshold_mm`` of any of ``discs``.

    Parameters
    ----------
    vertices : (n, 3) float64, the vertebra's vertices, world mm.
    discs : the adjacent disc meshes (above and below), or their indexes from
        :func:`surface_index` (build each once and pass it to both of its vertebrae).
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
        index = surface_index(disc) if isinstance(disc, SurfaceMesh) else disc
        near = np.flatnonzero(np.all((vertices >= index.lower_mm - reach)
                                     & (vertices <= index.upper_mm + reach), axis=1))
        selected[near[surface_distance(vertices[near], index.scene) <= reach]] = True
    return selected
