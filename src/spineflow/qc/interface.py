"""QC numbers for the interface of a smoothed disc with its smoothed adjacent vertebrae.

:func:`interface_metrics` returns one flat dict of numbers per disc (keys in
:data:`INTERFACE_METRICS`), so the QC stage can put them in its metrics table. All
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

import numpy as np

from ..geometry.coincidence import coordinate_groups, exact_matches
from ..geometry.distance import (BOX_MARGIN_MM, SurfaceIndex, box_distance, in_bounding_box,
                                 surface_distance)
from ..geometry.measures import flipped_face_mask, zero_area_mask
from ..geometry.topology import face_keys, merged_edge_counts
from ..io.ply import SurfaceMesh

PENETRATION_TOLERANCE_MM = 0.05
INTERFACE_METRICS: dict[str, str] = {
    "contact_vertices": "disc vertices in the contact zone (raw outside_label is an adjacent "
                        "vertebra), count",
    "shared_vertices": "contact-zone disc vertices whose coordinates equal a vertex of that "
                       "vertebra exactly, count",
    "shared_fraction": "shared_vertices / contact_vertices (1.0 when there is no contact zone)",
    "max_gap_mm": "largest distance from a contact-zone disc vertex to the vertebra surface, mm",
    "mean_gap_mm": "mean distance from contact-zone disc vertices to the vertebra surface, mm",
    "near_vertices": "disc vertices within the level threshold of an adjacent vertebra surface, "
                     "count (the paper's interface definition)",
    "near_shared_fraction": "fraction of near_vertices that equal a vertebra vertex exactly",
    "penetrating_vertices": "disc vertices inside any given vertebra by more than 0.05 mm "
                            "(open3d signed distance), count",
    "max_penetration_mm": "deepest disc vertex inside a vertebra, mm (0 if none inside)",
    "vertebra_penetrating_vertices": "vertices of the given vertebrae inside the disc by more "
                                     "than 0.05 mm, count (the mirror check)",
    "conforming_face_fraction": "fraction of disc triangles with all corners shared with one "
                                "vertebra that are also triangles of that vertebra (1.0 if none)",
    "duplicate_collapses": "disc vertices sharing one vertebra vertex with another disc vertex "
                           "(all but one per vertebra vertex), count",
    "coincident_vertices": "disc vertices whose coordinates equal another disc vertex's, count",
    "min_face_area_mm2": "smallest disc triangle area, mm^2",
    "zero_area_faces": "disc triangles with area <= 1e-10 mm^2, count",
    "min_face_angle_deg": "smallest triangle angle on the disc, degrees",
    "flipped_faces": "disc triangles whose normal turned by more than 90 degrees against the "
                     "same corners on the raw mesh (needs ``raw``; triangles using vertices "
                     "appended to the disc are skipped), count; -1 without a raw mesh",
    "boundary_edges": "edges with one face after merging coincident vertices, count",
    "nonmanifold_edges": "edges with more than two faces after merging coincident vertices, count",
}


def face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                        np.ndarray]:
    """Per-face (m, 3) non-unit normal, (m,) area in mm^2, (m,) smallest angle in degrees."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(normal, axis=1)
    angles = []
    for p, q, r in ((a, b, c), (b, c, a), (c, a, b)):
        u, v = q - p, r - p
        denominator = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
        cosine = np.einsum("ij,ij->i", u, v) / np.where(denominator > 0, denominator, 1.0)
        angles.append(np.where(denominator > 0, np.degrees(np.arccos(np.clip(cosine, -1, 1))),
                               0.0))
    return normal, area, np.min(angles, axis=0)


