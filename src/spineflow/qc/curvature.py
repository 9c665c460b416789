"""Mean curvature by quadric fitting, vectorised over all vertices (world mm, 1/mm).

For each vertex, the neighbours within ``rings`` edge rings are expressed in a local
frame (tangent u, v; outward normal w) and the height function
``w = a u^2 + b u v + c v^2 + d u + e v`` is fitted by least squares; the mean
curvature of that graph at the vertex is returned, positive where the surface is
convex (a sphere of radius R gives +1/R), negative where concave.

pymeshlab's 'Quadric Fitting' filter computes the same quantity but crashed
(``double free or corruption``) on raw marching-cubes meshes of the TPTBox CT sample
here, so spineflow fits the quadrics itself. The per-vertex normal equations are summed by a
compiled loop (:func:`spineflow.geometry._kernels.quadric_normal_equations`, numba) in the order the
earlier vectorised numpy code summed them, so the curvatures are the same to the bit.
"""

from __future__ import annotations

import numpy as np

from ..geometry.measures import cross_rows, vertex_normals
from ..geometry.topology import vertex_adjacency


def _tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per normal, (n, 3) each, completing a right-handed frame."""
    helper = np.where(np.abs(normals[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    first = cross_rows(normals, helper)
    first /= np.maximum(np.linalg.norm(first, axis=1, keepdims=True), 1e-300)
    return first, cross_rows(normals, first)


def ring_neighbourhood(faces: np.ndarray, n_vertices: int, rings: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The vertices within ``rings`` edge rings of every vertex (the vertex itself excluded).

    It depends on the faces only, so meshes sharing faces (raw, smoothed and conventional
    variants of one structure) can share it. The neighbours of each vertex come in the order
    of the rows of scipy's sparse product ``R = A; R = R + R @ A`` (``rings - 1`` times, A the
    vertex adjacency), the order the curvature sums follow; two rings (the QC's) come from the
    compiled :func:`spineflow.geometry._kernels.two_ring`, which lists them in that order.

    Parameters
    ----------
    faces : (m, 3) int vertex indices.
    n_vertices : number of vertices n.
    rings : neighbourhood size in edge rings.

    Returns
    -------
    neighbour : (p,) int, the neighbours of vertex 0, then of vertex 1, ... (CSR order).
    counts : (n,) int, neighbours per vertex.
    """
    faces = np.asarray(faces, dtype=np.int64)
    if rings == 2:
        from ..geometry._kernels import two_ring  # numba, imported by the stages that fit

        return two_ring(np.ascontiguousarray(faces), int(n_vertices))
    return sparse_ring_neighbourhood(faces, n_vertices, rings)


def sparse_ring_neighbourhood(
    faces: np.ndarray, n_vertices: int, rings: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ring_neighbourhood` by scipy's sparse products (any number of rings)."""
    faces = np.asarray(faces, dtype=np.int64)
    adjacency = vertex_adjacency(faces, n_vertices)
    reach = adjacency.copy()
    for _ in range(rings - 1):
        reach = reach + reach @ adjacency
    reach = reach.tocsr()
    rows = np.repeat(np.arange(n_vertices), np.diff(reach.indptr))
    off_diagonal = reach.indices != rows
    neighbour = reach.indices[off_diagonal]
    return neighbour, np.bincount(rows[off_diagonal], minlength=n_vertices)


def mean_curvature(
    vertices: np.ndarray,
    faces: np.ndarray,
    rings: int = 2,
    neighbourhood: tuple[np.ndarray, np.ndarray] | None = None,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """Mean curvature (1/mm) at every vertex by quadric fitting over ``rings`` edge rings.

    Parameters
    ----------
    vertices : (n, 3) float64, world mm.
    faces : (m, 3) int, outward (counter-clockwise from outside).
    rings : neighbourhood size in edge rings (2, as MeshLab's 'Quadric Fitting').
    neighbourhood : ``ring_neighbourhood(faces, n, rings)``, when already computed.
    normals : (n, 3) ``vertex_normals(vertices, faces)``, when already computed.

    Returns
    -------
    (n,) float64: +1/R on a sphere of radius R; NaN where a vertex has fewer than five
    neighbours or the fit is degenerate (unreferenced vertices included).
    """
    from ..geometry._kernels import quadric_normal_equations  # numba, imported by the stages that fit

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    neighbour, counts = ring_neighbourhood(faces, n, rings) if neighbourhood is None else neighbourhood
    if normals is None:
        normals = vertex_normals(vertices, faces)
    tangent_u, tangent_v = _tangent_frames(normals)
    # sums over each vertex's neighbours in CSR order, as numpy's reduceat added them
    normal_matrix, right = quadric_normal_equations(
        vertices, neighbour, counts, tangent_u, tangent_v, normals
    )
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
