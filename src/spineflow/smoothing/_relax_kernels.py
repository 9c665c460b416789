"""Compiled (numba) loops of the tangential relaxation (:mod:`spineflow.smoothing.relaxation`).

Each kernel computes, face by face or vertex by vertex, the numbers the vectorised numpy code of
the relaxation computed before them, bit for bit, in numpy's evaluation order on this numpy
(checked by ``tests/test_relaxation.py`` against the numpy expressions):

- a cross product as ``np.cross`` (``a1 b2 - a2 b1``, ...); a row norm as ``np.linalg.norm(x,
  axis=1)``, ``sqrt((x^2 + y^2) + z^2)``; a row dot product as ``np.einsum("ij,ij->i")``, and a
  3 x 3 projector times a vector as ``np.einsum("ijk,ik->ij")``, both ``(x + z) + y``
  (:func:`spineflow.geometry._kernels.einsum_order_matches`); a face centroid as
  ``corners.mean(axis=1)``, ``((a + b) + c) / 3``;
- a per-vertex sum over its faces as ``np.bincount`` over ``faces.ravel()``: in the order of
  the flat corner index, which is the order of the vertex's run in the stable incidence
  (``indptr``, ``face_of``: the faces at vertex ``i`` are ``face_of[indptr[i]:indptr[i + 1]]``).

Two kernels replace other computations instead: :func:`tensor_projectors` solves the 3 x 3
eigenproblems in closed form (``np.linalg.eigh`` to 1e-9), :func:`closest_reference_points`
searches the reference surface locally in float64 (open3d's global float32 search to 1e-5 mm).

The smallest angles take ``np.arcsin`` of the sines these kernels return, in numpy (its
vectorised arcsin differs from the C library's in the last bit for some inputs): each guard
round is two kernel calls with one numpy call between them.

Compiled functions are cached on disk (``cache=True``) in the folder
:mod:`spineflow.geometry._kernels` chooses.
"""

from __future__ import annotations

import numpy as np

from ..geometry import _kernels  # noqa: F401  (chooses numba's cache folder before numba is imported)

import numba  # noqa: E402

TURNED_COSINE = 0.1  # spineflow.smoothing.relaxation.TURNED_COSINE (a constant here: numba caches it)


@numba.njit(cache=True, nogil=True)
def per_vertex_sums(faces, values, n):
    """(n, k) sums of the per-face ``values`` (m, k) over each vertex's faces, added in the
    order of the flat corner index (``np.bincount(faces.ravel(), np.repeat(column, 3))``)."""
    sums = np.zeros((n, values.shape[1]))
    for f in range(len(faces)):
        for c in range(3):
            i = faces[f, c]
            for k in range(values.shape[1]):
                sums[i, k] += values[f, k]
    return sums


@numba.njit(cache=True, nogil=True, inline="always")
def _eigenvector(t, value):
    """Unit eigenvector of the symmetric 3 x 3 ``t`` for its simple eigenvalue ``value``:
    the longest cross product of two rows of ``t - value I``."""
    r = t.copy()
    for k in range(3):
        r[k, k] -= value
    best = -1.0
    vx = vy = vz = 0.0
    for a, b in ((0, 1), (0, 2), (1, 2)):
        cx = r[a, 1] * r[b, 2] - r[a, 2] * r[b, 1]
        cy = r[a, 2] * r[b, 0] - r[a, 0] * r[b, 2]
        cz = r[a, 0] * r[b, 1] - r[a, 1] * r[b, 0]
        length = cx * cx + cy * cy + cz * cz
        if length > best:
            best, vx, vy, vz = length, cx, cy, cz
    length = np.sqrt(best)
    if length == 0.0:
        return 0.0, 0.0, 0.0
    return vx / length, vy / length, vz / length


