"""Basic triangle-mesh geometry in world millimetres, shared by every module.

``vertices`` (n, 3) float64 in mm, ``faces`` (m, 3) int, counter-clockwise from outside.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ..io.ply import SurfaceMesh

if TYPE_CHECKING:  # open3d and scipy.spatial are imported where an index is built
    from open3d.t.geometry import RaycastingScene as Scene
    from scipy.spatial import cKDTree


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) unnormalised face normals (cross products; length = 2 x area, mm^2)."""
    corners = vertices[faces]
    return np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) triangle areas in mm^2."""
    return 0.5 * np.linalg.norm(face_normals(vertices, faces), axis=1)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume in mm^3 by the divergence theorem; positive for outward faces."""
    corners = vertices[faces]
    return float(np.einsum("ij,ij->", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) / 6.0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray,
                   per_face: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals; zero for a vertex without area.

    ``per_face`` is ``face_normals(vertices, faces)`` when already computed."""
    per_face = face_normals(vertices, faces) if per_face is None else per_face
    corners = np.asarray(faces).ravel()
    normals = np.column_stack([np.bincount(corners, weights=np.repeat(per_face[:, axis], 3),
                                           minlength=len(vertices)) for axis in range(3)])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def flipped_face_mask(reference_vertices: np.ndarray, vertices: np.ndarray,
                      faces: np.ndarray) -> np.ndarray:
    """(m,) bool: faces whose normal points against the same face's normal at the reference
    positions (e.g. smoothed against raw; same ``faces``). Zero-area faces do not count."""
    return np.einsum("ij,ij->i", face_normals(vertices, faces),
                     face_normals(reference_vertices, faces)) < 0


def surface_scene(mesh: SurfaceMesh) -> "Scene":
    """An open3d raycasting scene of one mesh (world mm), to reuse for many queries."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    return scene


def surface_distance(points: np.ndarray, surface: "SurfaceMesh | Scene") -> np.ndarray:
    """(k,) unsigned point-to-surface distance in mm from ``points`` (k, 3) to ``surface``
    (a mesh, or its scene from :func:`surface_scene` to reuse)."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0)
    scene = surface_scene(surface) if isinstance(surface, SurfaceMesh) else surface
    query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64)


@dataclass(eq=False)
class SurfaceIndex:
    """Search structures of one mesh (world mm), each built at its first use, so every
    query against the mesh shares them (e.g. a disc's two vertebrae, a vertebra's two
    discs).

    Attributes
    ----------
    mesh : the indexed mesh.
    scene : open3d raycasting scene of ``mesh`` (:func:`surface_scene`).
    tree : ``scipy.spatial.cKDTree`` of ``mesh.vertices``.
    lower_mm, upper_mm : (3,) corners of the bounding box.
    """

    mesh: SurfaceMesh

    @cached_property
    def scene(self) -> "Scene":
        return surface_scene(self.mesh)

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
