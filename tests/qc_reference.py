"""The QC kernels as they were before the compiled ones (main 9a08ed3 / 883f6b8), verbatim.

Kept only as the reference the compiled kernels are compared against (tests/test_qc_kernels.py);
the package never imports this file.
"""

from __future__ import annotations

import numpy as np

from spineflow.geometry.measures import vertex_normals
from spineflow.qc.curvature import _tangent_frames, ring_neighbourhood


def mean_curvature(
    vertices: np.ndarray,
    faces: np.ndarray,
    rings: int = 2,
    neighbourhood: tuple[np.ndarray, np.ndarray] | None = None,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """spineflow.qc.curvature.mean_curvature before numba (vectorised numpy)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    neighbour, counts = ring_neighbourhood(faces, n, rings) if neighbourhood is None else neighbourhood
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    if normals is None:
        normals = vertex_normals(vertices, faces)
    tangent_u, tangent_v = _tangent_frames(normals)

    def per_pair(values: np.ndarray) -> np.ndarray:  # values of each pair's owner vertex
        return np.repeat(values, counts, axis=0)

    offset = np.take(vertices, neighbour, axis=0) - per_pair(vertices)
    u = np.einsum("ij,ij->i", offset, per_pair(tangent_u))
    v = np.einsum("ij,ij->i", offset, per_pair(tangent_v))
    w = np.einsum("ij,ij->i", offset, per_pair(normals))
    basis = (u * u, u * v, v * v, u, v)
    # normal equations per vertex, summed over its neighbours (contiguous in CSR order)
    starts = np.minimum(first, max(len(neighbour) - 1, 0))
    lonely = counts == 0

    def per_vertex(values: np.ndarray) -> np.ndarray:
        if len(values) == 0:
            return np.zeros(n)
        total = np.add.reduceat(values, starts)
        total[lonely] = 0.0
        return total

    normal_matrix = np.zeros((n, 5, 5))
    right = np.zeros((n, 5))
    for row in range(5):
        right[:, row] = per_vertex(basis[row] * w)
        for col in range(row, 5):
            total = per_vertex(basis[row] * basis[col])
            normal_matrix[:, row, col] = total
            normal_matrix[:, col, row] = total
    scale = np.trace(normal_matrix, axis1=1, axis2=2)
    usable = (counts >= 5) & (scale > 0) & (np.linalg.norm(normals, axis=1) > 0)
    ridge = 1e-12 * np.maximum(scale, 1e-300)
    normal_matrix[:, range(5), range(5)] += ridge[:, None]
    curvature = np.full(n, np.nan)
    if usable.any():
        coefficients = np.linalg.solve(normal_matrix[usable], right[usable][:, :, None])[:, :, 0]
        a, b, c, d, e = coefficients.T
        numerator = (1 + e * e) * a - d * e * b + (1 + d * d) * c
        curvature[usable] = -numerator / (1 + d * d + e * e) ** 1.5
    return curvature


def _segments_cross_triangles(s0, s1, a, b, c, eps: float = 1e-9) -> np.ndarray:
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


def _faces_intersect(vertices, faces, first, second) -> np.ndarray:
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
            result[index] |= _segments_cross_triangles(
                vertices[start[index]],
                vertices[end[index]],
                vertices[tri[:, 0]],
                vertices[tri[:, 1]],
                vertices[tri[:, 2]],
            )
    return result


def self_intersecting_faces(vertices: np.ndarray, faces: np.ndarray) -> int:
    """spineflow.qc.metrics.self_intersecting_faces before numba: pymeshlab's candidates,
    a KD-tree of their box centres, the exact edge-through-triangle test."""
    import pymeshlab
    from scipy.spatial import cKDTree

    if len(faces) == 0:
        return 0
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
    meshset.compute_selection_by_self_intersections_per_face()
    candidates = np.flatnonzero(meshset.current_mesh().face_selection_array())
    if len(candidates) < 2:
        return 0
    corners = vertices[faces[candidates]]
    low, high = corners.min(axis=1), corners.max(axis=1)
    centre, radius = 0.5 * (low + high), 0.5 * np.linalg.norm(high - low, axis=1)
    pairs = cKDTree(centre).query_pairs(2.0 * float(radius.max()) + 1e-9, output_type="ndarray")
    if len(pairs) == 0:
        return 0
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = np.all((low[i] <= high[j]) & (low[j] <= high[i]), axis=1)
    i, j = candidates[i[overlap]], candidates[j[overlap]]
    crossing = _faces_intersect(vertices, faces, i, j)
    return int(len(np.unique(np.concatenate([i[crossing], j[crossing]]))))
