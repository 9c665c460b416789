"""Exact crossing tests between triangles of one mesh (world mm): an edge of one face
through the inside of another. Used by the QC self-intersection count and by the
relaxation's rescue step."""

from __future__ import annotations

import numpy as np


def segments_cross_triangles(
    s0: np.ndarray, s1: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, eps: float = 1e-9
) -> np.ndarray:
    """(k,) bool: segment s0-s1 crosses triangle abc at a point strictly inside both.

    Segments parallel to the triangle's plane never cross (coplanar contact is not counted).
    """
    normal = np.cross(b - a, c - a)
    d0 = np.einsum("ij,ij->i", normal, s0 - a)
    d1 = np.einsum("ij,ij->i", normal, s1 - a)
    scale = np.linalg.norm(normal, axis=1) * np.linalg.norm(s1 - s0, axis=1)
    crossing = (d0 * d1 < 0) & (np.abs(d0 - d1) > eps * scale)
    t = np.where(crossing, d0 / np.where(d0 - d1 == 0, 1.0, d0 - d1), 0.0)
    point = s0 + t[:, None] * (s1 - s0)
    area2 = np.einsum("ij,ij->i", normal, normal)
    area2 = np.where(area2 > 0, area2, np.inf)
    u = np.einsum("ij,ij->i", np.cross(b - point, c - point), normal) / area2
    v = np.einsum("ij,ij->i", np.cross(c - point, a - point), normal) / area2
    w = 1.0 - u - v
    return crossing & (u > eps) & (v > eps) & (w > eps) & (t > eps) & (t < 1 - eps)


def faces_intersect(
    vertices: np.ndarray, faces: np.ndarray, first: np.ndarray, second: np.ndarray
) -> np.ndarray:
    """(k,) bool: faces ``first[i]`` and ``second[i]`` cross (an edge through the other face).

    Edges at a vertex the two faces share are skipped, so faces meeting at a vertex or an edge
    only count when they fold through each other.
    """
    result = np.zeros(len(first), dtype=bool)
    for one, other in ((first, second), (second, first)):
        for k in range(3):
            start, end = faces[one, k], faces[one, (k + 1) % 3]
            shared = (start[:, None] == faces[other]).any(axis=1) | (end[:, None] == faces[other]).any(axis=1)
            test = ~shared & ~result
            if not test.any():
                continue
            index = np.flatnonzero(test)
            tri = faces[other[index]]
            result[index] |= segments_cross_triangles(
                vertices[start[index]],
                vertices[end[index]],
                vertices[tri[:, 0]],
                vertices[tri[:, 1]],
                vertices[tri[:, 2]],
            )
    return result


def faces_cross_surface(vertices: np.ndarray, faces: np.ndarray, rows: np.ndarray) -> bool:
    """Whether one of the faces ``rows`` (k,) of ``faces`` (m, 3) crosses another face of
    them (:func:`faces_intersect`; only pairs whose bounding boxes meet are tested).
    ``vertices`` (n, 3) float64, world mm."""
    corners = vertices[faces]
    low, high = corners.min(axis=1), corners.max(axis=1)
    for row in np.asarray(rows, dtype=np.int64).tolist():
        meet = np.all(low <= high[row], axis=1) & np.all(high >= low[row], axis=1)
        meet[row] = False
        others = np.flatnonzero(meet)
        if faces_intersect(vertices, faces, np.full(len(others), row), others).any():
            return True
    return False


def crossing_faces_mask(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: the faces of ``faces`` (m, 3) that cross another of them, world mm
    ``vertices`` (n, 3) (candidate pairs from
    :func:`spineflow.geometry._kernels.crossing_candidate_pairs`, then :func:`faces_intersect`)."""
    from ._kernels import crossing_candidate_pairs  # numba: compiled on first use

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    crossing = np.zeros(len(faces), dtype=bool)
    if len(faces) < 2:
        return crossing
    pairs = crossing_candidate_pairs(vertices, faces)
    if len(pairs):
        pairs = pairs[faces_intersect(vertices, faces, pairs[:, 0], pairs[:, 1])]
        crossing[pairs.ravel()] = True
    return crossing
