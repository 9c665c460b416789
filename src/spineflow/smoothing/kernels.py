"""Mesh smoothing filters on vertex arrays in world millimetres.

Each filter is one short function over ``vertices`` (n, 3) float64 and a uniform
vertex adjacency built once per mesh by :func:`vertex_adjacency` and passed in.
Filters never change the faces, so vertex ``i`` before is vertex ``i`` after.
Pinned vertices (``movable`` false) are left bit-identical.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..geometry.measures import face_normals
from ..geometry.topology import face_edge_counts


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


def laplace_smooth(
    vertices: np.ndarray,
    average: sp.csr_matrix,
    lamb: float,
    iterations: int,
    movable: np.ndarray | None = None,
) -> np.ndarray:
    """Uniform Laplace: ``v += lamb * (mean of neighbours - v)``, ``iterations`` times.

    ``average`` is from :func:`uniform_laplacian`; vertices with ``movable`` false stay
    bit-identical. Returns new vertices (n, 3), world mm.
    """
    smoothed = np.array(vertices, dtype=np.float64, copy=True)
    if movable is None:
        for _ in range(iterations):
            smoothed += lamb * (average @ smoothed - smoothed)
        return smoothed
    index = np.flatnonzero(movable)
    rows = average[index]  # only the movable rows: same sums, bit for bit
    for _ in range(iterations):
        smoothed[index] += lamb * (rows @ smoothed - smoothed[index])
    return smoothed


def taubin_smooth(
    vertices: np.ndarray,
    average: sp.csr_matrix,
    lamb: float,
    mu: float,
    iterations: int,
    movable: np.ndarray | None = None,
) -> np.ndarray:
    """Taubin lambda|mu smoothing (``lamb`` > 0, ``mu`` < -``lamb``), uniform weights.

    One iteration is a shrinking step with ``lamb`` and an inflating step with ``mu``,
    as MeshLab's ``apply_coord_taubin_smoothing``. Vertices with ``movable`` false stay
    bit-identical. Returns new vertices (n, 3), world mm.
    """
    smoothed = np.array(vertices, dtype=np.float64, copy=True)
    index = slice(None) if movable is None else np.flatnonzero(movable)
    rows = average if movable is None else average[index]
    for _ in range(iterations):
        for factor in (lamb, mu):
            smoothed[index] += factor * (rows @ smoothed - smoothed[index])
    return smoothed


def hc_laplace_smooth(
    vertices: np.ndarray, faces: np.ndarray, iterations: int, beta: float = 0.5
) -> np.ndarray:
    """HC Laplace (Vollmer et al.) as MeshLab's ``apply_coord_hc_laplacian_smoothing``.

    One iteration: ``m = A q`` (mean of the neighbours, each counted once per face that
    holds the edge, as VCG counts them), ``d = A (m - q)``, then
    ``q <- m - beta (m - q) + (1 - beta) d``; VCG's beta is 0.5. Equal to pymeshlab's filter
    called ``iterations`` times to float rounding (tested). The paper's conventional
    baseline is 10 iterations (config ``smoothing.presets.conventional.hc_iterations``).
    Returns new vertices (n, 3), world mm.
    """
    counts = face_edge_counts(faces, len(vertices))
    average = (sp.diags(1.0 / np.asarray(counts.sum(axis=1)).ravel()) @ counts).tocsr()
    smoothed = np.array(vertices, dtype=np.float64, copy=True)
    for _ in range(iterations):
        mean = average @ smoothed
        difference = average @ (mean - smoothed)
        smoothed = mean - (mean - smoothed) * beta + difference * (1.0 - beta)
    return smoothed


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


def fairing_system(
    vertices: np.ndarray,
    directions: np.ndarray,
    average: sp.csr_matrix,
    row_weights: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    rows: np.ndarray | None = None,
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Normal equations ``H t = b`` of the edge fairing energy, ``v_j = r_j + t_j d_j``.

    The energy is ``sum_i w_i |v_i - (M v)_i|^2``; where ``normals`` has a non-zero row
    only the normal component ``n_i . (v_i - (M v)_i)`` counts. With ``rows`` (bool (n,))
    only those vertices' terms are summed: systems of disjoint rows add up to the whole
    one. Returns ``H`` (n, n) sparse symmetric positive semi-definite, in mm^2 per unit
    of ``t`` squared, and ``b`` (n,).
    """
    n = len(vertices)
    laplacian = (sp.identity(n, format="csr") - average).tocsr()
    laplacian.sum_duplicates()
    weights = np.ones(n) if row_weights is None else np.asarray(row_weights, dtype=np.float64)
    normals = np.zeros((n, 3)) if normals is None else np.asarray(normals, dtype=np.float64)
    summed = np.ones(n, dtype=bool) if rows is None else np.asarray(rows, dtype=bool)
    transposed = sp.csr_matrix(
        (np.arange(laplacian.nnz, dtype=np.float64), laplacian.indices, laplacian.indptr), shape=(n, n)
    ).T.tocsr()
    h_indptr, h_indices, h_data, rhs = _solver_kernels().fairing_normal_equations(
        _unsigned(laplacian.indptr),
        _unsigned(laplacian.indices),
        laplacian.data,
        _unsigned(transposed.indptr),
        _unsigned(transposed.indices),
        transposed.data.astype(np.uint64),
        summed,
        weights,
        np.ascontiguousarray(directions, dtype=np.float64),
        np.ascontiguousarray(normals),
        np.ascontiguousarray(vertices, dtype=np.float64),
    )
    return sp.csr_matrix((h_data, h_indices, h_indptr), shape=(n, n)), rhs


