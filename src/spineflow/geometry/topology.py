"""Connectivity of triangle meshes: edges, adjacency, closedness and orientation.

``faces`` are (m, 3) int vertex indices, counter-clockwise from outside; nothing here
looks at coordinates except :func:`merged_edge_counts`, which merges coincident ones.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from .coincidence import coordinate_groups

if TYPE_CHECKING:  # scipy.sparse is imported where it is used: the mesh job has no use for it
    import scipy.sparse as sp


def face_edge_counts(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric (n, n) CSR: entry (a, b) counts the faces that hold the edge a-b."""
    import scipy.sparse as sp

    faces = np.asarray(faces, dtype=np.int64)
    start, end = faces.ravel(), faces[:, [1, 2, 0]].ravel()
    return sp.csr_matrix(
        (np.ones(2 * len(start)), (np.concatenate([start, end]), np.concatenate([end, start]))),
        shape=(n_vertices, n_vertices),
    )  # duplicate face edges add up


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency (n, n) of a triangle mesh, as CSR."""
    adjacency = face_edge_counts(faces, n_vertices)
    adjacency.data[:] = 1.0
    return adjacency


def topology_counts(faces: np.ndarray, n_vertices: int | None = None) -> dict[str, int | bool]:
    """Edge and vertex topology of a triangle mesh, in O(m log m) (compiled:
    :func:`spineflow.geometry._kernels.topology_numbers`).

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
    from ._kernels import topology_numbers  # numba: compiled on first use

    n = int(faces.max()) + 1 if n_vertices is None else int(n_vertices)
    key = face_edge_keys(faces, n).T.ravel()  # edge k of face f at k m + f
    boundary, nonmanifold, inconsistent, nonmanifold_vertices, components = (
        int(count) for count in topology_numbers(np.ascontiguousarray(faces), n, key, np.argsort(key))
    )
    return {
        "boundary_edges": boundary,
        "nonmanifold_edges": nonmanifold,
        "inconsistent_edges": inconsistent,
        "nonmanifold_vertices": nonmanifold_vertices,
        "components": components,
        "watertight": boundary == 0 and nonmanifold == 0,
        "manifold": nonmanifold == 0 and nonmanifold_vertices == 0 and inconsistent == 0,
    }


