"""One triangulation of the voxel faces a disc and a vertebra share.

Marching cubes of two touching masks puts a disc vertex and a vertebra vertex at the same
voxel-edge midpoint for every voxel face they share, but the two triangulations of that
patch differ in a few places: an ambiguous cube resolved one way in each mask, or resolved
with a cube-centre vertex (Lewiner's method) on one side only. Where they differ the two
surfaces cannot share nodes; a disc cube-centre vertex on the patch has no vertebra node to
become, and pinned onto the vertebra surface its fan folds (ragged segmentation borders make
dozens of them per spine).

:func:`swap_contact_faces` finds the connected regions of triangles only one side has and
gives the disc the vertebra's triangles (reversed, facing out of the disc) for each region
with the same oriented boundary on both sides. :func:`conform_raw_contact` does it on the
raw marching-cubes meshes (the meshing stage), where the disc's cube-centre contact vertices
the swap leaves unused are removed; ``spineflow.discs.conforming.conform_contact_faces``
does it again on the smoothed meshes, where no disc vertex may go.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.coincidence import exact_matches
from ..geometry.topology import closed_and_oriented, face_edge_keys, in_sorted
from ..io.ply import SurfaceMesh


@dataclass
class ContactPatch:
    """The two triangulations of a disc's contact patch with one vertebra, in one numbering:
    disc vertex ``i < n`` is ``i``; the vertebra's disc-facing vertices without a disc
    partner are ``n + k`` (``extra[k]`` their vertebra index), ``size`` = n + len(extra).

    ``ours`` (a, 3): disc triangles whose corners are all shared with the vertebra or
    ``removable``; ``theirs`` (b, 3): vertebra triangles whose corners all face the disc or
    are shared with it, reversed (so they face out of the disc), in this numbering;
    ``removable`` (n,) bool: disc vertices a swapped region may leave unused."""

    ours: np.ndarray
    theirs: np.ndarray
    extra: np.ndarray
    size: int
    removable: np.ndarray


def _all_corners(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: faces (m, 3) whose three corners are in ``mask`` (n,)."""
    return mask[faces].all(axis=1)


def _triangle_keys(faces: np.ndarray, size: int) -> np.ndarray:
    """(m,) one integer per triangle (m, 3) of vertex numbers below ``size``, whatever its
    corner order."""
    return np.sort(faces, axis=1) @ np.array([size * size, size, 1])


def contact_patch(
    disc_faces: np.ndarray,
    partner: np.ndarray,
    vertebra_faces: np.ndarray,
    facing: np.ndarray,
    removable: np.ndarray | None = None,
) -> ContactPatch | None:
    """Both triangulations of the shared patch (:class:`ContactPatch`); None when the disc
    shares no vertex with the vertebra.

    Parameters
    ----------
    disc_faces : (m, 3) the disc's faces on its n vertices.
    partner : (n,) the vertebra vertex each disc vertex is (-1 where none).
    vertebra_faces : (k, 3) the vertebra's faces.
    facing : (v,) bool, vertebra vertices facing the disc (``outside_label`` the disc).
    removable : (n,) bool, disc vertices a swap may leave unused (none when None).
    """
    n = len(partner)
    shared = partner >= 0
    if not shared.any():
        return None
    removable = np.zeros(n, dtype=bool) if removable is None else removable & ~shared
    to_disc = np.full(len(facing), -1, dtype=np.int64)
    to_disc[partner[shared]] = np.flatnonzero(shared)
    extra = np.flatnonzero(facing & (to_disc < 0))
    # a cube-centre vertex both meshes have is shared but may face another label
    on_patch = facing | (to_disc >= 0)
    to_disc[extra] = n + np.arange(len(extra))
    ours = disc_faces[_all_corners(shared | removable, disc_faces)]
    theirs = to_disc[vertebra_faces[_all_corners(on_patch, vertebra_faces)]][:, ::-1]
    theirs = theirs[(theirs >= 0).all(axis=1)]
    return ContactPatch(ours, theirs, extra, n + len(extra), removable)


def _differing_triangles(patch: ContactPatch) -> tuple[np.ndarray, np.ndarray]:
    """The triangles of ``patch.ours`` the vertebra lacks and of ``patch.theirs`` the disc
    lacks, (a', 3) and (b', 3)."""
    key_ours = _triangle_keys(patch.ours, patch.size)
    key_theirs = _triangle_keys(patch.theirs, patch.size)
    ours_only = patch.ours[~in_sorted(key_ours, np.sort(key_theirs, kind="stable"))]
    theirs_only = patch.theirs[~in_sorted(key_theirs, np.sort(key_ours, kind="stable"))]
    return ours_only, theirs_only


