"""Compiled (numba) loops of the QC stage: quadric normal equations and face-pair pruning.

Both kernels reproduce numbers that numpy code computed before them, bit for bit:

- :func:`quadric_normal_equations` sums each vertex's 2-ring products in the order numpy's
  ``np.add.reduceat`` does (the segment's first value plus numpy's pairwise sum of the rest,
  :func:`_numpy_sum`), and forms the frame coordinates u, v, w as ``np.einsum("ij,ij->i")``
  does (:func:`einsum_order_matches` checks that on the running numpy once; otherwise the
  caller passes numpy's own u, v, w in).
- :func:`crossing_candidate_pairs` finds every pair of faces whose bounding boxes overlap
  (a uniform grid, each pair reported once) and keeps those an edge of one may cross the other
  (the test of ``spineflow.qc.metrics._segments_cross_triangles`` with every threshold loosened,
  so it never drops a pair the exact test would keep); the exact numpy test then decides.
  The loosening (1e-7 on barycentric coordinates and the segment parameter, against the exact
  test's 1e-9) covers the rounding differences of the two evaluation orders for any triangle
  short of extreme slivers (aspect ratio beyond about 1e8, where the exact test's own rounding
  is of that size).

Compiled functions are cached on disk (``cache=True``). numba writes its cache beside this file
(``__pycache__``) when that is writable, else under ``NUMBA_CACHE_DIR``; when neither is set
and the package folder is read-only, :func:`_ensure_cache_dir` points ``NUMBA_CACHE_DIR`` at a
per-user folder before numba is imported. Compiling both kernels the first time costs a few
seconds of CPU (see benchmarks/README.md); loading them from the cache about 0.1 s.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def _ensure_cache_dir() -> None:
    """Give numba a writable cache folder when the package folder is read-only.

    Leaves an explicit ``NUMBA_CACHE_DIR`` alone. Otherwise, if ``__pycache__`` beside this
    file cannot be written, uses ``$XDG_CACHE_HOME/spineflow/numba`` (default
    ``~/.cache/spineflow/numba``), or a folder in the temporary directory when the home is
    not writable either.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = Path(__file__).resolve().parent
    if _writable(here / "__pycache__") or (not (here / "__pycache__").exists() and _writable(here)):
        return
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    for folder in (
        base / "spineflow" / "numba",
        Path(tempfile.gettempdir()) / f"spineflow-numba-{os.getuid()}",
    ):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if _writable(folder):
            os.environ["NUMBA_CACHE_DIR"] = str(folder)
            return


def _writable(folder: Path) -> bool:
    return folder.is_dir() and os.access(folder, os.W_OK | os.X_OK)


_ensure_cache_dir()

import numba  # noqa: E402  (after the cache folder is chosen)

_PAIRWISE_BLOCK = 128  # numpy's PW_BLOCKSIZE


@numba.njit(cache=True, nogil=True)
def _pairwise(values, start, n):
    """numpy's pairwise sum of ``values[start:start + n]`` (``DOUBLE_pairwise_sum``)."""
    if n < 8:
        total = -0.0
        for k in range(n):
            total += values[start + k]
        return total
    if n <= _PAIRWISE_BLOCK:
        r0 = values[start]
        r1 = values[start + 1]
        r2 = values[start + 2]
        r3 = values[start + 3]
        r4 = values[start + 4]
        r5 = values[start + 5]
        r6 = values[start + 6]
        r7 = values[start + 7]
        k = 8
        while k < n - n % 8:
            r0 += values[start + k]
            r1 += values[start + k + 1]
            r2 += values[start + k + 2]
            r3 += values[start + k + 3]
            r4 += values[start + k + 4]
            r5 += values[start + k + 5]
            r6 += values[start + k + 6]
            r7 += values[start + k + 7]
            k += 8
        total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while k < n:
            total += values[start + k]
            k += 1
        return total
    half = n // 2
    half -= half % 8
    return _pairwise(values, start, half) + _pairwise(values, start + half, n - half)


@numba.njit(cache=True, nogil=True)
def _numpy_sum(values, start, n):
    """``np.add.reduceat``'s value for the segment ``values[start:start + n]`` (n >= 1)."""
    if n == 1:
        return values[start]
    return values[start] + _pairwise(values, start + 1, n - 1)


