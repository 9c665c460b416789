"""Marching cubes per structure: closed, outward surfaces in world millimetres.

Each structure is meshed on a padded bounding-box crop of its binary mask, so a
structure touching the field of view still closes. Vertices of a binary mask at
level 0.5 sit at the midpoint of a voxel edge between an inside voxel and an
outside voxel; each vertex records the label of that outside voxel
(``outside_label``: 0 background, another structure's label where they touch) and
the voxel axis of its edge (``edge_axis``: 0, 1, 2 for i, j, k; 3 for the few vertices
that Lewiner's method places inside a cube to resolve an ambiguous case, whose
``outside_label`` is the most common label of the outside corners). Two structures
that touch get bit-identical vertices on their shared voxel faces.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from skimage import measure

from ..geometry.topology import face_edge_keys
from ..io.labels import LabelMap, ordered_structures, structure_name
from ..io.ply import SurfaceMesh
from .contact_faces import conform_raw_contact

CONNECTIVITY_26 = np.ones((3, 3, 3), dtype=bool)
CUBE_CENTRE = 3  # edge_axis of a vertex Lewiner's marching cubes adds inside a cube
# Every face test of a 0/1 volume at level 0.5 ties (a c - b d = 0.25 - 0.25), and skimage's
# Lewiner now and then resolves a face that two cubes share differently in each, leaving edges
# of four faces (C5 of a 0.9 x 0.9 x 3 mm phantom). Such a window is meshed again just below
# 0.5, where every test decides, the same way from both cubes, for joining inside voxels that
# meet across a face diagonal (as the tie does nearly everywhere); its vertices are then
# snapped back to the exact edge midpoints.
TIE_FREE_LEVEL = 0.5 - 1e-3


@dataclass(frozen=True)
class MeshingParams:
    """The ``meshing:`` section of the workflow config (its values live in config.yaml only).

    Attributes
    ----------
    min_fragment_fraction : 26-connected fragments smaller than this fraction of a
        structure's largest component are dropped (see :func:`clean_mask`).
    min_structure_voxels : structures with fewer voxels than this (after fragment removal)
        are not meshed.
    fill_cavities : fill cavities enclosed inside a structure before meshing.
    conform_disc_contacts : give each disc the touching vertebra's triangulation of their
        shared voxel faces (:func:`spineflow.meshing.contact_faces.conform_raw_contact`).
    """

    min_fragment_fraction: float
    min_structure_voxels: int
    fill_cavities: bool
    conform_disc_contacts: bool

    @classmethod
    def from_config(cls, config: Mapping) -> "MeshingParams":
        """The ``meshing`` section of the workflow config
        (:func:`spineflow.config.workflow_config`); nothing is merged with defaults here."""
        section = config["meshing"]
        return cls(
            min_fragment_fraction=section["min_fragment_fraction"],
            min_structure_voxels=section["min_structure_voxels"],
            fill_cavities=section["fill_cavities"],
            conform_disc_contacts=section["conform_disc_contacts"],
        )


@dataclass
class FragmentRecord:
    """What meshing did to one structure: voxels the fragment policy kept and dropped, and
    (discs) what :func:`spineflow.meshing.contact_faces.conform_raw_contact` changed."""

    kept_voxels: int
    dropped_voxels: int = 0
    dropped_components: int = 0
    filled_cavity_voxels: int = 0
    contact_regions_conformed: int = 0
    contact_vertices_removed: int = 0
    contact_vertices_appended: int = 0
    touches_field_of_view: bool = False
    notes: list[str] = field(default_factory=list)


def clean_mask(
    mask: np.ndarray, min_fragment_fraction: float, fill_cavities: bool
) -> tuple[np.ndarray, FragmentRecord]:
    """Drop small fragments of ``mask`` and fill its enclosed cavities.

    Policy: 26-connected components with fewer than ``min_fragment_fraction`` times the
    voxels of the largest component are noise and dropped; larger ones are all kept
    (a vertebra cut by the field of view can fall apart into body and arch, and each
    part becomes its own closed shell of the same mesh). Enclosed cavities are filled.
    Returns the cleaned boolean mask (same shape; ``mask`` itself, or a view of it, when
    nothing changed) and a record of what changed.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.flags.f_contiguous and not mask.flags.c_contiguous:
        # scipy labels along the last axis: in memory order a quarter faster (the
        # connectivities are symmetric, so the components are the same)
        kept, record = clean_mask(mask.T, min_fragment_fraction, fill_cavities)
        return kept.T, record
    components, count = ndimage.label(mask, structure=CONNECTIVITY_26)
    if count == 0:
        return mask, FragmentRecord(kept_voxels=0)
    sizes = np.array([np.count_nonzero(mask)]) if count == 1 else np.bincount(components.ravel())[1:]
    keep = sizes >= min_fragment_fraction * sizes.max()
    kept = mask if keep.all() else np.concatenate(([False], keep))[components]
    record = FragmentRecord(
        kept_voxels=int(sizes[keep].sum()),
        dropped_voxels=int(sizes[~keep].sum()),
        dropped_components=int((~keep).sum()),
    )
    if record.dropped_components:
        record.notes.append(
            f"dropped {record.dropped_components} fragment(s) of "
            f"{record.dropped_voxels} voxels in all (each < "
            f"{min_fragment_fraction:.0%} of the largest component)"
        )
    if keep.sum() > 1:
        record.notes.append(f"{int(keep.sum())} separate components kept as separate shells")
    if fill_cavities:
        filled = fill_holes(kept)
        record.filled_cavity_voxels = int(np.count_nonzero(filled)) - record.kept_voxels
        if record.filled_cavity_voxels:
            record.notes.append(f"filled {record.filled_cavity_voxels} enclosed cavity voxels")
        kept = filled
        record.kept_voxels += record.filled_cavity_voxels
    return kept, record


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with every background region that does not reach the array border filled
    (``mask`` itself when there is none).

    Same result as ``scipy.ndimage.binary_fill_holes`` (6-connected background), by one
    labelling pass instead of its dilation to convergence.
    """
    background, count = ndimage.label(~mask)
    inside = np.ones(count + 1, dtype=bool)  # background label -> filled; 0 is the mask
    for axis in range(mask.ndim):
        for index in (0, -1):
            inside[np.take(background, index, axis=axis)] = False
    inside[0] = True
    return inside[background] if inside[1:].any() else mask


def _consistent_labels(
    labels: np.ndarray,
    regions: list[tuple[slice, ...] | None],
    masks: dict[int, np.ndarray],
    records: dict[str, FragmentRecord],
) -> np.ndarray:
    """The label map as the cleaned masks have it, for every structure's neighbours to see.

    Each structure's dropped fragments become background and its filled cavities its own,
    so a neighbour's vertices never face voxels that no mesh encloses (a dropped fragment)
    or that another mesh also encloses (a lone disc voxel inside a vertebra, filled as the
    vertebra's cavity); a voxel so given to another structure leaves its own structure's
    mask (``masks`` and ``records`` are updated in place). ``labels`` itself when no mask
    changed.
    """
    changed = []
    for label in masks:
        record = records[structure_name(label)]
        if record.dropped_voxels or record.filled_cavity_voxels:
            changed.append(label)
    if not changed:
        return labels
    consistent = labels.copy(order="K")  # NIfTI volumes arrive Fortran-ordered: keep it
    for label in changed:
        region = regions[label - 1]
        view = consistent[region]
        view[(labels[region] == label) & ~masks[label]] = 0
    for label in changed:
        region = regions[label - 1]
        consistent[region][masks[label]] = label
    for label, mask in masks.items():
        region = regions[label - 1]
        given = mask & (consistent[region] != label)
        lost = int(np.count_nonzero(given))
        if lost:
            masks[label] = mask & ~given
            record = records[structure_name(label)]
            record.kept_voxels -= lost
            owners = sorted({int(x) for x in np.unique(consistent[region][given])})
            record.notes.append(
                f"{lost} voxel(s) enclosed by {', '.join(structure_name(x) for x in owners)} "
                "given to it (filled as its cavity)"
            )
    return consistent


def mask_surface(
    mask: np.ndarray,
    affine: np.ndarray,
    offset: np.ndarray | None = None,
    outside_labels: np.ndarray | None = None,
) -> SurfaceMesh:
    """Closed outward marching-cubes surface of a boolean mask, in world mm.

    Parameters
    ----------
    mask : (I, J, K) bool, the structure; it is padded by one voxel here.
    affine : (4, 4) voxel index -> world mm of the full image.
    offset : (3,) int, index of ``mask[0, 0, 0]`` in the full image (for crops).
    outside_labels : (I, J, K) int labels around the mask (same crop), to record the
        label of the voxel outside each vertex; background where omitted.

    Returns
    -------
    SurfaceMesh with vertex properties ``outside_label`` (int32) and ``edge_axis`` (uint8).
    """
    offset = np.zeros(3, dtype=np.int64) if offset is None else np.asarray(offset, dtype=np.int64)
    inner = (slice(1, -1),) * 3
    volume = np.zeros(np.add(mask.shape, 2), dtype=np.float32)
    volume[inner] = mask
    around = np.zeros(volume.shape, dtype=np.int32)
    around[inner] = (
        -np.asarray(mask, dtype=np.int32) if outside_labels is None else np.where(mask, -1, outside_labels)
    )
    return _window_surface(volume, around, affine, offset - 1)


def _window_surface(
    volume: np.ndarray,
    around: np.ndarray,
    affine: np.ndarray,
    origin: np.ndarray,
    own_label: int | None = None,
    notes: list[str] | None = None,
) -> SurfaceMesh:
    """Marching-cubes surface of a 0/1 window whose outer voxel layer is all 0.

    Parameters
    ----------
    volume : (I, J, K) float32, 1 inside the structure, 0 outside.
    around : (I, J, K) int, -1 inside, the label of each outside voxel elsewhere.
    affine : (4, 4) voxel index -> world mm of the full image.
    origin : (3,) int, full-image index of ``volume[0, 0, 0]`` (may be -1).
    own_label : the structure's label, background where ``around`` holds it outside
        (its dropped fragments).
    notes : where to say that the window had to be meshed again (see :data:`TIE_FREE_LEVEL`).

    Returns
    -------
    SurfaceMesh as :func:`mask_surface` describes it.
    """
    vertices, faces = _binary_marching_cubes(volume, notes)
    fractional = np.abs(vertices - np.round(vertices)) > 0.25
    on_edge = fractional[:, 0].astype(np.uint8) + fractional[:, 1] + fractional[:, 2] == 1
    edge_axis = np.where(
        on_edge, np.where(fractional[:, 0], 0, np.where(fractional[:, 1], 1, 2)), CUBE_CENTRE
    ).astype(np.uint8)
    # the voxel corners around each vertex, as flat indices into ``around``: 2 for an edge
    # vertex (one inside, one outside), 8 for a cube centre
    strides = np.array(around.strides) // around.itemsize
    low = np.floor(vertices).astype(np.int64) @ strides
    flat = around.ravel(order="K")  # memory order, as ``strides`` index it

    def corner_labels(index: np.ndarray) -> np.ndarray:
        values = flat[index].astype(np.int32)
        if own_label is not None:
            values[values == own_label] = 0
        return values

    outside_label = np.empty(len(vertices), dtype=np.int32)
    edge = np.flatnonzero(on_edge)
    unset = np.iinfo(np.int32).max
    first = corner_labels(low[edge])
    second = corner_labels(low[edge] + strides[edge_axis[edge]])
    outside_label[edge] = np.minimum(np.where(first < 0, unset, first), np.where(second < 0, unset, second))
    outside_label[edge[outside_label[edge] == unset]] = 0
    centre = np.flatnonzero(~on_edge)
    if len(centre):
        steps = np.array(list(np.ndindex(2, 2, 2))) * strides  # (8, 3)
        corners = low[centre, None] + (fractional[centre, None, :] * steps).sum(axis=2)
        outside_label[centre] = _most_common_per_row(corner_labels(corners))
    vertices_world = (vertices + origin) @ affine[:3, :3].T + affine[:3, 3]
    # skimage winds faces inward; a mirroring affine turns outward faces inward again
    if np.linalg.det(affine[:3, :3]) >= 0:
        faces = faces[:, ::-1]
    return SurfaceMesh(
        vertices_world, faces.astype(np.int64), {"outside_label": outside_label, "edge_axis": edge_axis}
    )


def _binary_marching_cubes(
    volume: np.ndarray, notes: list[str] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Lewiner's marching cubes of a 0/1 ``volume``: vertices (n, 3) float64 in window index
    units, faces (m, 3), every edge in exactly two faces (see :data:`TIE_FREE_LEVEL`).

    On a 0/1 volume at level 0.5 every vertex is the midpoint of a voxel edge or the centre
    of a cube, one per edge or cube, so no face is degenerate: skimage's
    ``allow_degenerate=False`` pass (once over every face) would return the same arrays.
    """
    vertices, faces, _, _ = measure.marching_cubes(volume, level=0.5, allow_degenerate=True, method="lewiner")
    if _every_edge_twice(faces):
        return vertices.astype(np.float64), faces  # midpoints and centres are exact
    lost = _edges_not_twice(faces)
    vertices, faces, _, _ = measure.marching_cubes(
        volume, level=TIE_FREE_LEVEL, allow_degenerate=True, method="lewiner"
    )
    doubled = 2.0 * vertices.astype(np.float64)
    nearest = np.round(doubled)
    vertices = np.where(np.abs(doubled - nearest) < 0.01, nearest / 2.0, doubled / 2.0)
    if notes is not None:
        notes.append(
            f"marching cubes at level 0.5 left {lost} edges not in exactly two faces (tied "
            f"ambiguity tests); meshed at level {TIE_FREE_LEVEL} instead, "
            f"{_edges_not_twice(faces)} left"
        )
    return vertices, faces


def _sorted_edge_keys(faces: np.ndarray) -> np.ndarray:
    """(3m,) sorted int64 keys of the faces' undirected edges, one per face side."""
    faces = np.asarray(faces, dtype=np.int64)
    keys = face_edge_keys(faces, int(faces.max(initial=0)) + 1).ravel()
    keys.sort()
    return keys


def _every_edge_twice(faces: np.ndarray) -> bool:
    """Is every undirected edge of ``faces`` (m, 3) in exactly two of them?"""
    keys = _sorted_edge_keys(faces)
    if len(keys) % 2:
        return False
    pairs = keys.reshape(-1, 2)
    return bool(np.all(pairs[:, 0] == pairs[:, 1]) and np.all(pairs[1:, 0] != pairs[:-1, 1]))


def _edges_not_twice(faces: np.ndarray) -> int:
    """How many undirected edges of ``faces`` (m, 3) are in fewer or more than two faces."""
    _, counts = np.unique(_sorted_edge_keys(faces), return_counts=True)
    return int(np.count_nonzero(counts != 2))


def _most_common_per_row(values: np.ndarray) -> np.ndarray:
    """Most frequent value >= 0 in each row of an (n, 8) int array (ties: smallest; 0
    where no value is >= 0)."""
    result = np.zeros(len(values), dtype=np.int32)
    best = np.zeros(len(values), dtype=np.int64)
    for candidate in np.unique(values[values >= 0]):
        count = (values == candidate).sum(axis=1)
        better = count > best
        result[better], best[better] = candidate, count[better]
    return result


def structure_surfaces(
    label_map: LabelMap, params: MeshingParams | None = None
) -> tuple[dict[str, SurfaceMesh], dict[str, FragmentRecord]]:
    """One raw marching-cubes surface per vertebra and disc of ``label_map``, in world mm.

    ``params``: :class:`MeshingParams` (the repository config's ``meshing`` section when
    None). Structures with fewer than ``min_structure_voxels`` voxels after fragment removal
    are not meshed (their record says so); see :func:`clean_mask` for fragments.
    Returns ``{name: mesh}`` and ``{name: FragmentRecord}`` (the records include the
    structures that were not meshed), names as in :func:`spineflow.io.labels.structure_name`.
    """
    if params is None:
        from ..config import default_config

        params = MeshingParams.from_config(default_config())
    labels = label_map.labels
    regions = label_map.regions()
    present = {index + 1 for index, region in enumerate(regions) if region is not None}
    records: dict[str, FragmentRecord] = {}
    masks: dict[int, np.ndarray] = {}
    for label in ordered_structures(present):
        region = regions[label - 1]
        # the bounding box's own fragments and cavities are those of a box one voxel larger
        masks[label], record = clean_mask(
            labels[region] == label, params.min_fragment_fraction, params.fill_cavities
        )
        record.touches_field_of_view = any(s.start == 0 or s.stop == n for s, n in zip(region, labels.shape))
        records[structure_name(label)] = record
    labels = _consistent_labels(labels, regions, masks, records)
    meshes: dict[str, SurfaceMesh] = {}
    for label, mask in masks.items():
        region = regions[label - 1]
        name = structure_name(label)
        record = records[name]
        if record.kept_voxels < params.min_structure_voxels:
            record.notes.append(
                f"not meshed: {record.kept_voxels} voxels < "
                f"min_structure_voxels {params.min_structure_voxels}"
            )
            continue
        # the window: the bounding box and one voxel around it, background outside the image
        origin = np.array([s.start - 1 for s in region])
        shape = [s.stop - s.start + 2 for s in region]
        volume = np.zeros(shape, dtype=np.float32)
        volume[1:-1, 1:-1, 1:-1] = mask
        around = np.zeros(
            shape,
            dtype=np.result_type(labels.dtype, np.int16),
            order="F" if labels.flags.f_contiguous else "C",
        )  # a plain copy
        crop = tuple(slice(max(s.start - 1, 0), min(s.stop + 1, n)) for s, n in zip(region, labels.shape))
        around[tuple(slice(c.start - o, c.stop - o) for c, o in zip(crop, origin))] = labels[crop]
        np.copyto(around[1:-1, 1:-1, 1:-1], -1, where=mask)
        meshes[name] = _window_surface(volume, around, label_map.affine, origin, label, record.notes)
    if params.conform_disc_contacts:
        _conform_disc_contacts(meshes, records)
    return meshes, records


def _conform_disc_contacts(meshes: dict[str, SurfaceMesh], records: dict[str, FragmentRecord]) -> None:
    """Every disc of ``meshes`` (in place) with the triangulation of the vertebrae it
    touches on their shared voxel faces; counts and notes into ``records``."""
    for name, disc in list(meshes.items()):
        if not name.startswith("disc-"):
            continue
        disc_label = int(name.split("-")[1])
        touched = np.unique(disc.vertex_data["outside_label"])
        for vertebra_label in touched[(touched > 0) & (touched < 100)].tolist():
            vertebra = meshes.get(structure_name(vertebra_label))
            if vertebra is None:
                continue
            disc, change = conform_raw_contact(disc, disc_label, vertebra, vertebra_label)
            record = records[name]
            record.contact_regions_conformed += change.regions
            record.contact_vertices_removed += change.removed
            record.contact_vertices_appended += change.appended
            if change.regions:
                record.notes.append(
                    f"contact with vertebra {vertebra_label}: {change.regions} regions take the "
                    f"vertebra's triangles ({change.removed} cube-centre vertices removed, "
                    f"{change.appended} vertebra vertices added)"
                )
        meshes[name] = disc
