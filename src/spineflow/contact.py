"""Endplate contact selection: vertebra vertices close to an adjacent disc surface.

Distances are point-to-surface (open3d ``RaycastingScene``, float32 queries), not
vertex-to-vertex: on marching-cubes meshes the two differ by up to ~0.2 mm.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import open3d as o3d

from .mesh import SurfaceMesh

Scene = o3d.t.geometry.RaycastingScene
TOLERANCE_MM = 1e-5  # float32 rounding of the distance query at spine coordinates


def surface_scene(mesh: SurfaceMesh) -> Scene:
    """A raycasting scene of one closed mesh (world mm), to reuse for many queries."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    return scene


def surface_distance(points: np.ndarray, surface: SurfaceMesh | Scene) -> np.ndarray:
    """Unsigned distance (mm) of ``points`` (n, 3) to ``surface``'s triangles, shape (n,)."""
    scene = surface if isinstance(surface, Scene) else surface_scene(surface)
    if len(points) == 0:
        return np.zeros(0)
    query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64)


def contact_mask(vertices: np.ndarray, discs: Sequence[SurfaceMesh | Scene],
                 threshold_mm: float) -> np.ndarray:
    """Endplate contact vertices: within ``threshold_mm`` of any of ``discs``.

    Parameters
    ----------
    vertices : (n, 3) float64, the vertebra's vertices, world mm.
    discs : the adjacent disc meshes (above and below), or their scenes from
        :func:`surface_scene` (build each once and pass it to both of its vertebrae).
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
