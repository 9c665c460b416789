"""The QC kernels as they were before the compiled ones (main 9a08ed3 / 883f6b8; the per-face
triangle quality and the topology counts of main 03f5ee5), verbatim.

Kept only as the reference the compiled kernels are compared against (tests/test_qc_kernels.py);
the package never imports this file.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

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


def face_angle_quality(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m,) smallest angle in degrees and (m,) aspect ratio of every face, as
    ``spineflow.qc.metrics.triangle_quality`` computed them with numpy (03f5ee5)."""
    corners = vertices[faces]
    edges = [corners[:, (k + 1) % 3] - corners[:, k] for k in range(3)]
    lengths = np.stack([np.linalg.norm(edges[(k + 1) % 3], axis=1) for k in range(3)], axis=1)
    angles = []
    for k in range(3):
        before = edges[(k + 2) % 3]
        cross = np.cross(edges[k], before)
        angles.append(np.arctan2(np.linalg.norm(cross, axis=1), -np.einsum("ij,ij->i", edges[k], before)))
    min_angle = np.degrees(np.minimum(np.minimum(angles[0], angles[1]), angles[2]))
    a, b, c = lengths.T
    s = 0.5 * (a + b + c)
    area = np.sqrt(np.clip(s * (s - a) * (s - b) * (s - c), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = (a * b * c) * s / (8.0 * area * area)
    return min_angle, np.where(area > 0, aspect, np.inf)


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """(3m, 2) directed edges a->b of every face, in face order (face i gives rows i, m+i, 2m+i)."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def topology_counts(faces: np.ndarray, n_vertices: int | None = None) -> dict[str, int | bool]:
    """Edge and vertex topology of a triangle mesh, in O(m log m).

    Parameters
    ----------
    faces : (m, 3) int vertex indices.
    n_vertices : number of vertices (default: ``faces.max() + 1``).

    Returns
    -------
    dict with ``boundary_edges`` (edges of one face), ``nonmanifold_edges`` (edges of more
    than two faces), ``inconsistent_edges`` (two-face edges traversed in the same direction
    by both), ``nonmanifold_vertices`` (vertices whose incident faces form more than one
    edge-connected fan), ``components`` (edge-connected face components), ``watertight``
    (no boundary or non-manifold edge) and ``manifold`` (no non-manifold edge or vertex, and
    consistently oriented).
    """
    faces = np.asarray(faces, dtype=np.int64)
    m = len(faces)
    if m == 0:
        return {
            "boundary_edges": 0,
            "nonmanifold_edges": 0,
            "inconsistent_edges": 0,
            "nonmanifold_vertices": 0,
            "components": 0,
            "watertight": False,
            "manifold": False,
        }
    n = int(faces.max()) + 1 if n_vertices is None else int(n_vertices)
    directed = directed_edges(faces)
    lo, hi = directed.min(axis=1), directed.max(axis=1)
    key = lo * n + hi
    order = np.argsort(key)
    sorted_key = key[order]
    starts = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    counts = np.diff(np.r_[starts, len(sorted_key)])
    boundary = int(np.sum(counts == 1))
    nonmanifold = int(np.sum(counts > 2))

    pair_starts = starts[counts == 2]
    first, second = order[pair_starts], order[pair_starts + 1]

    # Corners (face, vertex) joined across every two-face edge; a vertex whose corners fall
    # into more than one group is a pinch point (non-manifold vertex). A vertex repeated in a
    # face is that face's first corner with it.
    face_of = np.arange(3 * m) % m
    f1, f2 = face_of[first], face_of[second]
    k = np.stack(
        [
            np.zeros(m, dtype=np.int64),
            np.where(faces[:, 1] == faces[:, 0], 0, 1),
            np.where(faces[:, 2] == faces[:, 0], 0, np.where(faces[:, 2] == faces[:, 1], 1, 2)),
        ],
        axis=1,
    )
    corner = 3 * np.arange(m)[:, None] + k  # (m, 3) corner id of each face's vertex
    start_corner = corner.T.reshape(-1)  # of each directed edge's start (edge e of face e % m)
    end_corner = corner[:, [1, 2, 0]].T.reshape(-1)
    same_start = directed[first, 0] == directed[second, 0]
    links = np.concatenate(
        [
            np.stack(
                [start_corner[first], np.where(same_start, start_corner[second], end_corner[second])], axis=1
            ),
            np.stack(
                [end_corner[first], np.where(same_start, end_corner[second], start_corner[second])], axis=1
            ),
        ]
    )
    graph = sp.coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(3 * m, 3 * m))
    _, corner_group = connected_components(graph, directed=False)
    inconsistent = int(np.sum(same_start))
    # links join corners of one vertex, so every group (fan) belongs to one vertex
    vertex_of_group = np.empty(int(corner_group.max()) + 1, dtype=np.int64)
    vertex_of_group[corner_group] = faces.reshape(-1)
    fans_per_vertex = np.bincount(vertex_of_group, minlength=n)
    nonmanifold_vertices = int(np.sum(fans_per_vertex > 1))

    face_graph = sp.coo_matrix((np.ones(len(first)), (f1, f2)), shape=(m, m))
    components = int(connected_components(face_graph, directed=False)[0])
    return {
        "boundary_edges": boundary,
        "nonmanifold_edges": nonmanifold,
        "inconsistent_edges": inconsistent,
        "nonmanifold_vertices": nonmanifold_vertices,
        "components": components,
        "watertight": boundary == 0 and nonmanifold == 0,
        "manifold": nonmanifold == 0 and nonmanifold_vertices == 0 and inconsistent == 0,
    }
