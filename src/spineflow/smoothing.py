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


def kind_averaging(adjacency: sp.csr_matrix, kind: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Averaging over neighbours of the same kind, the rim line only along itself.

    ``kind`` (n,) int labels each vertex's surface part (e.g. the label of the voxel
    outside it). A rim vertex has a neighbour of another kind; it averages only over
    its rim neighbours of its own kind, every other vertex over its neighbours of its
    own kind. Returns the row-normalised operator (n, n) (a vertex without such
    neighbours maps to itself) and the rim mask (n,) bool.
    """
    adjacency = adjacency.tocoo()
    rows, cols = adjacency.row, adjacency.col
    same = kind[rows] == kind[cols]
    rim = np.zeros(len(kind), dtype=bool)
    rim[rows[~same]] = True
    keep = same & (~rim[rows] | rim[cols])
    n = len(kind)
    matrix = sp.csr_matrix((np.ones(int(keep.sum())), (rows[keep], cols[keep])), shape=(n, n))
    degree = np.asarray(matrix.sum(axis=1)).ravel()
    lonely = degree == 0
    scale = np.where(lonely, 0.0, 1.0 / np.maximum(degree, 1.0))
    return (sp.diags(scale) @ matrix + sp.diags(lonely.astype(np.float64))).tocsr(), rim


def bounded_edge_fairing(vertices: np.ndarray, directions: np.ndarray, average: sp.csr_matrix,
                         bound: float, row_weights: np.ndarray | None = None,
                         movable: np.ndarray | None = None, normals: np.ndarray | None = None,
                         data_weight: float | np.ndarray = 0.003, constraints: np.ndarray | None = None,
                         constraint_values: np.ndarray | None = None,
                         start: np.ndarray | None = None, max_iterations: int = 50,
                         settle_fraction: float = 5e-4) -> np.ndarray:
    """Fairest surface with every vertex kept on its own segment: bounded least squares.

    Each vertex moves only along its direction, ``v_i = r_i + t_i d_i`` with
    ``|t_i| <= bound``, minimising ``sum_i w_i |v_i - (M v)_i|^2 + alpha |t_i d_i|^2``
    (``M`` = ``average``, an umbrella operator from :func:`uniform_laplacian` or
    :func:`kind_averaging`; ``alpha`` = ``data_weight``). For marching-cubes vertices
    ``d_i`` is one voxel edge (world mm) along the vertex's edge axis: the true surface
    crosses that edge within half a voxel of the vertex, so ``bound`` 0.5 keeps the
    solution consistent with the voxels. Solved by a primal-dual active-set method
    (one sparse LU of the free variables per iteration, typically 3-8 iterations).

    Parameters
    ----------
    vertices : (n, 3) float64 raw positions r, world mm.
    directions : (n, 3) float64 d, world mm per unit of t.
    average : (n, n) sparse row-normalised averaging operator.
    bound : largest |t|.
    row_weights : (n,) float, w_i (default 1).
    movable : (n,) bool; vertices with False stay bit-identical (t = 0).
    normals : (n, 3) unit normals; where given (a non-zero row), only the normal
        component of that vertex's Laplacian is penalised, ``n_i . (v_i - (M v)_i)``
        (no tangential pull); zero rows keep the full 3-D residual.
    data_weight : ``alpha`` > 0, one value or one per vertex (n,); keeps curvature the voxels show (the plain fairest
        surface flattens whatever the bounds allow) and makes the problem definite.
    constraints : (n, k) float ``G``; the solution keeps ``G[movable].T @ t = c`` (e.g.
        ``G`` the linearised volume change of a surface part, see :func:`volume_gradient`).
    constraint_values : (k,) float ``c`` (default zeros).
    start : (n,) float, a guess of ``t`` (e.g. an earlier solution of a similar problem):
        the active set starts from it, which saves iterations.
    max_iterations : active-set iterations; if the active set still changes after them,
        the last iterate, clipped to the bound, is returned.
    settle_fraction : stop once no more than this fraction of the vertices (at least 2)
        would change between free and bound; those few are clipped to the bound.

    Returns
    -------
    (n, 3) float64 faired vertices, world mm.
    """
    from scipy.sparse.linalg import splu

    vertices = np.asarray(vertices, dtype=np.float64)
    n = len(vertices)
    index = np.arange(n) if movable is None else np.flatnonzero(movable)
    if len(index) == 0 or bound <= 0:
        return vertices.copy()
    laplacian = (sp.identity(n, format="csr") - average).tocsr()
    weights = np.ones(n) if row_weights is None else np.asarray(row_weights, dtype=np.float64)
    operator = sp.diags(np.sqrt(weights)) @ laplacian
    blocks = [operator[:, index] @ sp.diags(directions[index, axis]) for axis in range(3)]
    targets = [-(operator @ vertices[:, axis]) for axis in range(3)]
    projected = np.zeros(n, dtype=bool) if normals is None else np.any(normals != 0, axis=1)
    full = np.flatnonzero(~projected)
    system_rows = [block[full] for block in blocks]
    target_rows = [value[full] for value in targets]
    if projected.any():
        system_rows.append(sum(sp.diags(normals[projected, axis]) @ blocks[axis][projected]
                               for axis in range(3)))
        target_rows.append(sum(normals[projected, axis] * targets[axis][projected]
                               for axis in range(3)))
    system = sp.vstack(system_rows).tocsr()
    target = np.concatenate(target_rows)
    length2 = np.einsum("ij,ij->i", directions[index], directions[index])
    alpha = np.broadcast_to(np.asarray(data_weight, dtype=np.float64), (n,))[index]
    hessian = (system.T @ system + sp.diags(alpha * length2 + 1e-12 * (length2 + 1.0))).tocsc()
    gradient_target = system.T @ target
    if constraints is None:
        gradient, values = np.zeros((len(index), 0)), np.zeros(0)
    else:
        gradient = np.asarray(constraints, dtype=np.float64).reshape(n, -1)[index]
        values = (np.zeros(gradient.shape[1]) if constraint_values is None
                  else np.asarray(constraint_values, dtype=np.float64).ravel())
        used = np.abs(gradient).sum(axis=0) > 0
        gradient, values = gradient[:, used], values[used]
    scale = float(hessian.diagonal().mean())
    t = np.zeros(len(index)) if start is None else np.clip(np.asarray(start, float)[index],
                                                           -bound, bound)
    upper, lower = t >= bound * (1 - 1e-9), t <= -bound * (1 - 1e-9)
    multiplier = np.zeros(gradient.shape[1])
    settle = max(2, int(settle_fraction * len(index)))
    for iteration in range(max_iterations + 1):
        if iteration:
            dual = gradient_target - hessian @ t - gradient @ multiplier
            new_upper, new_lower = t + dual / scale > bound, t + dual / scale < -bound
            changes = int((new_upper != upper).sum() + (new_lower != lower).sum())
            if changes == 0 or (changes <= settle and iteration > 1):
                break
            upper, lower = new_upper, new_lower
        fixed = upper | lower
        free = np.flatnonzero(~fixed)
        t = np.where(upper, bound, np.where(lower, -bound, 0.0))
        if len(free):
            # symmetric positive definite: symmetric ordering, no pivoting (1.3x faster
            # factorisation than COLAMD with partial pivoting, same solution to 1e-13 mm)
            solve = splu(hessian[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A",
                         diag_pivot_thresh=0.0, options={"SymmetricMode": True}).solve
            x = solve(gradient_target[free] - hessian[free] @ t)
            if gradient.shape[1]:
                g_free = gradient[free]
                solved = solve(np.ascontiguousarray(g_free))
                remaining = values - gradient[fixed].T @ t[fixed]
                multiplier = np.linalg.lstsq(g_free.T @ solved, g_free.T @ x - remaining,
                                             rcond=None)[0]
                x = x - solved @ multiplier
            t[free] = x
    faired = vertices.copy()
    faired[index] += np.clip(t, -bound, bound)[:, None] * directions[index]
    return faired


def volume_gradient(vertices: np.ndarray, faces: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Change of the enclosed volume (mm^3) per unit move of each vertex along its direction.

    ``dV/dt_i = d_i . (1/6) sum over faces f at i of (v1 - v0) x (v2 - v0)``, shape (n,).
    """
    corners = vertices[faces]
    doubled_area = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    per_vertex = np.zeros_like(np.asarray(vertices, dtype=np.float64))
    for corner in range(3):
        np.add.at(per_vertex, faces[:, corner], doubled_area)
    return np.einsum("ij,ij->i", per_vertex, directions) / 6.0