def interface_metrics(disc: SurfaceMesh, vertebrae: Mapping[int, SurfaceMesh],
                      thresholds: Mapping[int, float] | Callable[[int], float],
                      raw: SurfaceMesh | None = None,
                      tolerance: float = PENETRATION_TOLERANCE_MM,
                      indexes: Mapping[int, SurfaceIndex] | None = None) -> dict[str, float]:
    """Interface QC numbers of one smoothed disc against its smoothed vertebrae.

    Parameters
    ----------
    disc : smoothed disc, world mm; vertex property ``outside_label`` (raw marching cubes)
        defines the contact zone, else the distance threshold does.
    vertebrae : vertebra label -> smoothed vertebra mesh (world mm), the disc's neighbours
        (any others given are checked for penetration too).
    thresholds : vertebra label -> contact distance threshold in mm (a mapping or a function),
        e.g. :func:`spineflow.discs.conforming.contact_threshold`.
    raw : the raw disc mesh (same vertex order; the smoothed disc may have vertices appended)
        for the flipped-face count.
    tolerance : penetration depth in mm below which a vertex does not count as inside.
    indexes : vertebra label -> ``SurfaceIndex`` of that vertebra, to share its scene and
        bounding box across discs (made here for the labels not in it).

    Returns
    -------
    dict, keys and meaning in :data:`INTERFACE_METRICS`; counts as int, others float.
    """
    threshold_of = thresholds if callable(thresholds) else thresholds.__getitem__
    n = len(disc.vertices)
    outside = disc.vertex_data.get("outside_label")
    shared = np.zeros(n, dtype=bool)
    matched_to: list[np.ndarray] = []
    offset = 0
    vertebra_inside = 0
    shared_faces = conforming_faces = 0
    disc_index = SurfaceIndex(disc)
    indexes = {label: (indexes or {}).get(label) or SurfaceIndex(vertebra)
               for label, vertebra in vertebrae.items()}
    # Signed distance of the disc vertices to each vertebra, only where it can matter: the
    # rest is farther than the threshold from the vertebra's bounding box (never near, never
    # inside) and, for contact vertices, farther than another vertebra (never their gap).
    box = {label: box_distance(disc.vertices, indexes[label]) for label in vertebrae}
    distance = {label: np.full(n, np.inf) for label in vertebrae}
    own = {label: np.asarray(outside) == label if outside is not None else np.zeros(n, bool)
           for label in vertebrae}

    def measure(label: int, which: np.ndarray) -> None:
        index = np.flatnonzero(which & np.isinf(distance[label]))
        distance[label][index] = surface_distance(disc.vertices[index], indexes[label],
                                                  signed=True)

    for label in vertebrae:
        measure(label, (box[label] <= threshold_of(label) + BOX_MARGIN_MM) | own[label])
    near_of = {label: np.abs(distance[label]) <= threshold_of(label) for label in vertebrae}
    contact = np.zeros(n, dtype=bool)
    for label in vertebrae:
        contact |= own[label] if outside is not None else near_of[label]
    gap = np.min([np.abs(d) for d in distance.values()], axis=0, initial=np.inf)
    for label in vertebrae:
        measure(label, contact & (box[label] <= gap + BOX_MARGIN_MM))
    near = np.any(list(near_of.values()), axis=0) if vertebrae else np.zeros(n, dtype=bool)
    gap = np.min([np.abs(d) for d in distance.values()], axis=0, initial=np.inf)
    depth = np.max([-d for d in distance.values()], axis=0, initial=0.0)
    for label, vertebra in vertebrae.items():
        match = exact_matches(disc.vertices, vertebra.vertices)
        shared |= match >= 0
        matched_to.append(np.where(match >= 0, match + offset, -1))
        offset += len(vertebra.vertices)
        # only vertebra vertices in the disc's bounding box can be inside it
        boxed = vertebra.vertices[in_bounding_box(vertebra.vertices.astype(np.float32), disc_index)]
        vertebra_inside += int((surface_distance(boxed, disc_index, signed=True)
                                < -tolerance).sum())
        corners = match[disc.faces]
        on_vertebra = corners[(corners >= 0).all(axis=1)]
        shared_faces += len(on_vertebra)
        vertebra_keys = np.sort(face_keys(vertebra.faces, len(vertebra.vertices)))
        keys = face_keys(on_vertebra, len(vertebra.vertices))
        found = np.minimum(np.searchsorted(vertebra_keys, keys), len(vertebra_keys) - 1)
        conforming_faces += int(np.sum(vertebra_keys[found] == keys)) if len(vertebra_keys) else 0
    gap[shared] = 0.0
    all_matches = np.concatenate(matched_to) if matched_to else np.zeros(0, dtype=np.int64)
    all_matches = all_matches[all_matches >= 0]
    duplicates = len(all_matches) - len(np.unique(all_matches))
    group, counts = coordinate_groups(disc.vertices)
    coincident = int((counts[group] > 1).sum())
    _, area, angle = face_geometry(disc.vertices, disc.faces)
    boundary, nonmanifold = merged_edge_counts(disc.vertices, disc.faces)
    flipped = -1
    if raw is not None:
        old = (disc.faces < len(raw.vertices)).all(axis=1)
        flipped = int(flipped_face_mask(raw.vertices, disc.vertices, disc.faces[old]).sum())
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
        "max_penetration_mm": float(depth.max()) if n else 0.0,
        "vertebra_penetrating_vertices": vertebra_inside,
        "conforming_face_fraction": conforming_faces / shared_faces if shared_faces else 1.0,
        "duplicate_collapses": int(duplicates),
        "coincident_vertices": coincident,
        "min_face_area_mm2": float(area.min()) if len(area) else 0.0,
        "zero_area_faces": int(zero_area_mask(area).sum()),
        "min_face_angle_deg": float(angle.min()) if len(angle) else 0.0,
        "flipped_faces": flipped,
        "boundary_edges": boundary,
        "nonmanifold_edges": nonmanifold,
    }
