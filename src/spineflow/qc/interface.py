"""QC numbers for the interface of a smoothed disc with its smoothed adjacent vertebrae.

:func:`interface_metrics` returns one flat dict of numbers per disc (keys in
:data:`spineflow.qc.table.DISC_INTERFACE_METRICS`), so the QC stage can put them in its metrics table. All
distances are in mm, areas in mm^2, angles in degrees.

The contact zone is defined by the segmentation, not by the smoothing method: the disc
vertices whose raw marching-cubes vertex sat on a voxel face shared with vertebra ``X``
(vertex property ``outside_label == X``, carried unchanged through smoothing because
smoothing never changes faces or vertex order). Without that property the zone falls back
to the disc vertices within the level's distance threshold of the vertebra surface. The
``near_*`` keys score the distance-defined zone as well, for comparison with the paper.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from ..geometry.coincidence import coordinate_groups, exact_matches
from ..geometry.distance import BOX_MARGIN_MM, SurfaceIndex, box_distance, in_bounding_box, surface_distance
from ..geometry.measures import flipped_face_mask, zero_area_mask
from ..geometry.topology import face_keys, merged_edge_counts
from ..io.ply import SurfaceMesh
from .table import DISC_INTERFACE_METRICS as INTERFACE_METRICS  # noqa: F401 (the keys' home)

PENETRATION_TOLERANCE_MM = 0.05


def face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-face (m, 3) non-unit normal, (m,) area in mm^2, (m,) smallest angle in degrees."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(normal, axis=1)
    angles = []
    for p, q, r in ((a, b, c), (b, c, a), (c, a, b)):
        u, v = q - p, r - p
        denominator = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
        cosine = np.einsum("ij,ij->i", u, v) / np.where(denominator > 0, denominator, 1.0)
        angles.append(np.where(denominator > 0, np.degrees(np.arccos(np.clip(cosine, -1, 1))), 0.0))
    return normal, area, np.min(angles, axis=0)


def interface_metrics(
    disc: SurfaceMesh,
    vertebrae: Mapping[int, SurfaceMesh],
    thresholds: Mapping[int, float] | Callable[[int], float],
    raw: SurfaceMesh | None = None,
    tolerance: float = PENETRATION_TOLERANCE_MM,
    indexes: Mapping[int, SurfaceIndex] | None = None,
) -> dict[str, float]:
    """Interface QC numbers of one smoothed disc against its smoothed vertebrae.

    Parameters
    ----------
    disc : smoothed disc, world mm; vertex property ``outside_label`` (raw marching cubes)
        defines the contact zone, else the distance threshold does.
    vertebrae : vertebra label -> smoothed vertebra mesh (world mm), the disc's neighbours
        (any others given are checked for penetration too).
    thresholds : vertebra label -> contact distance threshold in mm (a mapping or a function),
        e.g. :func:`spineflow.qc.metrics.default_contact_threshold`.
    raw : the raw disc mesh (same vertex order; the smoothed disc may have vertices appended)
        for the flipped-face count.
    tolerance : penetration depth in mm below which a vertex does not count as inside.
    indexes : vertebra label -> ``SurfaceIndex`` of that vertebra, to share its scene and
        bounding box across discs (made here for the labels not in it).

    Returns
    -------
    dict, keys and meaning in :data:`spineflow.qc.table.DISC_INTERFACE_METRICS`; counts as int, others float.
    """
    threshold_of = thresholds if callable(thresholds) else thresholds.__getitem__
    indexes = {
        label: (indexes or {}).get(label) or SurfaceIndex(vertebra) for label, vertebra in vertebrae.items()
    }
    zone = _zone_distances(disc, list(vertebrae), indexes, threshold_of)
    sharing = _shared_nodes(disc, vertebrae, tolerance)
    zone.gap[sharing.shared] = 0.0
    contact, near, gap, depth, shared = zone.contact, zone.near, zone.gap, zone.depth, sharing.shared
    n_contact = int(contact.sum())
    n_near = int(near.sum())
    return {
        "contact_vertices": n_contact,
        "shared_vertices": int((contact & shared).sum()),
        "shared_fraction": float((contact & shared).sum() / n_contact) if n_contact else 1.0,
        "max_gap_mm": float(gap[contact].max()) if n_contact else 0.0,
        "mean_gap_mm": float(gap[contact].mean()) if n_contact else 0.0,
        "near_vertices": n_near,
        "near_shared_fraction": float((near & shared).sum() / n_near) if n_near else 1.0,
        "penetrating_vertices": int((depth > tolerance).sum()),
        "max_penetration_mm": float(depth.max()) if len(disc.vertices) else 0.0,
        "vertebra_penetrating_vertices": sharing.vertebra_inside,
        "conforming_face_fraction": (
            sharing.conforming_faces / sharing.shared_faces if sharing.shared_faces else 1.0
        ),
        "duplicate_collapses": sharing.duplicates,
        **_disc_mesh_numbers(disc, raw),
    }


@dataclass
class _Zone:
    """Per disc vertex (n,): in the contact zone, near a vertebra (within its threshold),
    distance to the nearest vertebra surface (mm) and depth inside a vertebra (mm)."""

    contact: np.ndarray
    near: np.ndarray
    gap: np.ndarray
    depth: np.ndarray


def _zone_distances(
    disc: SurfaceMesh,
    labels: list[int],
    indexes: Mapping[int, SurfaceIndex],
    threshold_of: Callable[[int], float],
) -> _Zone:
    """The contact zone and the signed distances of the disc vertices to each vertebra.

    Distances are asked only where they can matter: the rest is farther than the threshold
    from the vertebra's bounding box (never near, never inside) and, for contact vertices,
    farther than another vertebra (never their gap)."""
    n = len(disc.vertices)
    outside = disc.vertex_data.get("outside_label")
    box = {label: box_distance(disc.vertices, indexes[label]) for label in labels}
    distance = {label: np.full(n, np.inf) for label in labels}
    own = {
        label: np.asarray(outside) == label if outside is not None else np.zeros(n, bool) for label in labels
    }

    def measure(label: int, which: np.ndarray) -> None:
        index = np.flatnonzero(which & np.isinf(distance[label]))
        distance[label][index] = surface_distance(disc.vertices[index], indexes[label], signed=True)

    for label in labels:
        measure(label, (box[label] <= threshold_of(label) + BOX_MARGIN_MM) | own[label])
    near_of = {label: np.abs(distance[label]) <= threshold_of(label) for label in labels}
    contact = np.zeros(n, dtype=bool)
    for label in labels:
        contact |= own[label] if outside is not None else near_of[label]
    gap = np.min([np.abs(d) for d in distance.values()], axis=0, initial=np.inf)
    for label in labels:
        measure(label, contact & (box[label] <= gap + BOX_MARGIN_MM))
    near = np.any(list(near_of.values()), axis=0) if labels else np.zeros(n, dtype=bool)
    gap = np.min([np.abs(d) for d in distance.values()], axis=0, initial=np.inf)
    depth = np.max([-d for d in distance.values()], axis=0, initial=0.0)
    return _Zone(contact, near, gap, depth)


@dataclass
class _Sharing:
    """Disc vertices (n,) equal to a vertebra vertex, vertebra vertices inside the disc,
    disc triangles on shared nodes and how many of them the vertebra has too, and disc
    vertices collapsed onto one vertebra vertex with another."""

    shared: np.ndarray
    vertebra_inside: int
    shared_faces: int
    conforming_faces: int
    duplicates: int


def _shared_nodes(disc: SurfaceMesh, vertebrae: Mapping[int, SurfaceMesh], tolerance: float) -> _Sharing:
    """What the disc shares with each vertebra: nodes, triangles, and who is inside whom."""
    shared = np.zeros(len(disc.vertices), dtype=bool)
    matched_to: list[np.ndarray] = []
    offset = vertebra_inside = shared_faces = conforming_faces = 0
    disc_index = SurfaceIndex(disc)
    for vertebra in vertebrae.values():
        match = exact_matches(disc.vertices, vertebra.vertices)
        shared |= match >= 0
        matched_to.append(np.where(match >= 0, match + offset, -1))
        offset += len(vertebra.vertices)
        # only vertebra vertices in the disc's bounding box can be inside it
        boxed = vertebra.vertices[in_bounding_box(vertebra.vertices.astype(np.float32), disc_index)]
        vertebra_inside += int((surface_distance(boxed, disc_index, signed=True) < -tolerance).sum())
        corners = match[disc.faces]
        on_vertebra = corners[(corners >= 0).all(axis=1)]
        shared_faces += len(on_vertebra)
        vertebra_keys = np.sort(face_keys(vertebra.faces, len(vertebra.vertices)))
        keys = face_keys(on_vertebra, len(vertebra.vertices))
        found = np.minimum(np.searchsorted(vertebra_keys, keys), len(vertebra_keys) - 1)
        conforming_faces += int(np.sum(vertebra_keys[found] == keys)) if len(vertebra_keys) else 0
    all_matches = np.concatenate(matched_to) if matched_to else np.zeros(0, dtype=np.int64)
    all_matches = all_matches[all_matches >= 0]
    duplicates = int(len(all_matches) - len(np.unique(all_matches)))
    return _Sharing(shared, vertebra_inside, shared_faces, conforming_faces, duplicates)


def _disc_mesh_numbers(disc: SurfaceMesh, raw: SurfaceMesh | None) -> dict[str, float]:
    """The disc's own validity after merging nodes: coincident vertices, triangle areas and
    angles, open and non-manifold edges, and triangles flipped against the raw disc."""
    group, counts = coordinate_groups(disc.vertices)
    _, area, angle = face_geometry(disc.vertices, disc.faces)
    boundary, nonmanifold = merged_edge_counts(disc.vertices, disc.faces)
    flipped = -1
    if raw is not None:
        old = (disc.faces < len(raw.vertices)).all(axis=1)
        flipped = int(flipped_face_mask(raw.vertices, disc.vertices, disc.faces[old]).sum())
    return {
        "coincident_vertices": int((counts[group] > 1).sum()),
        "min_face_area_mm2": float(area.min()) if len(area) else 0.0,
        "zero_area_faces": int(zero_area_mask(area).sum()),
        "min_face_angle_deg": float(angle.min()) if len(angle) else 0.0,
        "flipped_faces": flipped,
        "boundary_edges": boundary,
        "nonmanifold_edges": nonmanifold,
    }