def _edge_connected_regions(candidates: np.ndarray, size: int) -> np.ndarray:
    """(m,) region label of each triangle of ``candidates`` (m, 3): triangles sharing an edge,
    directly or through others, have one label (labels in order of the lowest triangle)."""
    _, edge_id = np.unique(face_edge_keys(candidates, size).T.ravel(), return_inverse=True)
    face_id = np.tile(np.arange(len(candidates)), 3)
    # each triangle takes the lowest triangle number over its edges until nothing changes
    # (the regions are small); in numpy, so the mesh job needs no scipy.sparse
    lowest = np.arange(len(candidates))
    while True:
        over_edge = np.full(int(edge_id.max()) + 1, len(candidates))
        np.minimum.at(over_edge, edge_id, lowest[face_id])
        reached = lowest.copy()
        np.minimum.at(reached, face_id, over_edge[edge_id])
        if np.array_equal(reached, lowest):
            break
        lowest = reached
    return np.unique(lowest, return_inverse=True)[1]


def _oriented_boundary(faces: np.ndarray) -> set[tuple[int, int]]:
    directed = {(int(a), int(b)) for f in faces for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    return {edge for edge in directed if (edge[1], edge[0]) not in directed}


def _swappable(mine: np.ndarray, other: np.ndarray, removable: np.ndarray) -> bool:
    """Same oriented boundary, and every vertex of ``mine`` left out of ``other`` one of the
    ``removable`` (n,) vertices."""
    if _oriented_boundary(mine) != _oriented_boundary(other):
        return False
    left_out = set(mine.ravel().tolist()) - set(other.ravel().tolist())
    return all(removable[vertex] for vertex in left_out)


def _quads(faces: np.ndarray) -> dict[tuple[int, ...], np.ndarray]:
    """Pairs of ``faces`` sharing an edge, keyed by their four sorted vertices."""
    by_edge: dict[tuple[int, int], list[int]] = {}
    for i, f in enumerate(faces):
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            by_edge.setdefault((min(a, b), max(a, b)), []).append(i)
    quads = {}
    for pair in by_edge.values():
        if len(pair) == 2:
            key = tuple(sorted(set(faces[pair].ravel().tolist())))
            if len(key) == 4:
                quads[key] = faces[pair]
    return quads


def _region_swaps(
    candidates: np.ndarray, side: np.ndarray, component: np.ndarray, removable: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """Which disc triangles to remove and which vertebra triangles to add, region by region.

    ``side`` (m,) bool: True for the vertebra's triangles among ``candidates``. A region is
    swapped whole when :func:`_swappable`; a region touching the rim (not swappable whole)
    swaps the quads inside it that match. Returns the lists ``remove`` and ``add`` of (k, 3)
    arrays, pairwise, and how many of them are such quads."""
    remove, add = [], []
    quads = 0
    none_removable = np.zeros_like(removable)
    order = np.argsort(component, kind="stable")
    starts = np.flatnonzero(np.r_[True, component[order][1:] != component[order][:-1]])
    for region in np.split(order, starts[1:]):
        mine, other = candidates[region[~side[region]]], candidates[region[side[region]]]
        if len(other) == 0:  # nothing to swap in, and mine alone leaves its vertices unused
            continue
        if _swappable(mine, other, removable):
            remove.append(mine)
            add.append(other)
        elif len(mine):  # a region touching the rim: swap the quads inside it that match
            mine_quads, other_quads = _quads(mine), _quads(other)
            for quad in mine_quads.keys() & other_quads.keys():
                if _swappable(mine_quads[quad], other_quads[quad], none_removable):
                    remove.append(mine_quads[quad])
                    add.append(other_quads[quad])
                    quads += 1
    return remove, add, quads


def _swapped_faces(
    faces: np.ndarray, remove: list[np.ndarray], add: list[np.ndarray], n: int, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """``faces`` (m, 3) of the disc's ``n`` vertices without ``remove`` and with ``add``,
    the patch numbers ``>= n`` they use renumbered ``n, n + 1, ...`` in increasing order.
    Returns the faces and ``used`` (k,): the patch numbers taken, in that order."""
    drop = in_sorted(
        _triangle_keys(faces, size), np.sort(_triangle_keys(np.concatenate(remove), size), kind="stable")
    )
    faces = np.concatenate([faces[~drop], np.concatenate(add)])
    used = np.unique(faces[faces >= n])
    renumber = np.full(size, -1, dtype=np.int64)
    renumber[:n] = np.arange(n)
    renumber[used] = n + np.arange(len(used))
    return renumber[faces], used


@dataclass(frozen=True)
class ContactSwap:
    """The disc's faces after :func:`swap_contact_faces`.

    ``faces`` (m', 3): on the disc's n vertices and, as ``n + k``, the vertebra vertices
    ``appended[k]``; ``regions``: regions of triangles replaced, ``quads`` of them matching
    quads inside a region swapped only in part (what is left of it may be swappable now);
    ``unused`` (r,): disc vertices (all ``removable``) no face uses any more, in increasing
    order."""

    faces: np.ndarray
    appended: np.ndarray
    regions: int
    quads: int
    unused: np.ndarray


def swap_contact_faces(
    disc_faces: np.ndarray,
    partner: np.ndarray,
    vertebra_faces: np.ndarray,
    facing: np.ndarray,
    removable: np.ndarray | None = None,
) -> ContactSwap | None:
    """Give the disc the vertebra's own triangles on their shared contact patch.

    Each connected region of the triangles only one side has (disc triangles on shared or
    ``removable`` vertices, vertebra triangles on disc-facing vertices) is replaced by the
    vertebra's triangles when both have the same oriented boundary and every disc vertex it
    leaves out is removable; a region touching the patch rim swaps the matching quads inside
    it. The result is kept only if the whole disc is still closed and consistently oriented.
    Arguments as :func:`contact_patch`. Returns None when nothing is swapped.
    """
    n = len(partner)
    patch = contact_patch(disc_faces, partner, vertebra_faces, facing, removable)
    if patch is None:
        return None
    ours_only, theirs_only = _differing_triangles(patch)
    if len(theirs_only) == 0:
        return None
    candidates = np.concatenate([ours_only, theirs_only])
    side = np.r_[np.zeros(len(ours_only), bool), np.ones(len(theirs_only), bool)]
    component = _edge_connected_regions(candidates, patch.size)
    remove, add, quads = _region_swaps(candidates, side, component, patch.removable)
    if not add:
        return None
    faces, used = _swapped_faces(disc_faces, remove, add, n, patch.size)
    if not closed_and_oriented(faces):
        return None
    referenced = np.zeros(n + len(used), dtype=bool)
    referenced[faces.ravel()] = True
    unused = np.flatnonzero(~referenced[:n])
    return ContactSwap(faces, patch.extra[used - n], len(add), quads, unused)


@dataclass(frozen=True)
class RawContactRecord:
    """What :func:`conform_raw_contact` changed on a raw disc: ``regions`` of triangles
    replaced by the vertebra's, disc vertices ``removed`` (cube-centre vertices facing the
    vertebra that no face used any more), vertebra vertices ``appended``."""

    regions: int = 0
    removed: int = 0
    appended: int = 0


def conform_raw_contact(
    disc: SurfaceMesh, disc_label: int, vertebra: SurfaceMesh, vertebra_label: int, rounds: int = 4
) -> tuple[SurfaceMesh, RawContactRecord]:
    """The raw disc with the raw vertebra's triangulation of their shared voxel faces.

    Contact vertices are the disc vertices bit-identical to a vertebra vertex (world mm).
    Disc vertices facing the vertebra (``outside_label``) without such a partner (cube-centre
    vertices of a cube the vertebra resolved without one) may be left unused by a swapped
    region; they are then removed, the other vertices keeping their order. Vertebra vertices
    the swapped regions use are appended after the disc's own, with ``outside_label`` the
    vertebra and the vertebra's ``edge_axis``. A swap of quads inside a region touching the
    patch rim can make the rest of it swappable, so after one the swaps are repeated, up to
    ``rounds`` times in all. Both meshes need vertex property ``outside_label``; the disc is returned
    as is where nothing is swapped.
    """
    record = RawContactRecord()
    facing = np.asarray(vertebra.vertex_data["outside_label"]) == disc_label
    for _ in range(rounds):
        partner = exact_matches(disc.vertices, vertebra.vertices)
        removable = np.asarray(disc.vertex_data["outside_label"]) == vertebra_label
        swap = swap_contact_faces(disc.faces, partner, vertebra.faces, facing, removable)
        if swap is None:
            break
        disc = _swapped_disc(disc, vertebra, vertebra_label, swap)
        record = RawContactRecord(
            record.regions + swap.regions,
            record.removed + len(swap.unused),
            record.appended + len(swap.appended),
        )
        if swap.quads == 0:
            break
    return disc, record


def _swapped_disc(
    disc: SurfaceMesh, vertebra: SurfaceMesh, vertebra_label: int, swap: ContactSwap
) -> SurfaceMesh:
    """``disc`` with the faces of ``swap``, its unused vertices removed and the vertebra
    vertices it appends added (``outside_label`` the vertebra, other properties the
    vertebra's where it has them, else 0)."""
    n = len(disc.vertices)
    keep = np.ones(n, dtype=bool)
    keep[swap.unused] = False
    renumber = np.full(n + len(swap.appended), -1, dtype=np.int64)
    renumber[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
    renumber[n:] = keep.sum() + np.arange(len(swap.appended))
    vertices = np.concatenate([disc.vertices[keep], vertebra.vertices[swap.appended]])
    data = {}
    for name, values in disc.vertex_data.items():
        values = np.asarray(values)
        if name == "outside_label":
            added = np.full(len(swap.appended), vertebra_label, dtype=values.dtype)
        elif name in vertebra.vertex_data:
            added = np.asarray(vertebra.vertex_data[name])[swap.appended].astype(values.dtype)
        else:
            added = np.zeros(len(swap.appended), dtype=values.dtype)
        data[name] = np.concatenate([values[keep], added])
    return SurfaceMesh(vertices, renumber[swap.faces], data)


__all__ = [
    "ContactPatch",
    "ContactSwap",
    "RawContactRecord",
    "contact_patch",
    "swap_contact_faces",
    "conform_raw_contact",
]
