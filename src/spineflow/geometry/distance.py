"""Point-to-surface queries on triangle meshes in world millimetres.

Every distance query of spineflow goes through :class:`SurfaceIndex` (an open3d
raycasting scene, a KD-tree and the bounding box of one mesh, each built at first use)
and the functions here, so one mesh's search structures are shared by all its queries.
Points are (k, 3) float arrays in world mm; open3d computes in float32.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ..io.ply import SurfaceMesh
from ._open3d import open3d

if TYPE_CHECKING:  # open3d and scipy.spatial are imported where an index is built
    from open3d.t.geometry import RaycastingScene as Scene
    from scipy.spatial import cKDTree

BOX_MARGIN_MM = 1e-3  # bounding boxes are widened by this (open3d's float32 rounding)


@dataclass(eq=False)
class SurfaceIndex:
    """Search structures of one mesh (world mm), each built at its first use, so every
    query against the mesh shares them (e.g. a disc's two vertebrae, a vertebra's two
    discs).

    Attributes
    ----------
    mesh : the indexed mesh.
    origin_mm : (3,) point subtracted from every coordinate before open3d's float32
        arithmetic (the mesh centroid keeps more digits; zero, the default, queries the
        world coordinates as they are).
    scene : open3d raycasting scene of ``mesh`` (shifted by ``origin_mm``).
    tree : ``scipy.spatial.cKDTree`` of ``mesh.vertices``.
    lower_mm, upper_mm : (3,) corners of the bounding box.
    """

    mesh: SurfaceMesh
    origin_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @cached_property
    def scene(self) -> "Scene":
        o3d = open3d()

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(self.query_points(self.mesh.vertices)),
            o3d.core.Tensor(np.ascontiguousarray(self.mesh.faces, dtype=np.uint32)),
        )
        return scene

    @cached_property
    def tree(self) -> "cKDTree":
        from scipy.spatial import cKDTree

        return cKDTree(self.mesh.vertices)

    @cached_property
    def lower_mm(self) -> np.ndarray:
        return self.mesh.vertices.min(axis=0)

    @cached_property
    def upper_mm(self) -> np.ndarray:
        return self.mesh.vertices.max(axis=0)

    def query_points(self, points: np.ndarray) -> np.ndarray:
        """(k, 3) float32 ``points`` (world mm) in the scene's frame."""
        return np.ascontiguousarray(np.asarray(points, dtype=np.float64) - self.origin_mm, dtype=np.float32)

    def in_query_box(self, query: np.ndarray) -> np.ndarray:
        """(k,) bool: scene-frame ``query`` points (from :meth:`query_points`) within
        :data:`BOX_MARGIN_MM` of the bounding box; only these can be inside the mesh."""
        return in_box(
            query,
            self.lower_mm - self.origin_mm - BOX_MARGIN_MM,
            self.upper_mm - self.origin_mm + BOX_MARGIN_MM,
        )


def as_index(surface: SurfaceMesh | SurfaceIndex) -> SurfaceIndex:
    """``surface`` itself if it is an index, else a new :class:`SurfaceIndex` of it."""
    return surface if isinstance(surface, SurfaceIndex) else SurfaceIndex(surface)


def in_box(points: np.ndarray, lower_mm: np.ndarray, upper_mm: np.ndarray) -> np.ndarray:
    """(k,) bool: ``lower_mm <= point <= upper_mm`` on every axis, for ``points`` (k, 3).

    A NaN coordinate is never inside."""
    inside = np.ones(len(points), dtype=bool)
    for axis in range(3):  # column by column: numpy reduces (k, 3) along axis 1 slowly
        inside &= (points[:, axis] >= lower_mm[axis]) & (points[:, axis] <= upper_mm[axis])
    return inside