@dataclass(frozen=True, eq=False)
class FairingProblem:
    """One bounded edge-fairing problem (:func:`bounded_edge_fairing`), lengths in mm.

    Each vertex moves only along its direction, ``v_i = r_i + t_i d_i`` with
    ``|t_i| <= bound``, minimising ``sum_i w_i |v_i - (M v)_i|^2 + alpha |t_i d_i|^2``,
    optionally with the linearised volume change held, ``|g . t| <= volume_limit``.

    Attributes
    ----------
    vertices : (n, 3) float64 raw positions r, world mm.
    directions : (n, 3) float64 d, world mm per unit of t (for marching-cubes vertices one
        voxel edge along the vertex's edge axis).
    average : (n, n) sparse row-normalised averaging operator ``M`` (:func:`uniform_laplacian`
        or :func:`kind_averaging`).
    bound : largest |t|.
    data_weight : ``alpha`` > 0, one value or one per vertex (n,); keeps curvature the
        voxels show (the plain fairest surface flattens whatever the bounds allow) and
        makes the problem definite.
    row_weights : (n,) float, w_i (None: 1).
    movable : (n,) bool; vertices with False stay bit-identical (t = 0) (None: all move).
    normals : (n, 3) unit normals; where given (a non-zero row), only the normal
        component of that vertex's Laplacian is penalised, ``n_i . (v_i - (M v)_i)``
        (no tangential pull); zero rows keep the full 3-D residual.
    volume_gradient : (n,) float ``g``, mm^3 per unit of ``t`` (e.g. of the walls only,
        see :func:`volume_gradient`); None for no volume constraint.
    volume_limit : largest ``|g . t|``, mm^3 (inf: no constraint).
    """

    vertices: np.ndarray
    directions: np.ndarray
    average: sp.csr_matrix
    bound: float
    data_weight: float | np.ndarray
    row_weights: np.ndarray | None = None
    movable: np.ndarray | None = None
    normals: np.ndarray | None = None
    volume_gradient: np.ndarray | None = None
    volume_limit: float = np.inf


@dataclass(frozen=True)
class SolverStop:
    """When the projected-gradient solver of :func:`box_slab_least_squares` stops.

    Attributes
    ----------
    max_iterations : iterations at most.
    tolerance : stop when no ``t`` changed by more than this in an iteration (units of t;
        checked every 4 iterations).
    """

    max_iterations: int
    tolerance: float


