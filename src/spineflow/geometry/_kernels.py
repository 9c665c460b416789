"""Compiled (numba) loops of the QC stage: quadric normal equations, face-pair pruning and
per-face triangle quality.

The kernels reproduce numbers that numpy code computed before them, bit for bit:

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
  is of that size). Pairs of faces that share one vertex are skipped when that vertex's fan is
  embedded (:func:`_embedded_fans`: one closed cycle of faces whose projections onto the plane
  normal to their summed normals wind once round it); two faces of such a fan meet only at the
  vertex. On smoothed and raw spine meshes that holds at 99.7 % of the vertices.
- :func:`face_angle_quality` computes each face's smallest angle and aspect ratio with the
  operations, in the order, of the numpy code ``spineflow.qc.metrics.triangle_quality`` had.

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


_FAN_ANGLE_MARGIN = 1e-5  # rad: smallest projected angle at the vertex of an embedded fan


@numba.njit(cache=True, nogil=True)
def _projected(vertices, corner, apex, wx, wy, wz):
    """Edge apex -> corner projected onto the plane normal to the unit vector w."""
    ex = vertices[corner, 0] - vertices[apex, 0]
    ey = vertices[corner, 1] - vertices[apex, 1]
    ez = vertices[corner, 2] - vertices[apex, 2]
    d = ex * wx + ey * wy + ez * wz
    return ex - d * wx, ey - d * wy, ez - d * wz


@numba.njit(cache=True, nogil=True)
def _turn(ax, ay, az, bx, by, bz, wx, wy, wz):
    """(a x b) . w: positive when b lies counter-clockwise of a seen from w."""
    return (ay * bz - az * by) * wx + (az * bx - ax * bz) * wy + (ax * by - ay * bx) * wz


@numba.njit(cache=True, nogil=True)
def _vertex_incidence(faces, n):
    """The faces at each of the ``n`` vertices (CSR, in face order): entries
    ``start[v]:start[v + 1]`` of ``incident`` (face) and ``corner`` (the vertex's position
    0-2 in that face)."""
    m = len(faces)
    start = np.zeros(n + 1, dtype=np.int64)
    for f in range(m):
        for k in range(3):
            start[faces[f, k] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    incident = np.empty(3 * m, dtype=np.int64)
    corner = np.empty(3 * m, dtype=np.int64)
    for f in range(m):
        for k in range(3):
            v = faces[f, k]
            incident[fill[v]] = f
            corner[fill[v]] = k
            fill[v] += 1
    return start, incident, corner


@numba.njit(cache=True, nogil=True)
def _embedded_fans(vertices, faces, normals):
    """(n,) bool: the faces around each vertex form one closed, consistently wound fan that
    projects without overlap onto the plane normal to their summed ``normals`` (m, 4): each
    face's projected angle at the vertex positive (its sine above :data:`_FAN_ANGLE_MARGIN`)
    and the faces winding round the vertex once. Two faces of such a fan that share only this
    vertex project into disjoint sectors, and each projects one-to-one, so they meet only at
    the vertex: they never cross."""
    n = len(vertices)
    start, incident, corner = _vertex_incidence(faces, n)
    after = np.empty(len(incident), dtype=np.int64)  # the corner after the vertex in its face
    before = np.empty(len(incident), dtype=np.int64)  # and the one before it
    for p in range(len(incident)):
        after[p] = faces[incident[p], (corner[p] + 1) % 3]
        before[p] = faces[incident[p], (corner[p] + 2) % 3]
    embedded = np.zeros(n, dtype=np.bool_)
    for v in range(n):
        begin, end = start[v], start[v + 1]
        k = end - begin
        if k < 3:
            continue
        ok = True
        for p in range(begin, end):
            if after[p] == v or before[p] == v or after[p] == before[p]:
                ok = False
            for q in range(p + 1, end):
                if after[p] == after[q] or before[p] == before[q]:
                    ok = False  # then a -> b is not a permutation of the link
        if not ok:
            continue
        # a -> b permutes the link vertices: its orbit through the first must hold all k
        first, current, steps = after[begin], before[begin], 1
        while current != first and steps <= k:
            found = False
            for q in range(begin, end):
                if after[q] == current:
                    current = before[q]
                    found = True
                    break
            if not found:
                break
            steps += 1
        if current != first or steps != k:
            continue
        wx, wy, wz = 0.0, 0.0, 0.0
        for p in range(begin, end):
            wx += normals[incident[p], 0]
            wy += normals[incident[p], 1]
            wz += normals[incident[p], 2]
        length = np.sqrt(wx * wx + wy * wy + wz * wz)
        if not length > 0.0:
            continue
        wx, wy, wz = wx / length, wy / length, wz / length
        # the sectors wind round the vertex sum(angles) / 2 pi times: as often as they hold
        # the direction r of the first link vertex (each sector half-open, [start, end))
        winding = 0
        rx, ry, rz = 0.0, 0.0, 0.0
        for p in range(begin, end):
            p1x, p1y, p1z = _projected(vertices, after[p], v, wx, wy, wz)
            p2x, p2y, p2z = _projected(vertices, before[p], v, wx, wy, wz)
            if p == begin:
                rx, ry, rz = p1x, p1y, p1z
            size = np.sqrt((p1x * p1x + p1y * p1y + p1z * p1z) * (p2x * p2x + p2y * p2y + p2z * p2z))
            if not _turn(p1x, p1y, p1z, p2x, p2y, p2z, wx, wy, wz) > _FAN_ANGLE_MARGIN * size:
                ok = False  # a sector below the margin or turning the wrong way
                break
            into = _turn(p1x, p1y, p1z, rx, ry, rz, wx, wy, wz)
            out = _turn(rx, ry, rz, p2x, p2y, p2z, wx, wy, wz)
            if p != begin and after[p] != first and before[p] != first:
                r_size = np.sqrt(rx * rx + ry * ry + rz * rz)
                reach = _FAN_ANGLE_MARGIN * r_size * np.sqrt(p1x * p1x + p1y * p1y + p1z * p1z)
                reach_out = _FAN_ANGLE_MARGIN * r_size * np.sqrt(p2x * p2x + p2y * p2y + p2z * p2z)
                ahead = p1x * rx + p1y * ry + p1z * rz > 0.0
                ahead_out = p2x * rx + p2y * ry + p2z * rz > 0.0
                if abs(into) < reach and ahead or abs(out) < reach_out and ahead_out:
                    ok = False  # a side of this sector too close to r to tell
                    break
            if into >= 0.0 and out > 0.0:
                winding += 1
        embedded[v] = ok and winding == 1
    return embedded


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
    """Faces of every grid cell (CSR: ``entry_face[entry_start[key]:entry_start[key + 1]]``),
    and per entry the axes on which the face's box starts in that cell (bits 1, 2, 4)."""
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
    entry_starts = np.empty(entry_start[-1], dtype=np.uint8)
    for f in range(len(first)):
        for ix in range(first[f, 0], last[f, 0] + 1):
            for iy in range(first[f, 1], last[f, 1] + 1):
                for iz in range(first[f, 2], last[f, 2] + 1):
                    key = (ix * shape[1] + iy) * shape[2] + iz
                    entry_face[fill[key]] = f
                    entry_starts[fill[key]] = (
                        (ix == first[f, 0]) * 1 + (iy == first[f, 1]) * 2 + (iz == first[f, 2]) * 4
                    )
                    fill[key] += 1
    return entry_face, entry_start, entry_starts


