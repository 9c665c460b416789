"""Compiled (numba) loops of the bounded fairing's solver
(:func:`spineflow.smoothing.kernels.box_slab_least_squares`): each fuses the elementwise numpy
steps of one iteration, with the numbers numpy computed, bit for bit (``np.minimum`` /
``np.maximum`` as numpy's, see :func:`_clip`). The sparse product stays with scipy (faster than
a compiled loop here) and the dot products with numpy (its BLAS adds in its own order).

Compiled functions are cached on disk (``cache=True``) in the folder
:mod:`spineflow.geometry._kernels` chooses.
"""

from __future__ import annotations

import numpy as np

from ..geometry import _kernels  # noqa: F401  (chooses numba's cache folder before numba is imported)

import numba  # noqa: E402


@numba.njit(cache=True, nogil=True, inline="always")
def _clip(value, bound):
    """``np.maximum(np.minimum(value, bound), -bound)`` for one value: numpy's (SIMD) minimum
    and maximum return the second operand on a tie (so a zero bound gives -0.0) and a NaN
    from either operand."""
    low = value if (value < bound or value != value) else bound
    return low if (low > -bound or low != low) else -bound


@numba.njit(cache=True, nogil=True)
def descend(product, z, step_rhs, box):
    """``descent = z - (product - step_rhs)`` (``product`` = A z) and
    ``clip(descent, -box, box)``, both (n,); ``product`` is overwritten by the descent."""
    clipped = np.empty(len(z))
    for i in range(len(z)):
        value = z[i] - (product[i] - step_rhs[i])
        product[i] = value
        clipped[i] = _clip(value, box[i])
    return product, clipped


@numba.njit(cache=True, nogil=True)
def slab_step(point, gradient, box, lam):
    """``shifted = point - lam gradient``, ``clip(shifted, -box, box)`` and the gradient
    entries where ``|shifted| < box`` (in order)."""
    n = len(point)
    shifted = np.empty(n)
    clipped = np.empty(n)
    free = np.empty(n)
    count = 0
    for i in range(n):
        value = point[i] - lam * gradient[i]
        shifted[i] = value
        clipped[i] = _clip(value, box[i])
        if abs(value) < box[i]:
            free[count] = gradient[i]
            count += 1
    return shifted, clipped, free[:count]


@numba.njit(cache=True, nogil=True)
def change_from(updated, y, z):
    """``y <- updated - y`` in place (the change); returns ``z - updated``."""
    away = np.empty(len(z))
    for i in range(len(z)):
        y[i] = updated[i] - y[i]
        away[i] = z[i] - updated[i]
    return away


@numba.njit(cache=True, nogil=True)
def extrapolate(change, factor, updated, z, tolerance):
    """``z <- change factor + updated`` in place; returns whether every ``|change_i|`` is at
    most ``tolerance_i``."""
    small = True
    for i in range(len(z)):
        z[i] = change[i] * factor + updated[i]
        if not abs(change[i]) <= tolerance[i]:
            small = False
    return small