def bounded_edge_fairing(
    problem: FairingProblem,
    stop: SolverStop,
    start: np.ndarray | None = None,
    system: tuple[sp.csr_matrix, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Fairest surface with every vertex kept on its own segment: bounded least squares.

    Solves ``problem`` (:class:`FairingProblem`: ``v_i = r_i + t_i d_i``, ``|t_i| <= bound``,
    minimising ``sum_i w_i |v_i - (M v)_i|^2 + alpha |t_i d_i|^2``, optionally
    ``|g . t| <= volume_limit``). For marching-cubes vertices ``d_i`` is one voxel edge
    (world mm) along the vertex's edge axis: the true surface crosses that edge within half a
    voxel of the vertex, so ``bound`` 0.5 keeps the solution consistent with the voxels.
    Solved by accelerated projected gradient (FISTA with Jacobi scaling, step from
    Gershgorin's bound, restart when the objective would rise): one sparse product per
    iteration, no factorisation. Projection onto the box and the volume slab is exact (a
    monotone 1-D search for the multiplier).

    Parameters
    ----------
    problem : the fairing problem.
    stop : the solver's iteration limit and tolerance (:class:`SolverStop`).
    start : (n,) float, a guess of ``t`` (e.g. the solution of a similar problem).
    system : ``(H, b)`` of :func:`fairing_system` for this problem, if already built
        (e.g. a fixed part and a changing part added up).

    Returns
    -------
    vertices : (n, 3) float64 faired vertices, world mm.
    t : (n,) float64 the moves in units of the directions (0 where not movable).
    iterations : iterations run (``stop.max_iterations`` + 1 if it stopped unconverged).
    """
    vertices = np.asarray(problem.vertices, dtype=np.float64)
    directions, bound = problem.directions, problem.bound
    n = len(vertices)
    pinned = np.zeros(n, dtype=bool) if problem.movable is None else ~np.asarray(problem.movable, dtype=bool)
    if pinned.all() or bound <= 0:
        return vertices.copy(), np.zeros(n), 0
    hessian, rhs = (
        fairing_system(vertices, directions, problem.average, problem.row_weights, problem.normals)
        if system is None
        else system
    )
    length2 = np.einsum("ij,ij->i", directions, directions)
    alpha = np.broadcast_to(np.asarray(problem.data_weight, dtype=np.float64), (n,))
    hessian = hessian + sp.diags(alpha * length2 + 1e-12 * (length2 + 1.0))
    box = np.where(pinned, 0.0, bound)  # a pinned vertex's box is its raw position
    t, iterations = box_slab_least_squares(
        hessian, rhs, box, stop, problem.volume_gradient, problem.volume_limit, start
    )
    t = np.where(pinned, 0.0, np.clip(t, -bound, bound))
    faired = vertices.copy()
    moved = np.flatnonzero(~pinned)
    faired[moved] += t[moved, None] * directions[moved]
    return faired, t, iterations


def box_slab_least_squares(
    hessian: sp.csr_matrix,
    rhs: np.ndarray,
    box: np.ndarray,
    stop: SolverStop,
    gradient: np.ndarray | None = None,
    limit: float = np.inf,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Minimise ``t.H t / 2 - b.t`` subject to ``|t_i| <= box_i`` and ``|g . t| <= limit``.

    Accelerated projected gradient (FISTA with Jacobi scaling, step from Gershgorin's
    bound, restart when the objective would rise): one sparse product per iteration, no
    factorisation; the projection onto the box and the slab is exact
    (:func:`spineflow.smoothing._solver_kernels.box_slab_projection`).

    Parameters
    ----------
    hessian : (n, n) sparse symmetric positive definite ``H``.
    rhs : (n,) ``b``.
    box : (n,) non-negative bounds of ``|t_i|`` (0 holds ``t_i`` at 0).
    stop : :class:`SolverStop`: iterations at most, and the tolerance (stop when no ``t_i``
        changed by more than it in an iteration; checked every 4 iterations).
    gradient, limit : the slab ``|g . t| <= limit`` (None: no slab).
    start : (n,) a guess of ``t``.

    Returns
    -------
    t : (n,) the solution (unclipped iterate; within ``box`` up to rounding).
    iterations : iterations run (``stop.max_iterations`` + 1 if it stopped unconverged).
    """
    # Jacobi scaling y = s t, s = sqrt(diag H): the scaled Hessian has unit diagonal
    compiled = _solver_kernels()
    hessian = sp.csr_matrix(hessian)
    if not hessian.has_canonical_format:
        hessian = hessian.copy()
        hessian.sum_duplicates()
    indptr, indices = _unsigned(hessian.indptr), _unsigned(hessian.indices)
    scale, stepped, step = compiled.jacobi_scaled(indptr, indices, hessian.data)
    y, iterations = compiled.accelerated_projected_gradient(
        indptr,
        indices,
        stepped,
        step * rhs / scale,
        box * scale,
        np.zeros(0) if gradient is None else np.asarray(gradient, float) / scale,
        float(limit),
        np.zeros(len(rhs)) if start is None else np.asarray(start, float) * scale,
        stop.tolerance * scale,
        stop.max_iterations,
    )
    return y / scale, int(iterations)


def _unsigned(index: np.ndarray) -> np.ndarray:
    """A view of non-negative int32 / int64 indices as uint32 / uint64 (no copy)."""
    return index.view(np.uint32 if index.dtype.itemsize == 4 else np.uint64)


def _solver_kernels():
    """The compiled solver (:mod:`spineflow.smoothing._solver_kernels`), imported on first use."""
    from . import _solver_kernels

    return _solver_kernels


def volume_gradient(vertices: np.ndarray, faces: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Change of the enclosed volume (mm^3) per unit move of each vertex along its direction.

    ``dV/dt_i = d_i . (1/6) sum over faces f at i of (v1 - v0) x (v2 - v0)``, shape (n,).
    """
    doubled_area = face_normals(vertices, faces)
    per_face = np.einsum("fj,fcj->fc", doubled_area, np.asarray(directions)[faces])
    return np.bincount(np.asarray(faces).ravel(), weights=per_face.ravel(), minlength=len(vertices)) / 6.0