@numba.njit(cache=True, nogil=True)
def _candidate_pairs(vertices, faces, normals, low, high, entry_face, entry_start, entry_starts, embedded):
    found = np.empty((16, 2), dtype=np.int64)
    count = 0
    n_cells = len(entry_start) - 1
    for key in range(n_cells):
        begin, end = entry_start[key], entry_start[key + 1]
        if end - begin < 2:
            continue
        for p in range(begin, end):
            f = entry_face[p]
            for q in range(p + 1, end):
                # report the pair only in the cell holding the low corner of the boxes'
                # overlap: on each axis, one of the two boxes starts in this cell
                if entry_starts[p] | entry_starts[q] != 7:
                    continue
                g = entry_face[q]
                overlap = True
                for axis in range(3):
                    if low[f, axis] > high[g, axis] or low[g, axis] > high[f, axis]:
                        overlap = False
                if not overlap:
                    continue
                shared = 0
                common = -1
                for k in range(3):
                    corner = faces[g, k]
                    if corner == faces[f, 0] or corner == faces[f, 1] or corner == faces[f, 2]:
                        shared += 1
                        common = corner
                if shared >= 2:
                    continue  # every edge of both touches a shared vertex: never a crossing
                if shared == 1 and embedded[common]:
                    continue  # two faces of an embedded fan meet only at its vertex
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
    entry_face, entry_start, entry_starts = _cell_lists(first_cell, last_cell, shape)
    normals = _face_normals(vertices, faces)
    embedded = _embedded_fans(vertices, faces, normals)
    return _candidate_pairs(
        vertices, faces, normals, low, high, entry_face, entry_start, entry_starts, embedded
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


# --- triangle quality ----------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _corner_angle(ux, uy, uz, vx, vy, vz):
    """Angle (rad) at a corner between its edges -u and v: arctan2(|u x v|, -u . v), the dot
    product added (x + z) + y as ``np.einsum("ij,ij->i")`` adds it (:func:`einsum_order_matches`)."""
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    return np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), -((ux * vx + uz * vz) + uy * vy))