@numba.njit(cache=True, nogil=True)
def tensor_projectors(tensors, weight, ratio):
    """Projectors (n, 3, 3) and features (n,) int8 of the normal tensors (n, 3, 3)
    (``relaxation.motion_projectors``), eigenvalues ``l1 >= l2 >= l3`` in closed form
    (the trigonometric solution of the characteristic cubic): 0 flat (``l2 <= ratio l1``):
    ``I - v1 v1^T``; 1 ridge (``l3 <= ratio l1 < l2``): ``v3 v3^T``; 2 corner (``l3 >
    ratio l1``) and zero ``weight``: 0."""
    n = len(tensors)
    projectors = np.zeros((n, 3, 3))
    feature = np.zeros(n, dtype=np.int8)
    for i in range(n):
        t = tensors[i]
        off = t[0, 1] * t[0, 1] + t[0, 2] * t[0, 2] + t[1, 2] * t[1, 2]
        q = (t[0, 0] + t[1, 1] + t[2, 2]) / 3.0
        d0, d1, d2 = t[0, 0] - q, t[1, 1] - q, t[2, 2] - q
        p = np.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off) / 6.0)
        if p == 0.0:
            largest = middle = smallest = q
        else:
            b00, b11, b22 = d0 / p, d1 / p, d2 / p
            b01, b02, b12 = t[0, 1] / p, t[0, 2] / p, t[1, 2] / p
            half_det = 0.5 * (
                b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
            )
            phi = np.arccos(min(1.0, max(-1.0, half_det))) / 3.0
            largest = q + 2.0 * p * np.cos(phi)
            smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
            middle = 3.0 * q - largest - smallest
        top = max(largest, 1e-300)
        if weight[i] <= 0 or smallest > ratio * top:
            feature[i] = 2 if smallest > ratio * top else 0
            continue
        if middle > ratio * top:
            feature[i] = 1
            x, y, z = _eigenvector(t, smallest)
            v = (x, y, z)
            for a in range(3):
                for b in range(3):
                    projectors[i, a, b] = v[a] * v[b]
        else:
            x, y, z = _eigenvector(t, largest)
            v = (x, y, z)
            for a in range(3):
                for b in range(3):
                    projectors[i, a, b] = (1.0 if a == b else 0.0) - v[a] * v[b]
    return projectors, feature


@numba.njit(cache=True, nogil=True)
def _state_of_face(vertices, faces, f, reference_normals, raw_normals, normals, turned, sines):
    """Area vector, turned bits and smallest-angle sine of face ``f`` into ``normals[f]``,
    ``turned[f]`` (bit 1: against ``reference_normals``, bit 2: against ``raw_normals`` if it
    has rows) and ``sines[f]`` (``relaxation._face_state`` / ``smallest_angles``)."""
    a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
    ax, ay, az = vertices[a, 0], vertices[a, 1], vertices[a, 2]
    bx, by, bz = vertices[b, 0], vertices[b, 1], vertices[b, 2]
    cx, cy, cz = vertices[c, 0], vertices[c, 1], vertices[c, 2]
    e1x, e1y, e1z = bx - ax, by - ay, bz - az
    e2x, e2y, e2z = cx - ax, cy - ay, cz - az
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    normals[f, 0] = nx
    normals[f, 1] = ny
    normals[f, 2] = nz
    length = np.sqrt((nx * nx + ny * ny) + nz * nz)
    rx, ry, rz = reference_normals[f, 0], reference_normals[f, 1], reference_normals[f, 2]
    bits = 1 if (nx * rx + nz * rz) + ny * ry <= TURNED_COSINE * length else 0
    if len(raw_normals):
        rx, ry, rz = raw_normals[f, 0], raw_normals[f, 1], raw_normals[f, 2]
        if (nx * rx + nz * rz) + ny * ry <= 0:
            bits += 2
    turned[f] = bits
    # sides a: b - a, b: c - b, c: a - c; the smallest angle is opposite the shortest side
    s1 = (e1x * e1x + e1z * e1z) + e1y * e1y
    dx, dy, dz = cx - bx, cy - by, cz - bz
    s2 = (dx * dx + dz * dz) + dy * dy
    dx, dy, dz = ax - cx, ay - cy, az - cz
    s3 = (dx * dx + dz * dz) + dy * dy
    shortest = min(min(s1, s2), s3)
    others = s1 * s2 * s3 / max(shortest, 1e-300)
    sines[f] = length / np.sqrt(max(others, 1e-300))


@numba.njit(cache=True, nogil=True)
def face_states(vertices, faces, reference_normals, raw_normals, normals, turned, sines):
    """:func:`_state_of_face` of every face."""
    for f in range(len(faces)):
        _state_of_face(vertices, faces, f, reference_normals, raw_normals, normals, turned, sines)


@numba.njit(cache=True, nogil=True)
def faces_at_states(
    vertices,
    faces,
    changed,
    indptr,
    face_of,
    face_mark,
    reference_normals,
    raw_normals,
    normals,
    turned,
    sines,
):
    """The faces at the ``changed`` vertices (each once, in no particular order), with their
    :func:`_state_of_face` updated; ``face_mark`` (m,) bool scratch, False on entry and exit."""
    count = 0
    for i in changed:
        count += indptr[i + 1] - indptr[i]
    check = np.empty(count, dtype=np.int64)
    count = 0
    for i in changed:
        for p in range(indptr[i], indptr[i + 1]):
            f = face_of[p]
            if not face_mark[f]:
                face_mark[f] = True
                check[count] = f
                count += 1
    check = check[:count]
    for f in check:
        face_mark[f] = False
        _state_of_face(vertices, faces, f, reference_normals, raw_normals, normals, turned, sines)
    return check


