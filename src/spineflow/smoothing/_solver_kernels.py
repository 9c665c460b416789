"""Compiled (numba) solver of the bounded fairing
(:func:`spineflow.smoothing.kernels.box_slab_least_squares`): the whole accelerated
projected-gradient loop (sparse product, box clip, slab projection, momentum and stopping
test) in one call.

Every sum is a plain loop in index order (the CSR product row by row, as scipy's
``csr_matvec``; each dot product from the first entry to the last), and ``np.minimum`` /
``np.maximum`` are reproduced as numpy's (:func:`_clip`), so the result is the same on every
machine and for every BLAS thread count (numpy's ``@`` of two vectors adds in an order that
depends on both).

Compiled functions are cached on disk (``cache=True``) in the folder
:mod:`spineflow.geometry._kernels` chooses.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import _kernels  # noqa: F401  (chooses numba's cache folder before numba is imported)

import numba  # noqa: E402

PROJECTION_STEPS = 100  # multiplier updates of one slab projection at most
PROJECTION_TOLERANCE = 1e-10  # relative |g . y - target| at which the projection stops


@numba.njit(cache=True, nogil=True, inline="always")
def _clip(value, bound):
    """``np.maximum(np.minimum(value, bound), -bound)`` for one value: numpy's (SIMD) minimum
    and maximum return the second operand on a tie (so a zero bound gives -0.0) and a NaN
    from either operand."""
    low = value if (value < bound or value != value) else bound
    return low if (low > -bound or low != low) else -bound


@numba.njit(cache=True, nogil=True)
def dot(first, second):
    """``sum_i first_i second_i`` (k,) . (k,), added from the first entry to the last."""
    total = 0.0
    for i in range(len(first)):
        total += first[i] * second[i]
    return total


@numba.njit(cache=True, nogil=True, inline="always")
def _dot3(first, i, second, j):
    """``first[i] . second[j]`` of two (n, 3) arrays, added x, y, z."""
    return first[i, 0] * second[j, 0] + first[i, 1] * second[j, 1] + first[i, 2] * second[j, 2]


@numba.njit(cache=True, nogil=True)
def csr_product(indptr, indices, data, x, out):
    """``out = A x`` for the CSR matrix ``(data, indices, indptr)``, each row summed in its
    entries' order (scipy's ``csr_matvec``). ``indptr`` and ``indices`` are unsigned (a
    view of scipy's): numba adds a negative-index test to every signed gather, which made
    this loop slower than scipy's."""
    one = np.uint64(1)
    for row in range(len(indptr) - 1):
        total = 0.0
        entry, stop = np.uint64(indptr[row]), np.uint64(indptr[row + 1])
        while entry < stop:
            total += data[entry] * x[np.uint64(indices[entry])]
            entry += one
        out[row] = total


@numba.njit(cache=True, nogil=True)
def jacobi_scaled(indptr, indices, data):
    """Jacobi scaling of the canonical CSR matrix ``H`` (``data, indices, indptr``; indices
    unsigned) and the gradient step from Gershgorin's bound: returns ``s = sqrt(diag H)``
    (k,), the data of ``step S H S`` (``S = diag(1 / s)``, entries in ``H``'s order) and
    ``step = 1 / max_i sum_j |(S H S)_ij|``."""
    n = len(indptr) - 1
    one = np.uint64(1)
    scale = np.zeros(n)
    for row in range(n):
        entry, stop = np.uint64(indptr[row]), np.uint64(indptr[row + 1])
        while entry < stop:
            if np.uint64(indices[entry]) == np.uint64(row):
                scale[row] = math.sqrt(data[entry])
            entry += one
    inverse = 1.0 / scale
    scaled = np.empty(len(data))
    widest = 0.0
    for row in range(n):
        total = 0.0
        entry, stop = np.uint64(indptr[row]), np.uint64(indptr[row + 1])
        while entry < stop:
            value = inverse[row] * data[entry] * inverse[np.uint64(indices[entry])]
            scaled[entry] = value
            total += abs(value)
            entry += one
        widest = max(widest, total)
    step = 1.0 / widest
    for entry in range(len(scaled)):
        scaled[entry] *= step
    return scale, scaled, step


@numba.njit(cache=True, nogil=True)
def box_slab_projection(point, box, gradient, limit, multiplier, clipped):
    """Nearest point to ``point`` (k,) with ``|y_i| <= box_i`` and ``|gradient . y| <= limit``,
    written to ``clipped`` (k,), which holds ``clip(point, -box, box)`` on entry; returns the
    slab's multiplier ``lambda`` (``y = clip(point - lambda gradient, -box, box)``).

    ``lambda`` is found by safeguarded Newton steps on the monotone piecewise-linear
    ``gradient . y``, starting from ``multiplier`` (e.g. the previous iteration's). An empty
    ``gradient`` means no slab.
    """
    if len(gradient) == 0:
        return 0.0
    value = dot(gradient, clipped)
    if abs(value) <= limit:
        return 0.0
    target = limit if value > 0 else -limit
    if value > target:
        low, high = 0.0, np.inf
    else:
        low, high = -np.inf, 0.0
    lam = multiplier if low < multiplier < high else 0.0
    for _ in range(PROJECTION_STEPS):
        # y = clip(point - lam gradient); slope = |gradient|^2 where not clipped
        along, slope = 0.0, 0.0
        for i in range(len(point)):
            shifted = point[i] - lam * gradient[i]
            clipped[i] = _clip(shifted, box[i])
            along += gradient[i] * clipped[i]
            if abs(shifted) < box[i]:
                slope += gradient[i] * gradient[i]
        excess = along - target
        if abs(excess) <= PROJECTION_TOLERANCE * max(abs(target), 1e-9):
            break
        if excess > 0:
            low = lam
        else:
            high = lam
        newton = lam + excess / slope if slope > 0 else np.nan
        if low < newton < high:
            lam = newton
        elif math.isfinite(low) and math.isfinite(high):
            lam = 0.5 * (low + high)
        else:
            lam = 2.0 * lam + (1.0 if math.isinf(high) else -1.0) * (1.0 + abs(lam))
    return lam


@numba.njit(cache=True, nogil=True)
def accelerated_projected_gradient(
    indptr, indices, data, step_rhs, box, gradient, limit, start, tolerance, max_iterations
):
    """Minimise ``y.A y / 2 - c.y`` over ``|y_i| <= box_i``, ``|gradient . y| <= limit`` by
    FISTA with restarts, ``A`` (CSR ``data, indices, indptr``) and ``c = step_rhs`` already
    scaled by the step (the descent is ``z - (A z - c)``).

    Starts from ``start`` (k,) projected; the momentum restarts when the objective would rise
    (``(z - y_new) . (y_new - y) > 0``); every 4 iterations it stops if no ``|y_i|`` changed by
    more than ``tolerance_i``. Returns ``y`` (k,) and the iterations run
    (``max_iterations + 1`` if it did not converge).
    """
    n = len(step_rhs)
    y = np.empty(n)
    for i in range(n):
        y[i] = _clip(start[i], box[i])
    multiplier = box_slab_projection(start, box, gradient, limit, 0.0, y)
    z = y.copy()
    updated = np.empty(n)
    descent = np.empty(n)
    momentum = 1.0
    for iteration in range(1, max_iterations + 1):
        csr_product(indptr, indices, data, z, descent)
        for i in range(n):
            value = z[i] - (descent[i] - step_rhs[i])
            descent[i] = value
            updated[i] = _clip(value, box[i])
        multiplier = box_slab_projection(descent, box, gradient, limit, multiplier, updated)
        rising = 0.0
        for i in range(n):
            rising += (z[i] - updated[i]) * (updated[i] - y[i])
        if rising > 0:
            momentum = 1.0
        next_momentum = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * momentum * momentum))
        factor = (momentum - 1.0) / next_momentum
        small = True
        for i in range(n):
            change = updated[i] - y[i]
            z[i] = change * factor + updated[i]
            if not abs(change) <= tolerance[i]:
                small = False
        y, updated = updated, y
        if iteration % 4 == 0 and small:
            return y, iteration
        momentum = next_momentum
    return y, max_iterations + 1