@numba.njit(cache=True, nogil=True)
def face_angle_quality(vertices, faces):
    """Per face: its smallest angle (degrees) and its aspect ratio R / (2 r) (1 for an
    equilateral triangle, inf for a degenerate one); (m,) float64 each.

    The operations and their order are those of the numpy code that came before it in
    ``spineflow.qc.metrics.triangle_quality``: the same numbers to the bit wherever numpy's
    einsum adds three products (x + z) + y (:func:`einsum_order_matches`) and its arctan2 is
    the C library's, within a few ulp else (numpy's AVX-512 arctan2 differs from libm by up to
    2 ulp). The kernel calls libm, so its bits do not depend on the CPU's SIMD extensions.

    Parameters
    ----------
    vertices : (n, 3) float64, world mm.
    faces : (m, 3) int64 vertex indices.
    """
    m = len(faces)
    min_angle = np.empty(m)
    aspect = np.empty(m)
    to_degrees = 180.0 / np.pi
    for f in range(m):
        p0, p1, p2 = faces[f, 0], faces[f, 1], faces[f, 2]
        # edge k runs from corner k to corner k + 1: the side opposite corner k + 2
        e0x = vertices[p1, 0] - vertices[p0, 0]
        e0y = vertices[p1, 1] - vertices[p0, 1]
        e0z = vertices[p1, 2] - vertices[p0, 2]
        e1x = vertices[p2, 0] - vertices[p1, 0]
        e1y = vertices[p2, 1] - vertices[p1, 1]
        e1z = vertices[p2, 2] - vertices[p1, 2]
        e2x = vertices[p0, 0] - vertices[p2, 0]
        e2y = vertices[p0, 1] - vertices[p2, 1]
        e2z = vertices[p0, 2] - vertices[p2, 2]
        angle0 = _corner_angle(e0x, e0y, e0z, e2x, e2y, e2z)
        angle1 = _corner_angle(e1x, e1y, e1z, e0x, e0y, e0z)
        angle2 = _corner_angle(e2x, e2y, e2z, e1x, e1y, e1z)
        min_angle[f] = min(min(angle0, angle1), angle2) * to_degrees
        a = np.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
        b = np.sqrt(e2x * e2x + e2y * e2y + e2z * e2z)
        c = np.sqrt(e0x * e0x + e0y * e0y + e0z * e0z)
        s = 0.5 * (a + b + c)
        heron = s * (s - a) * (s - b) * (s - c)
        area = np.sqrt(heron if not heron < 0.0 else 0.0)
        aspect[f] = (a * b * c) * s / (8.0 * area * area) if area > 0.0 else np.inf
    return min_angle, aspect


# --- topology -------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _root(parent, node):
    while parent[node] != node:
        parent[node] = parent[parent[node]]
        node = parent[node]
    return node