def in_bounding_box(
    points: np.ndarray, surface: SurfaceMesh | SurfaceIndex, margin_mm: float = BOX_MARGIN_MM
) -> np.ndarray:
    """(k,) bool: ``points`` (k, 3) within ``margin_mm`` of the bounding box of ``surface``;
    only these can be inside it."""
    index = as_index(surface)
    return in_box(points, index.lower_mm - margin_mm, index.upper_mm + margin_mm)


def box_distance(points: np.ndarray, surface: SurfaceMesh | SurfaceIndex) -> np.ndarray:
    """(k,) distance in mm from ``points`` (k, 3) to the bounding box of ``surface`` (0
    inside): a lower bound of the distance to its surface."""
    index = as_index(surface)
    low, high = index.lower_mm, index.upper_mm
    return np.linalg.norm(np.maximum(np.maximum(low - points, 0.0), points - high), axis=1)


def surface_distance(
    points: np.ndarray, surface: SurfaceMesh | SurfaceIndex, signed: bool = False
) -> np.ndarray:
    """(k,) point-to-surface distance in mm from ``points`` (k, 3) to ``surface``.

    With ``signed``, points inside the (closed) mesh get negative values (open3d's ray-
    parity test, 3 rays voted). Open3d's signed distance is its unsigned one with the sign
    of that vote, so each point is queried once: signed inside the bounding box (widened by
    :data:`BOX_MARGIN_MM`), unsigned outside it. Pass a :class:`SurfaceIndex` to reuse
    its scene across calls.
    """
    o3d = open3d()

    if len(points) == 0:
        return np.zeros(0)
    index = as_index(surface)
    query = index.query_points(points)
    if not signed:
        return index.scene.compute_distance(o3d.core.Tensor(query)).numpy().astype(np.float64)
    boxed = index.in_query_box(query)
    distance = np.empty(len(query))
    for which, ask in (
        (~boxed, index.scene.compute_distance),
        (boxed, lambda p: index.scene.compute_signed_distance(p, nsamples=3)),
    ):
        if which.any():
            distance[which] = ask(o3d.core.Tensor(query[which])).numpy()
    return distance


def inside_depth(points: np.ndarray, surface: SurfaceMesh | SurfaceIndex) -> np.ndarray:
    """(k,) depth in mm of ``points`` (k, 3) inside the closed mesh; <= 0 outside (0 for
    points outside its bounding box, where no signed distance is asked)."""
    o3d = open3d()

    index = as_index(surface)
    query = index.query_points(points)
    depth = np.zeros(len(query))
    boxed = np.flatnonzero(index.in_query_box(query))
    if len(boxed):
        signed = index.scene.compute_signed_distance(o3d.core.Tensor(query[boxed]), nsamples=3)
        depth[boxed] = -signed.numpy().astype(np.float64)
    return depth


def closest_points(points: np.ndarray, surface: SurfaceMesh | SurfaceIndex) -> np.ndarray:
    """(k, 3) closest surface points in world mm to ``points`` (k, 3)."""
    o3d = open3d()

    index = as_index(surface)
    answer = index.scene.compute_closest_points(o3d.core.Tensor(index.query_points(points)))
    return answer["points"].numpy().astype(np.float64) + index.origin_mm


def nearest_surface_vertex(
    points: np.ndarray, surface: SurfaceMesh | SurfaceIndex
) -> tuple[np.ndarray, np.ndarray]:
    """Distance (k,) in mm from ``points`` (k, 3) to the surface, and index (k,) of the
    corner of the nearest triangle closest to the nearest surface point."""
    o3d = open3d()

    index = as_index(surface)
    answer = index.scene.compute_closest_points(o3d.core.Tensor(index.query_points(points)))
    nearest = answer["points"].numpy().astype(np.float64) + index.origin_mm
    triangle = answer["primitive_ids"].numpy().astype(np.int64)
    uv = answer["primitive_uvs"].numpy().astype(np.float64)
    weights = np.column_stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]])
    vertex = index.mesh.faces[triangle, np.argmax(weights, axis=1)]
    return np.linalg.norm(nearest - points, axis=1), vertex