@numba.njit(cache=True, nogil=True)
def fairing_normal_equations(
    indptr, indices, data, t_indptr, t_indices, t_entries, summed, row_weights, directions, normals, vertices
):
    """Normal equations ``H t = b`` of the edge fairing energy, for
    :func:`spineflow.smoothing.kernels.fairing_system`, assembled row by row of ``H``.

    ``(data, indices, indptr)`` is the CSR Laplacian ``L = I - M`` and ``(t_indices,
    t_indptr)`` the CSR pattern of its transpose (indices unsigned), ``t_entries`` the entry
    of ``data`` each of its entries is; ``summed`` (n,) bool the rows whose terms count;
    ``row_weights`` (n,) ``w_i``; ``directions`` (n, 3) ``d_j``; ``normals`` (n, 3) (a non-zero
    row: only that row's normal component counts); ``vertices`` (n, 3) the raw positions ``r``.
    A full row ``i`` adds ``w_i L_ij L_ik (d_j . d_k)`` to ``H_jk`` and ``-w_i L_ij d_j . (L r)_i``
    to ``b_j``; a normal row ``w_i L_ij c_ij L_ik c_ik`` and ``-w_i L_ij c_ij n_i . (L r)_i``, with
    ``c_ij = n_i . d_j``. Returns ``H`` as CSR arrays (indptr, indices, data; columns sorted
    within each row) and ``b`` (n,).
    """
    n = len(vertices)
    one = np.uint64(1)
    projected = np.zeros(n, dtype=np.bool_)
    residual = np.zeros((n, 3))  # (L r)_i of the summed rows
    along = np.zeros(len(data))  # L_ik c_ik of the normal rows' entries
    for i in range(n):
        if not summed[i]:
            continue
        projected[i] = normals[i, 0] != 0.0 or normals[i, 1] != 0.0 or normals[i, 2] != 0.0
        entry, stop = np.uint64(indptr[i]), np.uint64(indptr[i + 1])
        while entry < stop:
            k = np.uint64(indices[entry])
            for axis in range(3):
                residual[i, axis] += data[entry] * vertices[k, axis]
            if projected[i]:
                along[entry] = data[entry] * _dot3(normals, i, directions, k)
            entry += one
    # the pattern of H: columns k of the summed rows i that hold column j
    mark = np.full(n, -1, dtype=np.int64)
    counts = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        for t_entry in range(t_indptr[j], t_indptr[j + 1]):
            i = np.uint64(t_indices[t_entry])
            if not summed[i]:
                continue
            entry, stop = np.uint64(indptr[i]), np.uint64(indptr[i + 1])
            while entry < stop:
                k = np.int64(indices[entry])
                if mark[k] != j:
                    mark[k] = j
                    counts[j + 1] += 1
                entry += one
    h_indptr = np.cumsum(counts)
    h_indices = np.empty(h_indptr[n], dtype=np.int64)
    h_data = np.zeros(h_indptr[n])
    slot = np.full(n, -1, dtype=np.int64)
    rhs = np.zeros(n)
    for j in range(n):
        first, fill = h_indptr[j], h_indptr[j]
        for t_entry in range(t_indptr[j], t_indptr[j + 1]):
            i = np.uint64(t_indices[t_entry])
            if not summed[i]:
                continue
            weight = row_weights[i]
            entry_j, stop = np.uint64(t_entries[t_entry]), np.uint64(indptr[i + 1])  # L_ij
            if projected[i]:
                scaled = weight * along[entry_j]
                rhs[j] -= scaled * _dot3(normals, i, residual, i)
            else:
                scaled = weight * data[entry_j]
                rhs[j] -= scaled * _dot3(directions, j, residual, i)
            entry = np.uint64(indptr[i])
            while entry < stop:
                k = np.int64(indices[entry])
                if slot[k] < first:
                    slot[k] = fill
                    h_indices[fill] = k
                    fill += 1
                if projected[i]:
                    h_data[slot[k]] += scaled * along[entry]
                else:
                    h_data[slot[k]] += scaled * data[entry] * _dot3(directions, j, directions, k)
                entry += one
        # sort the row's columns (insertion sort: rows hold a few dozen entries)
        for a in range(first + 1, fill):
            column, value = h_indices[a], h_data[a]
            b = a - 1
            while b >= first and h_indices[b] > column:
                h_indices[b + 1] = h_indices[b]
                h_data[b + 1] = h_data[b]
                b -= 1
            h_indices[b + 1] = column
            h_data[b + 1] = value
    return h_indptr, h_indices, h_data, rhs