@numba.njit(cache=True, nogil=True)
def vertex_floor(angles, indptr, face_of, guard_angle):
    """(n,) ``min(smallest angle over the vertex's faces, guard_angle)`` (``guard_angle``
    for a vertex without faces)."""
    n = len(indptr) - 1
    floor = np.empty(n)
    for i in range(n):
        low = np.inf
        for p in range(indptr[i], indptr[i + 1]):
            low = min(low, angles[face_of[p]])
        floor[i] = min(low, guard_angle)
    return floor


@numba.njit(cache=True, nogil=True)
def _guard_turned_one(vertices, guard_faces, guard_points, guard_normals, g):
    n = len(vertices)
    p = np.empty((3, 3))
    for k in range(3):
        corner = guard_faces[g, k]
        for axis in range(3):
            p[k, axis] = vertices[corner, axis] if corner < n else guard_points[corner - n, axis]
    e1x, e1y, e1z = p[1, 0] - p[0, 0], p[1, 1] - p[0, 1], p[1, 2] - p[0, 2]
    e2x, e2y, e2z = p[2, 0] - p[0, 0], p[2, 1] - p[0, 1], p[2, 2] - p[0, 2]
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    return (nx * guard_normals[g, 0] + nz * guard_normals[g, 2]) + ny * guard_normals[g, 1] <= 0


@numba.njit(cache=True, nogil=True)
def guard_turned(vertices, guard_faces, guard_points, guard_normals):
    """(k,) bool: guard triangles turned over against their raw normals
    (``relaxation._guard_turned``)."""
    result = np.empty(len(guard_faces), dtype=np.bool_)
    for g in range(len(guard_faces)):
        result[g] = _guard_turned_one(vertices, guard_faces, guard_points, guard_normals, g)
    return result


@numba.njit(cache=True, nogil=True)
def revert_round(
    proposal,
    current,
    faces,
    check,
    turned,
    turned_before,
    angles,
    floor,
    indptr,
    face_of,
    vertex_mark,
    guard_faces,
    guard_points,
    guard_normals,
    guard_before,
):
    """One round of the guard: the vertices of newly turned ``check`` faces, the vertices of
    ``check`` faces whose smallest angle fell below their ``floor``, and the own-surface corners
    of newly turned guard triangles, as far as they moved (``proposal`` differs from
    ``current``), are put back to ``current``. Returns them (each once, in no particular
    order). ``vertex_mark`` (n,) uint8 scratch, 0 on entry and exit (1: reverted, 2: looked at
    and kept)."""
    n = len(current)
    seen = np.empty(3 * len(check) + 3 * len(guard_faces), dtype=np.int64)
    count = 0
    for f in check:
        newly = (turned[f] & ~turned_before[f]) != 0
        for k in range(3):
            i = faces[f, k]
            if vertex_mark[i] == 1 or (vertex_mark[i] == 2 and not newly):
                continue
            if (
                proposal[i, 0] == current[i, 0]
                and proposal[i, 1] == current[i, 1]
                and proposal[i, 2] == current[i, 2]
            ):
                continue  # did not move: nothing to put back
            hit = newly
            if not hit:
                low = np.inf
                for p in range(indptr[i], indptr[i + 1]):
                    low = min(low, angles[face_of[p]])
                hit = low < floor[i]
            if vertex_mark[i] == 0:
                seen[count] = i
                count += 1
            vertex_mark[i] = 1 if hit else 2
    for g in range(len(guard_faces)):
        if guard_before[g]:
            continue
        if _guard_turned_one(proposal, guard_faces, guard_points, guard_normals, g):
            for k in range(3):
                i = guard_faces[g, k]
                if i >= n or vertex_mark[i] == 1:
                    continue
                if (
                    proposal[i, 0] == current[i, 0]
                    and proposal[i, 1] == current[i, 1]
                    and proposal[i, 2] == current[i, 2]
                ):
                    continue
                if vertex_mark[i] == 0:
                    seen[count] = i
                    count += 1
                vertex_mark[i] = 1
    reverted = np.empty(count, dtype=np.int64)
    kept = 0
    for q in range(count):
        i = seen[q]
        if vertex_mark[i] == 1:
            reverted[kept] = i
            kept += 1
        vertex_mark[i] = 0
    reverted = reverted[:kept]
    for i in reverted:
        for axis in range(3):
            proposal[i, axis] = current[i, axis]
    return reverted