def merged_edge_counts(vertices: np.ndarray, faces: np.ndarray) -> tuple[int, int]:
    """(boundary, non-manifold) edge counts after merging vertices with equal coordinates.

    This is what a finite-element tool sees after merging nodes: collapsed triangles
    (two corners at one point) are dropped, and the rest must still close.
    """
    merged = coordinate_groups(vertices)[0][faces]
    keep = (merged[:, 0] != merged[:, 1]) & (merged[:, 1] != merged[:, 2]) & (merged[:, 2] != merged[:, 0])
    merged = merged[keep]
    edges = np.sort(np.concatenate([merged[:, [0, 1]], merged[:, [1, 2]], merged[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges[:, 0] * (int(merged.max(initial=0)) + 1) + edges[:, 1], return_counts=True)
    return int((counts == 1).sum()), int((counts > 2).sum())


def face_keys(faces: np.ndarray, n: int) -> np.ndarray:
    """One int64 per triangle, independent of corner order and orientation."""
    ordered = np.sort(np.asarray(faces, dtype=np.int64), axis=1)
    return (ordered[:, 0] * n + ordered[:, 1]) * n + ordered[:, 2]


def in_sorted(values: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """(k,) bool: which of ``values`` (k,) occur in the sorted 1-D ``pool``."""
    if len(pool) == 0:
        return np.zeros(len(values), dtype=bool)
    return pool[np.minimum(np.searchsorted(pool, values), len(pool) - 1)] == values


def closed_and_oriented(faces: np.ndarray) -> bool:
    """Every edge in exactly two faces, once in each direction."""
    size = int(faces.max()) + 1
    start, end = faces.ravel(), faces[:, [1, 2, 0]].ravel()
    # stable: merge sort, faster than quicksort on the sorted runs that face lists have
    directed = np.sort(start * size + end, kind="stable")
    # each directed edge once, none from a vertex to itself, and the reversed edges the same set
    return bool(
        np.all(directed[1:] != directed[:-1])
        and np.all(start != end)
        and np.array_equal(np.sort(end * size + start, kind="stable"), directed)
    )


def face_edge_keys(faces: np.ndarray, size: int) -> np.ndarray:
    """(m, 3) undirected edge keys of each face's edges (01, 12, 20), vertex numbers below
    ``size``."""
    a = faces[:, [0, 1, 2]]
    b = faces[:, [1, 2, 0]]
    return np.minimum(a, b) * size + np.maximum(a, b)


def edge_neighbour_faces(faces: np.ndarray) -> np.ndarray:
    """(m, 3) int64: for each face (m, 3) the face across each of its edges (01, 12, 20);
    -1 where the edge has no other face or more than one (open or non-manifold)."""
    faces = np.asarray(faces, dtype=np.int64)
    m = len(faces)
    neighbours = np.full((m, 3), -1, dtype=np.int64)
    if not m:
        return neighbours
    keys = face_edge_keys(faces, int(faces.max()) + 1).ravel()
    order = np.argsort(keys, kind="stable")
    ordered = keys[order]
    first = np.r_[True, ordered[1:] != ordered[:-1]]
    count = np.diff(np.r_[np.flatnonzero(first), len(ordered)])
    start = np.flatnonzero(first)[count == 2]  # edges with exactly two faces
    one, other = order[start], order[start + 1]
    neighbours.ravel()[one] = other // 3
    neighbours.ravel()[other] = one // 3
    return neighbours


def flip_edges_to_contain(
    faces: np.ndarray,
    targets: np.ndarray,
    size: int,
    allow: Callable[[np.ndarray, int, int], bool] | None = None,
) -> tuple[np.ndarray, int, int]:
    """Flip edges of ``faces`` (m, 3) so that they contain the triangles ``targets`` (k, 3).

    For each target, two faces sharing an edge whose quad holds the target's three corners
    are flipped to the quad's other diagonal when one of the two new faces is the target
    and the new diagonal is not an edge yet (vertex numbers below ``size``). ``allow``,
    when given, is asked ``allow(faces, i, j)`` with the flip made in ``faces`` (rows ``i``
    and ``j`` the new faces); a flip it refuses is undone. Returns (faces, flips made,
    flips refused). The FE assembly makes a vertebra contain the disc's triangles of their
    contact patch this way, and the relaxation checks the faces it will get."""
    faces = faces.copy()
    flips = refused = 0
    for target in targets.tolist():
        want = tuple(sorted(target))
        around = np.flatnonzero(np.isin(faces, target).sum(axis=1) >= 2)
        done = False
        for i in around.tolist():
            for j in around.tolist():
                if j <= i or done:
                    continue
                f1, f2 = faces[i].tolist(), faces[j].tolist()
                common = set(f1) & set(f2)
                if len(common) != 2:
                    continue
                k = f1.index(next(x for x in f1 if x not in common))
                u, v, w1 = f1[(k + 1) % 3], f1[(k + 2) % 3], f1[k]
                if (v, u) not in ((f2[0], f2[1]), (f2[1], f2[2]), (f2[2], f2[0])):
                    continue
                w2 = next(x for x in f2 if x not in common)
                new1, new2 = (w1, u, w2), (w2, v, w1)
                if want not in (tuple(sorted(new1)), tuple(sorted(new2))):
                    continue
                edges = face_edge_keys(faces, size).ravel()
                if min(w1, w2) * size + max(w1, w2) in edges:
                    continue
                faces[i], faces[j] = new1, new2
                done = True
                if allow is not None and not allow(faces, i, j):
                    faces[i], faces[j] = f1, f2
                    refused += 1
                else:
                    flips += 1
    return faces, flips, refused
