"""Mesh smoothing filters on vertex arrays in world millimetres.

Each filter is one short function over ``vertices`` (n, 3) float64 and a uniform
vertex adjacency built once per mesh by :func:`vertex_adjacency` and passed in.
Filters never change the faces, so vertex ``i`` before is vertex ``i`` after.
Pinned vertices (``movable`` false) are left bit-identical.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency (n, n) of a triangle mesh, as CSR."""
    faces = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    adjacency.data[:] = 1.0
    return adjacency


def uniform_laplacian(adjacency: sp.csr_matrix, among: np.ndarray | None = None) -> sp.csr_matrix:
    """Row-normalised averaging operator ``M`` so that ``M @ v`` is the mean of the neighbours.

    With ``among`` (bool (n,)), each vertex averages only over its neighbours in ``among``;
    a vertex with no such neighbour maps to itself.
    """
    matrix = adjacency
    if among is not None:
        matrix = adjacency @ sp.diags(among.astype(np.float64))
    degree = np.asarray(matrix.sum(axis=1)).ravel()
    lonely = degree == 0
    scale = np.where(lonely, 0.0, 1.0 / np.maximum(degree, 1.0))
    return (sp.diags(scale) @ matrix + sp.diags(lonely.astype(np.float64))).tocsr()


def laplace_smooth(vertices: np.ndarray, average: sp.csr_matrix, lamb: float, iterations: int,
                   movable: np.ndarray | None = None) -> np.ndarray:
    """Uniform Laplace: ``v += lamb * (mean of neighbours - v)``, ``iterations`` times.

    ``average`` is from :func:`uniform_laplacian`; vertices with ``movable`` false stay
    bit-identical. Returns new vertices (n, 3), world mm.
    """
    smoothed = np.array(vertices, dtype=np.float64, copy=True)
    index = None if movable is None else np.flatnonzero(movable)
    for _ in range(iterations):
        step = average @ smoothed - smoothed
        if index is None:
            smoothed += lamb * step
        else:
            smoothed[index] += lamb * step[index]
    return smoothed


def taubin_smooth(vertices: np.ndarray, average: sp.csr_matrix, lamb: float, mu: float,
                  iterations: int, movable: np.ndarray | None = None) -> np.ndarray:
    """Taubin lambda|mu smoothing (``lamb`` > 0, ``mu`` < -``lamb``), uniform weights.

    One iteration is a shrinking step with ``lamb`` and an inflating step with ``mu``,
    as MeshLab's ``apply_coord_taubin_smoothing``. Vertices with ``movable`` false stay
    bit-identical. Returns new vertices (n, 3), world mm.
    """
    smoothed = np.array(vertices, dtype=np.float64, copy=True)
    index = None if movable is None else np.flatnonzero(movable)
    for _ in range(iterations):
        for factor in (lamb, mu):
            step = average @ smoothed - smoothed
            if index is None:
                smoothed += factor * step
            else:
                smoothed[index] += factor * step[index]
    return smoothed


def hc_laplace_smooth(vertices: np.ndarray, faces: np.ndarray, iterations: int = 10) -> np.ndarray:
    """HC Laplace (Vollmer et al.) by pymeshlab, ``iterations`` calls of one step each.

    The paper's conventional baseline is 10 iterations. Returns new vertices (n, 3), mm.
    """
    import pymeshlab

    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, dtype=np.float64),
                                     face_matrix=np.asarray(faces, dtype=np.int32)))
    for _ in range(iterations):
        mesh_set.apply_coord_hc_laplacian_smoothing()
    result = mesh_set.current_mesh()
    if result.vertex_number() != len(vertices):
        raise RuntimeError("pymeshlab changed the vertex count during HC Laplace smoothing")
    return np.asarray(result.vertex_matrix(), dtype=np.float64)