@numba.njit(cache=True, nogil=True)
def _normal_equations(vertices, neighbour, counts, tangent_u, tangent_v, normals, uvw):
    n = len(counts)
    matrix = np.zeros((n, 5, 5))
    right = np.zeros((n, 5))
    largest = 0
    for i in range(n):
        largest = max(largest, counts[i])
    basis = np.empty((5, largest))
    height = np.empty(largest)
    products = np.empty(largest)
    given = len(uvw) > 0
    first = 0
    for i in range(n):
        count = counts[i]
        if count == 0:
            continue
        for k in range(count):
            if given:
                u = uvw[first + k, 0]
                v = uvw[first + k, 1]
                w = uvw[first + k, 2]
            else:
                j = neighbour[first + k]
                ox = vertices[j, 0] - vertices[i, 0]
                oy = vertices[j, 1] - vertices[i, 1]
                oz = vertices[j, 2] - vertices[i, 2]
                # np.einsum("ij,ij->i") over three columns adds (x + z) + y
                u = (ox * tangent_u[i, 0] + oz * tangent_u[i, 2]) + oy * tangent_u[i, 1]
                v = (ox * tangent_v[i, 0] + oz * tangent_v[i, 2]) + oy * tangent_v[i, 1]
                w = (ox * normals[i, 0] + oz * normals[i, 2]) + oy * normals[i, 1]
            basis[0, k] = u * u
            basis[1, k] = u * v
            basis[2, k] = v * v
            basis[3, k] = u
            basis[4, k] = v
            height[k] = w
        for row in range(5):
            for k in range(count):
                products[k] = basis[row, k] * height[k]
            right[i, row] = _numpy_sum(products, 0, count)
            for col in range(row, 5):
                for k in range(count):
                    products[k] = basis[row, k] * basis[col, k]
                total = _numpy_sum(products, 0, count)
                matrix[i, row, col] = total
                matrix[i, col, row] = total
        first += count
    return matrix, right


_EINSUM_ORDER: bool | None = None


def einsum_order_matches() -> bool:
    """Whether this numpy's ``np.einsum("ij,ij->i")`` over three columns adds (x + z) + y,
    as :func:`_normal_equations` does (checked once on random data)."""
    global _EINSUM_ORDER
    if _EINSUM_ORDER is None:
        rng = np.random.default_rng(15)
        a = rng.standard_normal((4096, 3)) * rng.uniform(0.01, 100.0, (4096, 1))
        b = rng.standard_normal((4096, 3))
        expected = (a[:, 0] * b[:, 0] + a[:, 2] * b[:, 2]) + a[:, 1] * b[:, 1]
        _EINSUM_ORDER = bool(np.array_equal(np.einsum("ij,ij->i", a, b), expected))
    return _EINSUM_ORDER


