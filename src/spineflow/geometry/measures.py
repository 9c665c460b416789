"""Measures of triangle meshes in world millimetres: normals, areas, volume, turned faces.

``vertices`` (n, 3) float64 in mm, ``faces`` (m, 3) int, counter-clockwise from outside.
Every comparison of a moved mesh with its reference takes the reference first.
"""

from __future__ import annotations

import numpy as np

ZERO_AREA_MM2 = 1e-10  # a triangle of at most this area counts as collapsed


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(k, 3) row-wise cross products of ``a`` and ``b`` (k, 3): the arithmetic of
    ``np.cross`` (``a1 b2 - a2 b1``, ...), so the same numbers, without its axis juggling."""
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return np.column_stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) unnormalised face normals (cross products; length = 2 x area, mm^2)."""
    faces = np.asarray(faces)
    first = vertices[faces[:, 0]]
    return cross_rows(vertices[faces[:, 1]] - first, vertices[faces[:, 2]] - first)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) triangle areas in mm^2."""
    return 0.5 * np.linalg.norm(face_normals(vertices, faces), axis=1)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume in mm^3 by the divergence theorem; positive for outward faces."""
    corners = vertices[faces]
    return float(np.einsum("ij,ij->", corners[:, 0], cross_rows(corners[:, 1], corners[:, 2])) / 6.0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, per_face: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals; zero for a vertex without area.

    ``per_face`` is ``face_normals(vertices, faces)`` when already computed."""
    per_face = face_normals(vertices, faces) if per_face is None else per_face
    corners = np.asarray(faces).ravel()
    normals = np.column_stack(
        [
            np.bincount(corners, weights=np.repeat(per_face[:, axis], 3), minlength=len(vertices))
            for axis in range(3)
        ]
    )
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def zero_area_mask(areas_mm2: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles of area (mm^2) at most :data:`ZERO_AREA_MM2`."""
    return np.asarray(areas_mm2) <= ZERO_AREA_MM2


def flipped_face_mask(
    reference_vertices: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    reference_normals: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """(m,) bool: faces whose normal points against the same face's normal at the reference
    positions (e.g. smoothed against raw; same ``faces``). Zero-area faces do not count.

    ``reference_normals`` / ``normals``: the (m, 3) :func:`face_normals` of either, when
    already computed."""
    if reference_normals is None:
        reference_normals = face_normals(reference_vertices, faces)
    if normals is None:
        normals = face_normals(vertices, faces)
    return np.einsum("ij,ij->i", normals, reference_normals) < 0


def turned_face_mask(
    reference_vertices: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    min_area_ratio: float = 0.0,
    reference_normals: np.ndarray | None = None,
) -> np.ndarray:
    """(m,) bool: faces turned over or collapsed against the reference positions.

    A face counts where ``dot(n_ref, n) <= min_area_ratio * |n_ref|^2`` (``n`` the area
    vectors): with 0, faces turned by 90 degrees or more and degenerate ones; with e.g.
    0.01 also faces whose area seen along the reference normal fell below 1 %.
    ``reference_normals`` (m, 3): the reference's :func:`face_normals`, if already computed.
    """
    if reference_normals is None:
        reference_normals = face_normals(reference_vertices, faces)
    return np.einsum(
        "ij,ij->i", reference_normals, face_normals(vertices, faces)
    ) <= min_area_ratio * np.einsum("ij,ij->i", reference_normals, reference_normals)


def smallest_angles(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """(m,) smallest corner angle of each face, degrees (0 for a degenerate face).

    The smallest angle is opposite the shortest side ``a``: ``sin A = |n| / (b c)``
    (``n`` the area vector, :func:`spineflow.geometry.face_normals`, if already computed).
    """
    corners = vertices[faces]
    normals = face_normals(vertices, faces) if normals is None else normals
    a, b, c = (
        np.einsum("ij,ij->i", d, d)
        for d in (corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 1], corners[:, 0] - corners[:, 2])
    )
    others = a * b * c / np.maximum(np.minimum(np.minimum(a, b), c), 1e-300)
    sine = np.linalg.norm(normals, axis=1) / np.sqrt(np.maximum(others, 1e-300))
    return np.degrees(np.arcsin(np.clip(sine, 0.0, 1.0)))
