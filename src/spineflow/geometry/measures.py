"""Measures of triangle meshes in world millimetres: normals, areas, volume, turned faces.

``vertices`` (n, 3) float64 in mm, ``faces`` (m, 3) int, counter-clockwise from outside.
Every comparison of a moved mesh with its reference takes the reference first.
"""

from __future__ import annotations

import numpy as np

ZERO_AREA_MM2 = 1e-10  # a triangle of at most this area counts as collapsed


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(k, 3) row-wise cross products of ``a`` and ``b`` (k, 3): the arithmetic of
    ``np.cross`` (``a1 b2 - a2 b1``, ...), so the same numbers, without its axis juggling."""
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return np.column_stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) unnormalised face normals (cross products; length = 2 x area, mm^2)."""
    faces = np.asarray(faces)
    first = vertices[faces[:, 0]]
    return cross_rows(vertices[faces[:, 1]] - first, vertices[faces[:, 2]] - first)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) triangle areas in mm^2."""
    return 0.5 * np.linalg.norm(face_normals(vertices, faces), axis=1)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume in mm^3 by the divergence theorem; positive for outward faces."""
    corners = vertices[faces]
    return float(np.einsum("ij,ij->", corners[:, 0], cross_rows(corners[:, 1], corners[:, 2])) / 6.0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, per_face: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals; zero for a vertex without area.

    ``per_face`` is ``face_normals(vertices, faces)`` when already computed."""
    per_face = face_normals(vertices, faces) if per_face is None else per_face
    corners = np.asarray(faces).ravel()
    normals = np.column_stack(
        [
            np.bincount(corners, weights=np.repeat(per_face[:, axis], 3), minlength=len(vertices))
            for axis in range(3)
        ]
    )
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def zero_area_mask(areas_mm2: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles of area (mm^2) at most :data:`ZERO_AREA_MM2`."""
    return np.asarray(areas_mm2) <= ZERO_AREA_MM2


def flipped_face_mask(
    reference_vertices: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    reference_normals: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """(m,) bool: faces whose normal points against the same face's normal at the reference
    positions (e.g. smoothed against raw; same ``faces``). Zero-area faces do not count.

    ``reference_normals`` / ``normals``: the (m, 3) :func:`face_normals` of either, when
    already computed."""
    if reference_normals is None:
        reference_normals = face_normals(reference_vertices, faces)
    if normals is None:
        normals = face_normals(vertices, faces)
    return np.einsum("ij,ij->i", normals, reference_normals) < 0


def turned_face_mask(
    reference_vertices: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    min_area_ratio: float = 0.0,
    reference_normals: np.ndarray | None = None,
) -> np.ndarray:
    """(m,) bool: faces turned over or collapsed against the reference positions.

    A face counts where ``dot(n_ref, n) <= min_area_ratio * |n_ref|^2`` (``n`` the area
    vectors): with 0, faces turned by 90 degrees or more and degenerate ones; with e.g.
    0.01 also faces whose area seen along the reference normal fell below 1 %.
    ``reference_normals`` (m, 3): the reference's :func:`face_normals`, if already computed.
    """
    if reference_normals is None:
        reference_normals = face_normals(reference_vertices, faces)
    return np.einsum(
        "ij,ij->i", reference_normals, face_normals(vertices, faces)
    ) <= min_area_ratio * np.einsum("ij,ij->i", reference_normals, reference_normals)


def turned_or_degenerate_mask(
    reference_vertices: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    reference_normals: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """(m,) bool: faces turned over against the reference (:func:`flipped_face_mask`) or of
    zero area (:func:`zero_area_mask`); ``reference_normals`` / ``normals``: the (m, 3)
    :func:`face_normals` of either, when already computed."""
    normals = face_normals(vertices, faces) if normals is None else normals
    turned = flipped_face_mask(reference_vertices, vertices, faces, reference_normals, normals)
    return turned | zero_area_mask(0.5 * np.linalg.norm(normals, axis=1))


def smallest_angles(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """(m,) smallest corner angle of each face, degrees (0 for a degenerate face).

    The smallest angle is opposite the shortest side ``a``: ``sin A = |n| / (b c)``
    (``n`` the area vector, :func:`spineflow.geometry.face_normals`, if already computed).
    """
    corners = vertices[faces]
    normals = face_normals(vertices, faces) if normals is None else normals
    a, b, c = (
        np.einsum("ij,ij->i", d, d)
        for d in (corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 1], corners[:, 0] - corners[:, 2])
    )
    others = a * b * c / np.maximum(np.minimum(np.minimum(a, b), c), 1e-300)
    sine = np.linalg.norm(normals, axis=1) / np.sqrt(np.maximum(others, 1e-300))
    return np.degrees(np.arcsin(np.clip(sine, 0.0, 1.0)))


COPLANAR_FOLD_TOLERANCE = 1e-9
"""Relative distance (of the pair's longest edge) within which a face's far corner counts as
in its neighbour's plane for :func:`coplanar_fold_mask`."""


def coplanar_fold_mask(
    vertices: np.ndarray,
    faces: np.ndarray,
    rows: np.ndarray | None = None,
    neighbours: np.ndarray | None = None,
) -> np.ndarray:
    """(k,) bool: the faces ``rows`` (default all) folded flat onto a neighbour across an
    edge: the two lie in one plane, facing opposite ways, so they overlap along that edge (a
    one-voxel fin that the smoothing flattened; TetGen rejects it as two segments that
    exactly intersect, while crossing tests count no edge through a face).

    A neighbour counts when it is the only other face on the edge, faces more than 90
    degrees away and has its far corner within :data:`COPLANAR_FOLD_TOLERANCE` times the
    pair's longest edge of the face's plane. All faces at once run compiled
    (:func:`spineflow.geometry._kernels.coplanar_fold_faces`); given ``rows``, numpy.

    Parameters
    ----------
    vertices : (n, 3) float64, world mm.
    faces : (m, 3) int.
    rows : (k,) int the faces to test.
    neighbours : (m, 3) :func:`spineflow.geometry.topology.edge_neighbour_faces` of
        ``faces``; needed with ``rows``.
    """
    if rows is None:
        from ._kernels import coplanar_fold_faces  # numba: compiled on first use

        return coplanar_fold_faces(
            np.ascontiguousarray(vertices, dtype=np.float64),
            np.ascontiguousarray(faces, dtype=np.int64),
            COPLANAR_FOLD_TOLERANCE,
        )
    if neighbours is None:
        raise ValueError("coplanar_fold_mask needs the faces' edge neighbours with rows")
    rows = np.asarray(rows, dtype=np.int64)
    folded = np.zeros(len(rows), dtype=bool)
    if not len(rows):
        return folded
    across = neighbours[rows]
    own_normal = face_normals(vertices, faces[rows])
    other_normal = face_normals(vertices, faces[np.maximum(across, 0).ravel()]).reshape(-1, 3, 3)
    # only neighbours facing more than 90 degrees away can be folded flat onto the face
    row, k = np.nonzero((across >= 0) & (np.einsum("ij,ikj->ik", own_normal, other_normal) < 0))
    if not len(row):
        return folded
    face, other = faces[rows[row]], faces[across[row, k]]
    a, b = face[np.arange(len(row)), k], face[np.arange(len(row)), (k + 1) % 3]
    off_edge = (other != a[:, None]) & (other != b[:, None])
    far = vertices[other[np.arange(len(row)), np.argmax(off_edge, axis=1)]]
    normal = own_normal[row]
    length = np.linalg.norm(normal, axis=1)
    corners = vertices[face]
    sides = [np.linalg.norm(corners[:, (j + 1) % 3] - corners[:, j], axis=1) for j in range(3)]
    longest = np.max(sides, axis=0)
    scale = np.maximum(longest, np.linalg.norm(far - vertices[a], axis=1))
    height = np.abs(np.einsum("ij,ij->i", normal, far - vertices[a])) / np.where(length > 0, length, 1.0)
    hit = (length > 0) & off_edge.any(axis=1) & (height <= COPLANAR_FOLD_TOLERANCE * scale)
    folded[row[hit]] = True
    return folded