def quadric_normal_equations(
    vertices: np.ndarray,
    neighbour: np.ndarray,
    counts: np.ndarray,
    tangent_u: np.ndarray,
    tangent_v: np.ndarray,
    normals: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Normal equations of the height-function quadric fit of every vertex.

    Parameters
    ----------
    vertices : (n, 3) float64, world mm.
    neighbour, counts : the 2-ring in CSR order (``spineflow.qc.curvature.ring_neighbourhood``).
    tangent_u, tangent_v, normals : (n, 3) float64 local frame of every vertex.

    Returns
    -------
    matrix : (n, 5, 5) float64, sum over the neighbours of b b^T with
        b = (u^2, u v, v^2, u, v) (mm^4 ... mm^2); zero for a vertex without neighbours.
    right : (n, 5) float64, sum of b w.
    """
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    neighbour = np.ascontiguousarray(neighbour, dtype=np.int64)
    counts = np.ascontiguousarray(counts, dtype=np.int64)
    frames = [np.ascontiguousarray(x, dtype=np.float64) for x in (tangent_u, tangent_v, normals)]
    if einsum_order_matches():
        uvw = np.zeros((0, 3))
    else:  # numpy's own coordinates, as the vectorised code formed them
        owner = np.repeat(np.arange(len(counts)), counts)
        offset = vertices[neighbour] - vertices[owner]
        uvw = np.stack([np.einsum("ij,ij->i", offset, frame[owner]) for frame in frames], axis=1)
    return _normal_equations(vertices, neighbour, counts, *frames, uvw)


# --- self-intersection candidates --------------------------------------------------------------

_LOOSE = 1e-7  # barycentric / segment-parameter slack of the loose test (the exact one uses 1e-9)


@numba.njit(cache=True, nogil=True)
def _may_cross(vertices, s, e, a, b, c):
    """Loose form of the exact segment-crosses-triangle test: True whenever the exact test
    could be True (every strict threshold widened; no division by a zero area)."""
    ax, ay, az = vertices[a, 0], vertices[a, 1], vertices[a, 2]
    e1x, e1y, e1z = vertices[b, 0] - ax, vertices[b, 1] - ay, vertices[b, 2] - az
    e2x, e2y, e2z = vertices[c, 0] - ax, vertices[c, 1] - ay, vertices[c, 2] - az
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    area2 = nx * nx + ny * ny + nz * nz
    if not area2 > 0.0:
        return False  # the exact test divides by inf here: u = v = 0, never inside
    sx, sy, sz = vertices[s, 0], vertices[s, 1], vertices[s, 2]
    dx, dy, dz = vertices[e, 0] - sx, vertices[e, 1] - sy, vertices[e, 2] - sz
    d0 = nx * (sx - ax) + ny * (sy - ay) + nz * (sz - az)
    d1 = nx * (vertices[e, 0] - ax) + ny * (vertices[e, 1] - ay) + nz * (vertices[e, 2] - az)
    if d0 > 0.0 and d1 > 0.0 or d0 < 0.0 and d1 < 0.0:
        return False  # exact: d0 * d1 < 0
    scale = np.sqrt(area2) * np.sqrt(dx * dx + dy * dy + dz * dz)
    if not abs(d0 - d1) > 0.5e-9 * scale:
        return False  # exact: |d0 - d1| > 1e-9 scale
    t = d0 / (d0 - d1)
    if not (t > -_LOOSE and t < 1.0 + _LOOSE):
        return False
    px, py, pz = sx + t * dx, sy + t * dy, sz + t * dz
    bx, by, bz = vertices[b, 0] - px, vertices[b, 1] - py, vertices[b, 2] - pz
    cx, cy, cz = vertices[c, 0] - px, vertices[c, 1] - py, vertices[c, 2] - pz
    qx, qy, qz = ax - px, ay - py, az - pz
    u = ((by * cz - bz * cy) * nx + (bz * cx - bx * cz) * ny + (bx * cy - by * cx) * nz) / area2
    v = ((cy * qz - cz * qy) * nx + (cz * qx - cx * qz) * ny + (cx * qy - cy * qx) * nz) / area2
    return u > -_LOOSE and v > -_LOOSE and 1.0 - u - v > -_LOOSE


_SIDE_MARGIN = 1e-4  # relative: a face this far off the other's plane cannot cross it


@numba.njit(cache=True, nogil=True)
def _off_plane(vertices, faces, normals, f, g, size):
    """True when every vertex of face g that face f does not share lies on one side of f's
    plane, farther than :data:`_SIDE_MARGIN` x |normal| x ``size`` (the pair's extent, mm):
    then no point of g's interior is on f's plane, so no edge of either crosses the other.
    ``normals`` is (m, 4): the cross product of each face's edges from corner 0, its norm."""
    a = faces[f, 0]
    b = faces[f, 1]
    c = faces[f, 2]
    nx, ny, nz = normals[f, 0], normals[f, 1], normals[f, 2]
    margin = _SIDE_MARGIN * normals[f, 3] * size
    above = 0
    below = 0
    for q in range(3):
        corner = faces[g, q]
        if corner == a or corner == b or corner == c:
            continue
        d = (
            nx * (vertices[corner, 0] - vertices[a, 0])
            + ny * (vertices[corner, 1] - vertices[a, 1])
            + nz * (vertices[corner, 2] - vertices[a, 2])
        )
        if d > margin:
            above += 1
        elif d < -margin:
            below += 1
        else:
            return False
    return above == 0 or below == 0


@numba.njit(cache=True, nogil=True)
def _edges_may_cross(vertices, faces, one, other):
    """Loose test: an edge of face ``one`` free of ``other``'s vertices may cross ``other``."""
    a = faces[other, 0]
    b = faces[other, 1]
    c = faces[other, 2]
    for k in range(3):
        start = faces[one, k]
        end = faces[one, (k + 1) % 3]
        if start == a or start == b or start == c or end == a or end == b or end == c:
            continue
        if _may_cross(vertices, start, end, a, b, c):
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _pair_may_cross(vertices, faces, normals, f, g, size):
    """Loose test of ``spineflow.qc.metrics._faces_intersect`` for faces f, g whose boxes
    overlap and that share at most one vertex; ``size`` is their joint extent in mm."""
    if _off_plane(vertices, faces, normals, f, g, size) or _off_plane(vertices, faces, normals, g, f, size):
        return False
    return _edges_may_cross(vertices, faces, f, g) or _edges_may_cross(vertices, faces, g, f)


@numba.njit(cache=True, nogil=True)
def _face_boxes(vertices, faces):
    m = len(faces)
    low = np.empty((m, 3))
    high = np.empty((m, 3))
    finite = np.ones(m, dtype=np.bool_)
    for f in range(m):
        for axis in range(3):
            a = vertices[faces[f, 0], axis]
            b = vertices[faces[f, 1], axis]
            c = vertices[faces[f, 2], axis]
            low[f, axis] = min(a, min(b, c))
            high[f, axis] = max(a, max(b, c))
            if not (np.isfinite(a) and np.isfinite(b) and np.isfinite(c)):
                finite[f] = False
    return low, high, finite


@numba.njit(cache=True, nogil=True)
def _face_normals(vertices, faces):
    normals = np.empty((len(faces), 4))
    for f in range(len(faces)):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, az = vertices[a, 0], vertices[a, 1], vertices[a, 2]
        e1x, e1y, e1z = vertices[b, 0] - ax, vertices[b, 1] - ay, vertices[b, 2] - az
        e2x, e2y, e2z = vertices[c, 0] - ax, vertices[c, 1] - ay, vertices[c, 2] - az
        normals[f, 0] = e1y * e2z - e1z * e2y
        normals[f, 1] = e1z * e2x - e1x * e2z
        normals[f, 2] = e1x * e2y - e1y * e2x
        normals[f, 3] = np.sqrt(normals[f, 0] ** 2 + normals[f, 1] ** 2 + normals[f, 2] ** 2)
    return normals


@numba.njit(cache=True, nogil=True)
def _cell_range(low, high, origin, cell, shape):
    m = len(low)
    first = np.empty((m, 3), dtype=np.int64)
    last = np.empty((m, 3), dtype=np.int64)
    entries = 0
    for f in range(m):
        per_face = 1
        for axis in range(3):
            a = int(np.floor((low[f, axis] - origin[axis]) / cell))
            b = int(np.floor((high[f, axis] - origin[axis]) / cell))
            first[f, axis] = min(max(a, 0), shape[axis] - 1)
            last[f, axis] = min(max(b, 0), shape[axis] - 1)
            per_face *= last[f, axis] - first[f, axis] + 1
        entries += per_face
    return first, last, entries


@numba.njit(cache=True, nogil=True)
def _cell_lists(first, last, shape):
    """Faces of every grid cell (CSR: ``entry_face[entry_start[key]:entry_start[key + 1]]``)."""
    n_cells = shape[0] * shape[1] * shape[2]
    entry_start = np.zeros(n_cells + 1, dtype=np.int64)
    for f in range(len(first)):
        for ix in range(first[f, 0], last[f, 0] + 1):
            for iy in range(first[f, 1], last[f, 1] + 1):
                for iz in range(first[f, 2], last[f, 2] + 1):
                    entry_start[(ix * shape[1] + iy) * shape[2] + iz + 1] += 1
    for key in range(n_cells):
        entry_start[key + 1] += entry_start[key]
    fill = entry_start[:-1].copy()
    entry_face = np.empty(entry_start[-1], dtype=np.int64)
    for f in range(len(first)):
        for ix in range(first[f, 0], last[f, 0] + 1):
            for iy in range(first[f, 1], last[f, 1] + 1):
                for iz in range(first[f, 2], last[f, 2] + 1):
                    key = (ix * shape[1] + iy) * shape[2] + iz
                    entry_face[fill[key]] = f
                    fill[key] += 1
    return entry_face, entry_start


@numba.njit(cache=True, nogil=True)
def _candidate_pairs(vertices, faces, normals, low, high, shape, first_cell, entry_face, entry_start):
    found = np.empty((16, 2), dtype=np.int64)
    count = 0
    n_cells = len(entry_start) - 1
    for key in range(n_cells):
        begin, end = entry_start[key], entry_start[key + 1]
        if end - begin < 2:
            continue
        ix = key // (shape[1] * shape[2])
        iy = (key // shape[2]) % shape[1]
        iz = key % shape[2]
        for p in range(begin, end):
            f = entry_face[p]
            for q in range(p + 1, end):
                g = entry_face[q]
                overlap = True
                for axis in range(3):
                    if low[f, axis] > high[g, axis] or low[g, axis] > high[f, axis]:
                        overlap = False
                if not overlap:
                    continue
                shared = 0
                for k in range(3):
                    corner = faces[g, k]
                    if corner == faces[f, 0] or corner == faces[f, 1] or corner == faces[f, 2]:
                        shared += 1
                if shared >= 2:
                    continue  # every edge of both touches a shared vertex: never a crossing
                # report the pair only in the cell holding the low corner of the boxes' overlap
                # (floor is monotonic: that corner's cell is the larger of the first cells)
                home = (
                    max(first_cell[f, 0], first_cell[g, 0]) == ix
                    and max(first_cell[f, 1], first_cell[g, 1]) == iy
                    and max(first_cell[f, 2], first_cell[g, 2]) == iz
                )
                if not home:
                    continue
                size = 0.0
                for axis in range(3):
                    size = max(size, max(high[f, axis], high[g, axis]) - min(low[f, axis], low[g, axis]))
                if _pair_may_cross(vertices, faces, normals, f, g, size):
                    if count == len(found):
                        grown = np.empty((2 * len(found), 2), dtype=np.int64)
                        grown[:count] = found[:count]
                        found = grown
                    found[count, 0] = min(f, g)
                    found[count, 1] = max(f, g)
                    count += 1
    return found[:count]


CELL_FACTOR = 1.0  # grid cell edge / mean largest extent of a face's box


@numba.njit(cache=True, nogil=True)
def _crossing_pairs(vertices, faces, cell_factor):
    """All of :func:`crossing_candidate_pairs` in one compiled call (one cache entry to load)."""
    m = len(faces)
    low, high, finite = _face_boxes(vertices, faces)
    extent = 0.0
    origin = np.empty(3)
    top = np.empty(3)
    for axis in range(3):
        origin[axis] = np.inf
        top[axis] = -np.inf
    for f in range(m):
        largest = 0.0
        for axis in range(3):
            largest = max(largest, high[f, axis] - low[f, axis])
            origin[axis] = min(origin[axis], low[f, axis])
            top[axis] = max(top[axis], high[f, axis])
        extent += largest
    cell = max(cell_factor * extent / m, 1e-12)
    shape = np.empty(3, dtype=np.int64)
    while True:  # O(m) cells and O(m) cell entries, so memory stays linear in the faces
        cells = 1.0
        for axis in range(3):
            shape[axis] = int(np.floor((top[axis] - origin[axis]) / cell)) + 1
            cells *= shape[axis]
        if cells <= 8.0 * m + 64:
            first_cell, last_cell, entries = _cell_range(low, high, origin, cell, shape)
            if entries <= 32 * m:
                break
        cell *= 2.0
    entry_face, entry_start = _cell_lists(first_cell, last_cell, shape)
    return _candidate_pairs(
        vertices, faces, _face_normals(vertices, faces), low, high, shape, first_cell, entry_face, entry_start
    )


def crossing_candidate_pairs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k, 2) int64 face pairs (i < j) whose bounding boxes overlap and where an edge of one
    may cross the other (loose test); a superset of the pairs the exact test confirms.

    Parameters
    ----------
    vertices : (n, 3) float64, world mm.
    faces : (m, 3) int vertex indices.
    """
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if len(faces) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    corners = vertices[faces]
    finite = np.isfinite(corners).all(axis=(1, 2))
    if not finite.all():  # a face with a NaN or infinite corner crosses nothing in the exact test
        keep = np.flatnonzero(finite)
        return keep[crossing_candidate_pairs(vertices, faces[keep])]
    return _crossing_pairs(vertices, faces, CELL_FACTOR)