@numba.njit(cache=True, nogil=True)
def _join(parent, a, b):
    a, b = _root(parent, a), _root(parent, b)
    if a != b:
        parent[max(a, b)] = min(a, b)


@numba.njit(cache=True, nogil=True)
def topology_numbers(faces, n, key, order):
    """(boundary edges, non-manifold edges, inconsistent edges, non-manifold vertices,
    components) of a triangle mesh: faces (m >= 1, 3) int64, vertex indices below ``n``.

    ``key`` (3 m,) is the undirected key min * n + max of every directed edge (edge k of face
    f at k m + f) and ``order`` its argsort (numpy's sort is faster than numba's). The counts
    of ``spineflow.geometry.topology.topology_counts`` (see there), with union-find in place
    of scipy's connected components. A vertex repeated in a face joins that face's fan at its
    first corner; the face's other corners of it count as fans of their own."""
    m = len(faces)
    # corner[f, k]: the corner (3 f + first position of that vertex in face f)
    corner = np.empty((m, 3), dtype=np.int64)
    for f in range(m):
        corner[f, 0] = 3 * f
        corner[f, 1] = 3 * f + (0 if faces[f, 1] == faces[f, 0] else 1)
        corner[f, 2] = 3 * f + (0 if faces[f, 2] == faces[f, 0] else (1 if faces[f, 2] == faces[f, 1] else 2))
    corner_parent = np.arange(3 * m)
    face_parent = np.arange(m)
    boundary = 0
    nonmanifold = 0
    inconsistent = 0
    run = 0
    while run < 3 * m:
        end = run + 1
        while end < 3 * m and key[order[end]] == key[order[run]]:
            end += 1
        count = end - run
        if count == 1:
            boundary += 1
        elif count > 2:
            nonmanifold += 1
        else:
            one, other = order[run], order[run + 1]
            f1, k1 = one % m, one // m
            f2, k2 = other % m, other // m
            same_start = faces[f1, k1] == faces[f2, k2]
            if same_start:
                inconsistent += 1
                _join(corner_parent, corner[f1, k1], corner[f2, k2])
                _join(corner_parent, corner[f1, (k1 + 1) % 3], corner[f2, (k2 + 1) % 3])
            else:
                _join(corner_parent, corner[f1, k1], corner[f2, (k2 + 1) % 3])
                _join(corner_parent, corner[f1, (k1 + 1) % 3], corner[f2, k2])
            _join(face_parent, f1, f2)
        run = end
    fans = np.zeros(n, dtype=np.int64)
    for c in range(3 * m):
        if _root(corner_parent, c) == c:
            fans[faces[c // 3, c % 3]] += 1
    nonmanifold_vertices = 0
    for v in range(n):
        if fans[v] > 1:
            nonmanifold_vertices += 1
    components = 0
    for f in range(m):
        if _root(face_parent, f) == f:
            components += 1
    return boundary, nonmanifold, inconsistent, nonmanifold_vertices, components


# --- two-ring neighbourhoods --------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _sorted_adjacency(faces, n):
    """Vertex adjacency of the faces as canonical CSR (each row's columns sorted, unique; a
    vertex repeated in a face is its own neighbour), as scipy builds it from COO."""
    start = np.zeros(n + 1, dtype=np.int64)
    for f in range(len(faces)):
        for k in range(3):
            start[faces[f, k] + 1] += 2
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    column = np.empty(start[-1], dtype=np.int64)
    for f in range(len(faces)):
        for k in range(3):
            a, b = faces[f, k], faces[f, (k + 1) % 3]
            column[fill[a]] = b
            fill[a] += 1
            column[fill[b]] = a
            fill[b] += 1
    indptr = np.zeros(n + 1, dtype=np.int64)
    indices = np.empty(start[-1], dtype=np.int64)
    count = 0
    for v in range(n):
        begin, end = start[v], start[v + 1]
        for p in range(begin + 1, end):  # insertion sort: rows hold a dozen entries
            value = column[p]
            q = p - 1
            while q >= begin and column[q] > value:
                column[q + 1] = column[q]
                q -= 1
            column[q + 1] = value
        for p in range(begin, end):
            if p == begin or column[p] != column[p - 1]:
                indices[count] = column[p]
                count += 1
        indptr[v + 1] = count
    return indptr, indices[:count]


@numba.njit(cache=True, nogil=True)
def two_ring(faces, n):
    """The vertices within two edge rings of every vertex, itself excluded, in the order of
    scipy's ``(A + A @ A).tocsr()`` rows for the canonical adjacency A (its sparse product
    lists a row's columns in reverse order of first reach, and the general sum of a canonical
    and a non-canonical matrix lists them in reverse order of first reach over A's row, then
    the product's). Returns (neighbour (p,) int64 in CSR order, counts (n,) int64)."""
    indptr, indices = _sorted_adjacency(faces, n)
    seen_product = np.zeros(n, dtype=np.bool_)
    seen_sum = np.zeros(n, dtype=np.bool_)
    reached = np.empty(n, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    counts = np.zeros(n, dtype=np.int64)
    capacity = max(16, 24 * n)
    neighbour = np.empty(capacity, dtype=np.int64)
    total = 0
    for i in range(n):
        reach = 0
        for jj in range(indptr[i], indptr[i + 1]):
            j = indices[jj]
            for kk in range(indptr[j], indptr[j + 1]):
                k = indices[kk]
                if not seen_product[k]:
                    seen_product[k] = True
                    reached[reach] = k
                    reach += 1
        length = 0
        for jj in range(indptr[i], indptr[i + 1]):
            j = indices[jj]
            seen_sum[j] = True
            order[length] = j
            length += 1
        for r in range(reach - 1, -1, -1):  # the product's row, in its own order
            k = reached[r]
            seen_product[k] = False
            if not seen_sum[k]:
                seen_sum[k] = True
                order[length] = k
                length += 1
        if total + length > len(neighbour):
            grown = np.empty(2 * (total + length), dtype=np.int64)
            grown[:total] = neighbour[:total]
            neighbour = grown
        for r in range(length - 1, -1, -1):
            k = order[r]
            seen_sum[k] = False
            if k != i:
                neighbour[total] = k
                total += 1
                counts[i] += 1
    return neighbour[:total], counts


# --- faces folded flat -----------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def coplanar_fold_faces(vertices, faces, tolerance):
    """(m,) bool: :func:`spineflow.geometry.measures.coplanar_fold_mask` of every face, in one
    compiled pass (the neighbour across each edge found through the faces at its first
    corner): a face whose neighbour across an edge (the only other face on it) faces more
    than 90 degrees away and has its far corner within ``tolerance`` times the pair's
    longest edge of the face's plane."""
    m = len(faces)
    start, incident, _ = _vertex_incidence(faces, len(vertices))
    normals = _face_normals(vertices, faces)
    folded = np.zeros(m, dtype=np.bool_)
    for f in range(m):
        nx, ny, nz = normals[f, 0], normals[f, 1], normals[f, 2]
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        if not length > 0.0:
            continue
        longest = 0.0
        for k in range(3):
            p, q = faces[f, k], faces[f, (k + 1) % 3]
            side = 0.0
            for axis in range(3):
                side += (vertices[q, axis] - vertices[p, axis]) ** 2
            longest = max(longest, np.sqrt(side))
        for k in range(3):
            a, b = faces[f, k], faces[f, (k + 1) % 3]
            other, count = -1, 0
            for e in range(start[a], start[a + 1]):
                g = incident[e]
                if g != f and (faces[g, 0] == b or faces[g, 1] == b or faces[g, 2] == b):
                    other = g
                    count += 1
            if count != 1:
                continue
            if nx * normals[other, 0] + ny * normals[other, 1] + nz * normals[other, 2] >= 0.0:
                continue
            far = -1
            for j in range(3):
                if faces[other, j] != a and faces[other, j] != b:
                    far = faces[other, j]
            if far < 0:
                continue
            dx = vertices[far, 0] - vertices[a, 0]
            dy = vertices[far, 1] - vertices[a, 1]
            dz = vertices[far, 2] - vertices[a, 2]
            scale = max(longest, np.sqrt(dx * dx + dy * dy + dz * dz))
            if abs(nx * dx + ny * dy + nz * dz) / length <= tolerance * scale:
                folded[f] = True
    return folded