@numba.njit(cache=True, nogil=True)
def free_queries(current, faces, normals, indptr, face_of, free_index, projectors, step):
    """(k, 3) float64 query points of the free vertices: each steps ``step`` of the way to the
    area-weighted centroid of its faces, restricted by its projector (``relaxation._iterate``)."""
    m = len(faces)
    area = np.empty(m)
    centroid = np.empty((m, 3))
    for f in range(m):
        nx, ny, nz = normals[f, 0], normals[f, 1], normals[f, 2]
        area[f] = np.sqrt((nx * nx + ny * ny) + nz * nz)
        for axis in range(3):
            centroid[f, axis] = (
                (current[faces[f, 0], axis] + current[faces[f, 1], axis]) + current[faces[f, 2], axis]
            ) / 3.0
    query = np.empty((len(free_index), 3))
    move = np.empty(3)
    for q in range(len(free_index)):
        i = free_index[q]
        weight = 0.0
        tx = 0.0
        ty = 0.0
        tz = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            f = face_of[p]
            weight += area[f]
            tx += centroid[f, 0] * area[f]
            ty += centroid[f, 1] * area[f]
            tz += centroid[f, 2] * area[f]
        if weight > 0:
            tx /= weight
            ty /= weight
            tz /= weight
        else:
            tx, ty, tz = current[i, 0], current[i, 1], current[i, 2]
        move[0] = step * (tx - current[i, 0])
        move[1] = step * (ty - current[i, 1])
        move[2] = step * (tz - current[i, 2])
        for r in range(3):
            projected = (projectors[i, r, 0] * move[0] + projectors[i, r, 2] * move[2]) + (
                projectors[i, r, 1] * move[1]
            )
            query[q, r] = current[i, r] + projected
    return query


@numba.njit(cache=True, nogil=True)
def opening_queries(current, faces, opened, opened_face, vertex_normals, tangent_planes, tan_target):
    """(k, 3) query points that open face ``opened_face[q]`` at its corner ``opened[q]``:
    the corner moved away from the line through the face's other two corners (on the side
    where the face is oriented with the corner's reference normal), in its tangent plane,
    to the height at which the face's smaller base angle has tangent ``tan_target``; a
    corner already that high stays. World mm."""
    query = np.empty((len(opened), 3))
    for q in range(len(opened)):
        i, f = opened[q], opened_face[q]
        k = 0
        while faces[f, k] != i:
            k += 1
        a, b = faces[f, (k + 1) % 3], faces[f, (k + 2) % 3]
        ex, ey, ez = (
            current[b, 0] - current[a, 0],
            current[b, 1] - current[a, 1],
            current[b, 2] - current[a, 2],
        )
        nx, ny, nz = vertex_normals[i, 0], vertex_normals[i, 1], vertex_normals[i, 2]
        dx, dy, dz = ny * ez - nz * ey, nz * ex - nx * ez, nx * ey - ny * ex  # n x (b - a)
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        base = np.sqrt(ex * ex + ey * ey + ez * ez)
        px, py, pz = (
            current[i, 0] - current[a, 0],
            current[i, 1] - current[a, 1],
            current[i, 2] - current[a, 2],
        )
        rise = 0.0
        if length > 0.0 and base > 0.0:
            dx, dy, dz = dx / length, dy / length, dz / length
            height = px * dx + py * dy + pz * dz
            along = (px * ex + py * ey + pz * ez) / base
            reach = max(abs(along), abs(base - along))
            rise = max(0.0, tan_target * reach - height)
        move = (rise * dx, rise * dy, rise * dz) if rise > 0.0 else (0.0, 0.0, 0.0)
        for r in range(3):
            query[q, r] = current[i, r] + (
                (tangent_planes[i, r, 0] * move[0] + tangent_planes[i, r, 2] * move[2])
                + tangent_planes[i, r, 1] * move[1]
            )
    return query


@numba.njit(cache=True, nogil=True)
def land_free(proposal, current, free_index, landed, on_face, face_unit_normals, vertex_normals):
    """Put each free vertex on its closest reference point ``landed`` (k, 3), unless that
    lies on face ``on_face`` turned away from the vertex's reference normal (a fold)."""
    for q in range(len(free_index)):
        i = free_index[q]
        f = on_face[q]
        facing = (
            face_unit_normals[f, 0] * vertex_normals[i, 0] + face_unit_normals[f, 2] * vertex_normals[i, 2]
        ) + (face_unit_normals[f, 1] * vertex_normals[i, 1])
        for axis in range(3):
            proposal[i, axis] = landed[q, axis] if facing > 0 else current[i, axis]


@numba.njit(cache=True, nogil=True, inline="always")
def _closest_on_triangle(px, py, pz, reference, faces, f):
    """The point of face ``f`` closest to ``(px, py, pz)`` (Ericson, Real-Time Collision
    Detection, 5.1.5: by the Voronoi region of the point), world mm."""
    a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
    ax, ay, az = reference[a, 0], reference[a, 1], reference[a, 2]
    abx, aby, abz = reference[b, 0] - ax, reference[b, 1] - ay, reference[b, 2] - az
    acx, acy, acz = reference[c, 0] - ax, reference[c, 1] - ay, reference[c, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = px - reference[b, 0], py - reference[b, 1], pz - reference[b, 2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return reference[b, 0], reference[b, 1], reference[b, 2]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return ax + t * abx, ay + t * aby, az + t * abz
    cpx, cpy, cpz = px - reference[c, 0], py - reference[c, 1], pz - reference[c, 2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return reference[c, 0], reference[c, 1], reference[c, 2]
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return ax + t * acx, ay + t * acy, az + t * acz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        bx, by, bz = reference[b, 0], reference[b, 1], reference[b, 2]
        return (
            bx + t * (reference[c, 0] - bx),
            by + t * (reference[c, 1] - by),
            bz + t * (reference[c, 2] - bz),
        )
    total = va + vb + vc
    if total <= 0.0:  # a degenerate face: its corner nearest the point
        best, bx, by, bz = np.inf, ax, ay, az
        for corner in (a, b, c):
            dx, dy, dz = px - reference[corner, 0], py - reference[corner, 1], pz - reference[corner, 2]
            d = dx * dx + dy * dy + dz * dz
            if d < best:
                best, bx, by, bz = d, reference[corner, 0], reference[corner, 1], reference[corner, 2]
        return bx, by, bz
    v = vb / total
    w = vc / total
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w


@numba.njit(cache=True, nogil=True)
def face_spheres(reference, faces, own_count):
    """(own_count, 4) bounding sphere of each own face: centroid and the largest
    centroid-to-corner distance (grown by 1e-9 mm), world mm."""
    spheres = np.empty((own_count, 4))
    for f in range(own_count):
        for axis in range(3):
            spheres[f, axis] = (
                reference[faces[f, 0], axis] + reference[faces[f, 1], axis] + reference[faces[f, 2], axis]
            ) / 3.0
        radius = 0.0
        for corner in range(3):
            u = faces[f, corner]
            dx = reference[u, 0] - spheres[f, 0]
            dy = reference[u, 1] - spheres[f, 1]
            dz = reference[u, 2] - spheres[f, 2]
            radius = max(radius, np.sqrt(dx * dx + dy * dy + dz * dz))
        spheres[f, 3] = radius + 1e-9
    return spheres


@numba.njit(cache=True, nogil=True)
def closest_reference_points(
    query, free_index, reference, faces, spheres, indptr, face_of, landed_face, stamp
):
    """The reference surface's closest points (k, 3) float64 to the ``query`` points (k, 3)
    of the ``free_index`` vertices, world mm, and their faces (k,) int64.

    Searched locally: over the faces that share a corner with the face the vertex landed on
    last (``landed_face`` (n,), updated), walking on while the best face changes (a step
    moves a vertex less than one triangle). Only own faces count (``f < len(spheres)``,
    their bounding spheres (:func:`face_spheres`) skip the faces that cannot be nearer);
    ``indptr``/``face_of`` is the incidence of ``faces``; ``stamp`` (m + 1,) int64 scratch."""
    own_count = len(spheres)
    points = np.empty((len(free_index), 3))
    on_face = np.empty(len(free_index), dtype=np.int64)
    mark = stamp[0]
    for q in range(len(free_index)):
        i = free_index[q]
        px, py, pz = query[q, 0], query[q, 1], query[q, 2]
        centre = landed_face[i]
        mark += 1
        stamp[centre + 1] = mark
        bx, by, bz = _closest_on_triangle(px, py, pz, reference, faces, centre)
        best = ((px - bx) * (px - bx) + (py - by) * (py - by)) + (pz - bz) * (pz - bz)
        best_face = centre
        for _walk in range(8):
            for corner in range(3):
                u = faces[centre, corner]
                for p in range(indptr[u], indptr[u + 1]):
                    g = face_of[p]
                    if g >= own_count or stamp[g + 1] == mark:
                        continue
                    stamp[g + 1] = mark
                    dx, dy, dz = px - spheres[g, 0], py - spheres[g, 1], pz - spheres[g, 2]
                    reach = np.sqrt(dx * dx + dy * dy + dz * dz) - spheres[g, 3]
                    if reach > 0.0 and reach * reach >= best:
                        continue
                    x, y, z = _closest_on_triangle(px, py, pz, reference, faces, g)
                    d = ((px - x) * (px - x) + (py - y) * (py - y)) + (pz - z) * (pz - z)
                    if d < best:
                        best, best_face, bx, by, bz = d, g, x, y, z
            if best_face == centre:
                break
            centre = best_face
        points[q, 0], points[q, 1], points[q, 2] = bx, by, bz
        on_face[q] = best_face
        landed_face[i] = best_face
    stamp[0] = mark
    return points, on_face


@numba.njit(cache=True, nogil=True)
def _closest_on_segment(px, py, pz, a, b):
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    length2 = (abx * abx + abz * abz) + aby * aby
    dx, dy, dz = px - a[0], py - a[1], pz - a[2]
    t = ((dx * abx + dz * abz) + dy * aby) / max(length2, 1e-300)
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    return a[0] + t * abx, a[1] + t * aby, a[2] + t * abz


@numba.njit(cache=True, nogil=True)
def line_moves(
    proposal, current, reference, line_index, line_neighbours, prev_reference, next_reference, step
):
    """Border-line vertices: a step towards the middle of their two line neighbours, along
    the line, put back on the nearer of their two reference segments."""
    for q in range(len(line_index)):
        i = line_index[q]
        b = line_neighbours[i, 0]
        c = line_neighbours[i, 1]
        dx = current[c, 0] - current[b, 0]
        dy = current[c, 1] - current[b, 1]
        dz = current[c, 2] - current[b, 2]
        length = np.sqrt((dx * dx + dy * dy) + dz * dz)
        if length > 0:
            dx /= length
            dy /= length
            dz /= length
        else:
            dx = dy = dz = 0.0
        mx = 0.5 * (current[b, 0] + current[c, 0]) - current[i, 0]
        my = 0.5 * (current[b, 1] + current[c, 1]) - current[i, 1]
        mz = 0.5 * (current[b, 2] + current[c, 2]) - current[i, 2]
        along = step * ((mx * dx + mz * dz) + my * dy)
        px = current[i, 0] + along * dx
        py = current[i, 1] + along * dy
        pz = current[i, 2] + along * dz
        fx, fy, fz = _closest_on_segment(px, py, pz, prev_reference[q], reference[i])
        sx, sy, sz = _closest_on_segment(px, py, pz, reference[i], next_reference[q])
        ex, ey, ez = fx - px, fy - py, fz - pz
        gx, gy, gz = sx - px, sy - py, sz - pz
        if (ex * ex + ez * ez) + ey * ey <= (gx * gx + gz * gz) + gy * gy:
            proposal[i, 0], proposal[i, 1], proposal[i, 2] = fx, fy, fz
        else:
            proposal[i, 0], proposal[i, 1], proposal[i, 2] = sx, sy, sz


# --- crossings of rescued faces (relaxation._undo_crossings) ----------------------------------


@numba.njit(cache=True, nogil=True)
def _segment_crosses(vertices, s, e, a, b, c, eps):
    """``spineflow.geometry.intersection.segments_cross_triangles`` for one segment and one
    triangle (vertex numbers), in its evaluation order."""
    ax, ay, az = vertices[a, 0], vertices[a, 1], vertices[a, 2]
    e1x, e1y, e1z = vertices[b, 0] - ax, vertices[b, 1] - ay, vertices[b, 2] - az
    e2x, e2y, e2z = vertices[c, 0] - ax, vertices[c, 1] - ay, vertices[c, 2] - az
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    s0x, s0y, s0z = vertices[s, 0], vertices[s, 1], vertices[s, 2]
    s1x, s1y, s1z = vertices[e, 0], vertices[e, 1], vertices[e, 2]
    qx, qy, qz = s0x - ax, s0y - ay, s0z - az
    d0 = (nx * qx + nz * qz) + ny * qy
    qx, qy, qz = s1x - ax, s1y - ay, s1z - az
    d1 = (nx * qx + nz * qz) + ny * qy
    dx, dy, dz = s1x - s0x, s1y - s0y, s1z - s0z
    scale = np.sqrt((nx * nx + ny * ny) + nz * nz) * np.sqrt((dx * dx + dy * dy) + dz * dz)
    crossing = d0 * d1 < 0 and abs(d0 - d1) > eps * scale
    if not crossing:
        return False
    denominator = d0 - d1
    t = d0 / (1.0 if denominator == 0 else denominator)
    px, py, pz = s0x + t * dx, s0y + t * dy, s0z + t * dz
    area2 = (nx * nx + nz * nz) + ny * ny
    if not area2 > 0:
        area2 = np.inf
    bx, by, bz = vertices[b, 0] - px, vertices[b, 1] - py, vertices[b, 2] - pz
    cx, cy, cz = vertices[c, 0] - px, vertices[c, 1] - py, vertices[c, 2] - pz
    wx, wy, wz = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx
    u = ((wx * nx + wz * nz) + wy * ny) / area2
    qx, qy, qz = ax - px, ay - py, az - pz
    wx, wy, wz = cy * qz - cz * qy, cz * qx - cx * qz, cx * qy - cy * qx
    v = ((wx * nx + wz * nz) + wy * ny) / area2
    w = 1.0 - u - v
    return u > eps and v > eps and w > eps and t > eps and t < 1 - eps


@numba.njit(cache=True, nogil=True)
def _edges_cross(vertices, faces, one, other):
    a, b, c = faces[other, 0], faces[other, 1], faces[other, 2]
    for k in range(3):
        start = faces[one, k]
        end = faces[one, (k + 1) % 3]
        if start == a or start == b or start == c or end == a or end == b or end == c:
            continue
        if _segment_crosses(vertices, start, end, a, b, c, 1e-9):
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _faces_cross(vertices, faces, f, g):
    """``spineflow.geometry.intersection.faces_intersect`` for one pair of faces."""
    return _edges_cross(vertices, faces, f, g) or _edges_cross(vertices, faces, g, f)


@numba.njit(cache=True, nogil=True)
def largest_corner_distance(vertices, faces):
    """Largest distance (mm) of a face corner from its face's centroid."""
    largest = 0.0
    for f in range(len(faces)):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        cx = ((vertices[a, 0] + vertices[b, 0]) + vertices[c, 0]) / 3.0
        cy = ((vertices[a, 1] + vertices[b, 1]) + vertices[c, 1]) / 3.0
        cz = ((vertices[a, 2] + vertices[b, 2]) + vertices[c, 2]) / 3.0
        for k in range(3):
            i = faces[f, k]
            dx, dy, dz = vertices[i, 0] - cx, vertices[i, 1] - cy, vertices[i, 2] - cz
            distance = np.sqrt((dx * dx + dy * dy) + dz * dz)
            if distance > largest or np.isnan(distance):
                largest = distance
    return largest


@numba.njit(cache=True, nogil=True)
def crossing_faces(vertices, faces, near, reach):
    """(m,) bool: faces that cross another face whose centroid is within ``reach`` (mm) of
    theirs, where one of the two is a ``near`` (m,) bool face (the pairs
    ``relaxation._undo_crossings`` tested with a k-d tree, here from a grid of cells of
    edge ``reach`` or more). Pairs whose bounding boxes (grown by 1e-6 mm) are apart are
    not tested: a crossing point lies strictly inside both faces."""
    m = len(faces)
    centre = np.empty((m, 3))
    box_low = np.empty((m, 3))
    box_high = np.empty((m, 3))
    for f in range(m):
        for axis in range(3):
            x0, x1, x2 = vertices[faces[f, 0], axis], vertices[faces[f, 1], axis], vertices[faces[f, 2], axis]
            centre[f, axis] = ((x0 + x1) + x2) / 3.0
            box_low[f, axis] = min(x0, x1, x2) - 1e-6
            box_high[f, axis] = max(x0, x1, x2) + 1e-6
    crossing = np.zeros(m, dtype=np.bool_)
    if m == 0 or not reach > 0:
        return crossing
    finite = np.empty(m, dtype=np.bool_)
    low = np.full(3, np.inf)
    high = np.full(3, -np.inf)
    for f in range(m):
        finite[f] = np.isfinite(centre[f, 0]) and np.isfinite(centre[f, 1]) and np.isfinite(centre[f, 2])
        if finite[f]:  # a face with a non-finite corner crosses nothing
            for axis in range(3):
                low[axis] = min(low[axis], centre[f, axis])
                high[axis] = max(high[axis], centre[f, axis])
    # cells of edge >= reach (a pair within reach lies in neighbouring cells), at most ~8 m
    size = reach
    shape = np.empty(3, dtype=np.int64)
    while True:
        cells = 1.0
        for axis in range(3):
            shape[axis] = int((high[axis] - low[axis]) / size) + 1 if high[axis] >= low[axis] else 1
            cells *= shape[axis]
        if cells <= 8.0 * m + 64:
            break
        size *= 2.0
    cell = np.zeros((m, 3), dtype=np.int64)
    start = np.zeros(shape[0] * shape[1] * shape[2] + 1, dtype=np.int64)
    for f in range(m):
        if finite[f]:
            for axis in range(3):
                cell[f, axis] = min(int((centre[f, axis] - low[axis]) / size), shape[axis] - 1)
            start[(cell[f, 0] * shape[1] + cell[f, 1]) * shape[2] + cell[f, 2] + 1] += 1
    for k in range(len(start) - 1):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    members = np.empty(start[-1], dtype=np.int64)
    for f in range(m):
        if finite[f]:
            k = (cell[f, 0] * shape[1] + cell[f, 1]) * shape[2] + cell[f, 2]
            members[fill[k]] = f
            fill[k] += 1
    reach2 = reach * reach
    for f in range(m):
        if not near[f] or not finite[f]:
            continue
        for ix in range(max(cell[f, 0] - 1, 0), min(cell[f, 0] + 2, shape[0])):
            for iy in range(max(cell[f, 1] - 1, 0), min(cell[f, 1] + 2, shape[1])):
                for iz in range(max(cell[f, 2] - 1, 0), min(cell[f, 2] + 2, shape[2])):
                    k = (ix * shape[1] + iy) * shape[2] + iz
                    for p in range(start[k], start[k + 1]):
                        g = members[p]
                        if g == f or (near[g] and g < f):
                            continue  # a near pair is tested once, from its smaller face
                        dx = centre[g, 0] - centre[f, 0]
                        dy = centre[g, 1] - centre[f, 1]
                        dz = centre[g, 2] - centre[f, 2]
                        if (dx * dx + dy * dy) + dz * dz > reach2:
                            continue
                        if (
                            box_low[g, 0] > box_high[f, 0]
                            or box_low[f, 0] > box_high[g, 0]
                            or box_low[g, 1] > box_high[f, 1]
                            or box_low[f, 1] > box_high[g, 1]
                            or box_low[g, 2] > box_high[f, 2]
                            or box_low[f, 2] > box_high[g, 2]
                        ):
                            continue
                        if _faces_cross(vertices, faces, f, g):
                            crossing[f] = True
                            crossing[g] = True
    return crossing


@numba.njit(cache=True, nogil=True)
def independent_colours(vertices, faces, indptr, face_of, guard_faces, guard_indptr, guard_of):
    """(k,) greedy colour of each of the distinct ``vertices`` (k,), in their order: the
    smallest colour none of its partners coloured before it has. Partners: the corners of
    its faces (``indptr`` / ``face_of``) and this surface's corners (``< n``) of the guard
    triangles at it (``guard_indptr`` / ``guard_of`` over ``guard_faces``)."""
    n = len(indptr) - 1
    k = len(vertices)
    colour_of = np.full(n, -1, dtype=np.int64)
    taken = np.zeros(k + 1, dtype=np.bool_)
    colours = np.empty(k, dtype=np.int64)
    for q in range(k):
        v = vertices[q]
        for p in range(indptr[v], indptr[v + 1]):
            for c in range(3):
                u = faces[face_of[p], c]
                if u != v and colour_of[u] >= 0:
                    taken[colour_of[u]] = True
        if v + 1 < len(guard_indptr):
            for p in range(guard_indptr[v], guard_indptr[v + 1]):
                for c in range(3):
                    u = guard_faces[guard_of[p], c]
                    if u < n and u != v and colour_of[u] >= 0:
                        taken[colour_of[u]] = True
        colour = 0
        while taken[colour]:
            colour += 1
        colour_of[v] = colour
        colours[q] = colour
        for p in range(indptr[v], indptr[v + 1]):
            for c in range(3):
                u = faces[face_of[p], c]
                if colour_of[u] >= 0:
                    taken[colour_of[u]] = False
        if v + 1 < len(guard_indptr):
            for p in range(guard_indptr[v], guard_indptr[v + 1]):
                for c in range(3):
                    u = guard_faces[guard_of[p], c]
                    if u < n and colour_of[u] >= 0:
                        taken[colour_of[u]] = False
    return colours
