"""Quality metrics of triangle surface meshes, one row per structure and mesh variant.

Every function takes plain arrays: ``vertices`` float64 (n, 3) in world mm and
``faces`` int64 (m, 3) counter-clockwise from outside. The metrics, their units and
meanings are listed once in :data:`spineflow.qc.table.METRICS` (rendered into the README and
the report with :func:`spineflow.qc.table.metrics_markdown` / ``metrics_html``). Flags come
from per-metric thresholds (``qc.thresholds`` of the config) via
:func:`spineflow.qc.table.flag_rows`; the table's names are imported here too.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .interface import interface_metrics
from .table import (  # noqa: F401  (re-exported: qc.metrics keeps its public names)
    CURVATURE_FIT_LIMIT,
    FLAG_LEVELS,
    ID_COLUMNS,
    INTERFACE_METRICS,
    METRIC_NAMES,
    METRICS,
    NAN_MEANS_UNDEFINED,
    THRESHOLDS_SCHEMA,
    TRIANGLE_QUALITY_DOC,
    VARIANTS,
    Metric,
    check_thresholds,
    default_thresholds,
    flag_rows,
    metrics_doc,
    metrics_frame,
    metrics_html,
    metrics_markdown,
    structure_flags,
)
from ..levels import contact_threshold_mm
from ..io.labels import CRANIOCAUDAL_ORDER, disc_neighbours, parse_structure_name
from .curvature import mean_curvature as quadric_mean_curvature
from .curvature import ring_neighbourhood
from ..geometry.distance import SurfaceIndex, surface_distance
from ..geometry.measures import (
    coplanar_fold_mask,
    face_areas,
    face_normals,
    flipped_face_mask,
    signed_volume,
    vertex_normals,
    zero_area_mask,
)
from ..geometry.intersection import faces_intersect as _faces_intersect
from ..geometry.topology import topology_counts
from ..io.atomic import atomic_file
from ..io.ply import SurfaceMesh, read_ply

# --- topology -------------------------------------------------------------------------------

# --- geometry -------------------------------------------------------------------------------


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total area in mm^2."""
    return float(face_areas(vertices, faces).sum())


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Triangle angles and aspect ratios of a mesh (world mm).

    Per-face values come from the compiled
    :func:`spineflow.geometry._kernels.face_angle_quality`.

    Returns
    -------
    dict with ``min_angle_deg`` (smallest angle of any face, degrees), ``min_angle_p1_deg``
    and ``min_angle_p5_deg`` (1st and 5th percentile of each face's smallest angle),
    ``below_10_deg_pct`` (share of faces whose smallest angle is below 10 degrees, %) and
    ``max_aspect_ratio`` (largest circumradius / (2 inradius), 1 for an equilateral
    triangle, inf for a degenerate one).
    """
    from ..geometry._kernels import face_angle_quality  # numba: compiled on first use

    if len(faces) == 0:
        return {
            "min_angle_deg": math.nan,
            "min_angle_p1_deg": math.nan,
            "min_angle_p5_deg": math.nan,
            "below_10_deg_pct": math.nan,
            "max_aspect_ratio": math.nan,
        }
    return face_quality_summary(
        *face_angle_quality(
            np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64)
        )
    )


def face_quality_summary(min_angle: np.ndarray, aspect: np.ndarray) -> dict[str, float]:
    """The :func:`triangle_quality` numbers of per-face smallest angles (m,) in degrees and
    aspect ratios (m,), m >= 1."""
    return {
        "min_angle_deg": float(min_angle.min()),
        "min_angle_p1_deg": float(np.percentile(min_angle, 1)),
        "min_angle_p5_deg": float(np.percentile(min_angle, 5)),
        "below_10_deg_pct": float(100.0 * np.mean(min_angle < 10.0)),
        "max_aspect_ratio": float(aspect.max()),
    }


def self_intersecting_faces(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Faces crossing another face of the same mesh.

    pymeshlab's per-face self-intersection selection proposes the candidates; it also selects
    coplanar faces that merely touch at a shared vertex (common on raw marching-cubes walls), so
    each candidate pair is confirmed by an exact edge-through-triangle test
    (:func:`spineflow.geometry.intersection.faces_intersect`). Returns the number of faces
    with at least one confirmed crossing.

    A compiled grid search (:func:`spineflow.geometry._kernels.crossing_candidate_pairs`) first lists
    every pair of faces with overlapping bounding boxes that a loosened form of the exact test
    keeps; only when there is one is pymeshlab asked, and the exact test then runs on those
    pairs whose two faces pymeshlab selected. The count is the one pymeshlab's candidates and
    the exact test give over all pairs; a mesh without crossings (nearly every mesh) never
    reaches pymeshlab.
    """
    from ..geometry._kernels import crossing_candidate_pairs  # numba: compiled on first use

    if len(faces) < 2:
        return 0
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    pairs = crossing_candidate_pairs(vertices, faces)
    if len(pairs) == 0:
        return 0
    import pymeshlab

    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
    meshset.compute_selection_by_self_intersections_per_face()
    selected = np.asarray(meshset.current_mesh().face_selection_array(), dtype=bool)
    pairs = pairs[selected[pairs[:, 0]] & selected[pairs[:, 1]]]
    i, j = pairs[:, 0], pairs[:, 1]
    crossing = _faces_intersect(vertices, faces, i, j)
    return int(len(np.unique(np.concatenate([i[crossing], j[crossing]]))))


def mean_curvature(
    vertices: np.ndarray,
    faces: np.ndarray,
    neighbourhood: tuple[np.ndarray, np.ndarray] | None = None,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """(n,) mean curvature H in 1/mm by quadric fitting over the 2-ring.

    Sign: positive where the surface is convex seen from outside (a sphere of radius R
    with outward faces gives H = +1/R). Vertices whose fit fails (non-finite, or |H| above
    :data:`CURVATURE_FIT_LIMIT`, a radius far below any voxel) come back NaN. Computed by
    :func:`spineflow.qc.curvature.mean_curvature` (pymeshlab's 'Quadric Fitting' filter
    computes the same but aborted the process on raw marching-cubes meshes here).
    ``neighbourhood`` is the faces' :func:`spineflow.qc.curvature.ring_neighbourhood` (2 rings)
    and ``normals`` the (m, 3) :func:`spineflow.geometry.measures.face_normals`, when already computed.
    """
    values = quadric_mean_curvature(
        vertices,
        faces,
        rings=2,
        neighbourhood=neighbourhood,
        normals=None if normals is None else vertex_normals(vertices, faces, normals),
    )
    values[~np.isfinite(values) | (np.abs(values) > CURVATURE_FIT_LIMIT)] = np.nan
    return values


def curvature_summary(curvature: np.ndarray, endplate: np.ndarray | None) -> dict[str, float]:
    """Mean |H| and std of H on the endplate vertices and on the rest (1/mm, NaN if empty)."""
    endplate = np.zeros(len(curvature), bool) if endplate is None else np.asarray(endplate) != 0
    result: dict[str, float] = {
        "endplate_vertices": int(endplate.sum()),
        "curvature_failed_vertices": int(np.sum(~np.isfinite(curvature))),
    }
    for prefix, mask in (("endplate", endplate), ("rest", ~endplate)):
        values = curvature[mask]
        values = values[np.isfinite(values)]
        result[f"{prefix}_abs_h_mean"] = float(np.mean(np.abs(values))) if len(values) else math.nan
        result[f"{prefix}_h_std"] = float(np.std(values)) if len(values) else math.nan
    return result


# --- rows -----------------------------------------------------------------------------------


def _percent_change(value: float, reference: float) -> float:
    return 100.0 * (value - reference) / reference if reference else math.nan


@dataclass(frozen=True)
class RawReference:
    """A raw mesh with what the other variants of its structure are compared against.

    Build it once per structure with :func:`raw_reference`, for every variant to reuse.
    """

    mesh: SurfaceMesh
    volume_mm3: float
    area_mm2: float
    face_normals: np.ndarray  # (m, 3) of ``mesh``, see spineflow.geometry.measures.face_normals
    index: SurfaceIndex  # of ``mesh``, for the distances to it


def raw_reference(raw: SurfaceMesh) -> RawReference:
    """The :class:`RawReference` of a raw mesh (world mm)."""
    normals = face_normals(raw.vertices, raw.faces)
    return RawReference(
        raw, signed_volume(raw.vertices, raw.faces), float(_areas(normals).sum()), normals, SurfaceIndex(raw)
    )


def _areas(normals: np.ndarray) -> np.ndarray:
    """(m,) triangle areas in mm^2 from their ``face_normals`` (as geometry.face_areas)."""
    return 0.5 * np.linalg.norm(normals, axis=1)


def mesh_metrics(
    vertices: np.ndarray,
    faces: np.ndarray,
    raw: SurfaceMesh | RawReference | None = None,
    endplate: np.ndarray | None = None,
    curvature: np.ndarray | None = None,
    topology: dict[str, int | bool] | None = None,
    normals: np.ndarray | None = None,
) -> dict[str, float | int | bool]:
    """All per-mesh metrics of :data:`METRICS` except the interface ones.

    Parameters
    ----------
    vertices, faces : the mesh (world mm).
    raw : the raw mesh of the same structure (or its :func:`raw_reference`); gives the
        changes, distances and flips (flips only when its faces equal ``faces``). None for
        the raw variant itself.
    endplate : (n,) mask of endplate / interface vertices, or None.
    curvature : (n,) precomputed mean curvature (1/mm), else computed here.
    topology : precomputed ``topology_counts(faces, n)`` (it depends on the faces only).
    normals : precomputed (m, 3) ``spineflow.geometry.measures.face_normals(vertices, faces)``.
    """
    row: dict[str, float | int | bool] = {name: math.nan for name in METRIC_NAMES}
    row["n_vertices"], row["n_faces"] = len(vertices), len(faces)
    row.update(topology_counts(faces, len(vertices)) if topology is None else topology)
    row["volume_mm3"] = signed_volume(vertices, faces)
    normals = face_normals(vertices, faces) if normals is None else normals
    areas = _areas(normals)
    row["area_mm2"] = float(areas.sum())
    row["self_intersecting_faces"] = self_intersecting_faces(vertices, faces)
    row["zero_area_faces"] = int(zero_area_mask(areas).sum())
    row["folded_faces"] = int(coplanar_fold_mask(vertices, faces).sum())
    row.update(triangle_quality(vertices, faces))
    if curvature is None:
        curvature = mean_curvature(vertices, faces)
    row.update(curvature_summary(curvature, endplate))
    if raw is not None:
        reference = raw_reference(raw) if isinstance(raw, SurfaceMesh) else raw
        row["volume_change_pct"] = _percent_change(row["volume_mm3"], reference.volume_mm3)
        row["area_change_pct"] = _percent_change(row["area_mm2"], reference.area_mm2)
        raw_faces = reference.mesh.faces
        if raw_faces.shape == faces.shape and np.array_equal(raw_faces, faces):
            row["flipped_faces"] = int(
                flipped_face_mask(
                    reference.mesh.vertices, vertices, faces, reference.face_normals, normals
                ).sum()
            )
        distances = surface_distance(vertices, reference.index)
        row["mean_distance_to_raw_mm"] = float(distances.mean())
        row["max_distance_to_raw_mm"] = float(distances.max())
    return row


def contact_mask(structure: str, meshes: dict[str, SurfaceMesh]) -> np.ndarray | None:
    """The endplate (vertebra) or interface (disc) vertex mask of the smoothed mesh, if any."""
    smoothed = meshes.get("smoothed")
    if smoothed is None:
        return None
    key = "endplate" if structure.startswith("vertebra") else "interface"
    values = smoothed.vertex_data.get(key)
    return None if values is None else np.asarray(values) != 0


def structure_metrics(
    subject: str,
    structure: str,
    meshes: dict[str, SurfaceMesh],
    interface: dict[str, float] | None = None,
    curvatures: dict[str, np.ndarray] | None = None,
) -> list[dict]:
    """One row per mesh variant of one structure.

    Parameters
    ----------
    subject : subject id.
    structure : ``vertebra-20`` or ``disc-120``.
    meshes : variant (``raw``, ``smoothed``, ``conventional``) -> mesh; missing variants skipped.
    interface : interface numbers of a disc (:func:`spineflow.qc.interface.interface_metrics`,
        keys with or without the ``interface_`` prefix), put on the smoothed row.
    curvatures : variant -> precomputed (n,) mean curvature, filled in here when given.

    Notes
    -----
    The endplate mask of the smoothed vertebra (``interface`` of a smoothed disc) is applied to
    the raw and conventional variants too when they have the same vertex count (smoothing moves
    vertices, it does not renumber them), so the curvature columns compare like with like.
    """
    kind, label = parse_structure_name(structure)
    mask = contact_mask(structure, meshes)
    raw = meshes.get("raw")
    reference = None  # of the raw mesh, from its own row (raw comes first in VARIANTS)
    # topology and curvature neighbourhood of each distinct (faces, n): variants that only
    # move vertices share them
    by_faces: list[tuple[np.ndarray, int, dict, tuple[np.ndarray, np.ndarray]]] = []
    rows = []
    for variant in VARIANTS:
        mesh = meshes.get(variant)
        if mesh is None:
            continue
        n = len(mesh.vertices)
        variant_mask = mask if mask is not None and len(mask) == n else None
        known = next(
            (
                entry
                for entry in by_faces
                if entry[1] == n
                and entry[0].shape == mesh.faces.shape
                and np.array_equal(entry[0], mesh.faces)
            ),
            None,
        )
        if known is None:
            known = (
                mesh.faces,
                n,
                topology_counts(mesh.faces, n),
                ring_neighbourhood(mesh.faces, n, rings=2),
            )
            by_faces.append(known)
        normals = face_normals(mesh.vertices, mesh.faces)
        curvature = mean_curvature(mesh.vertices, mesh.faces, known[3], normals)
        if curvatures is not None:
            curvatures[variant] = curvature
        row = {"subject": subject, "structure": structure, "kind": kind, "label": label, "variant": variant}
        row.update(
            mesh_metrics(
                mesh.vertices,
                mesh.faces,
                reference if variant != "raw" else None,
                variant_mask,
                curvature,
                known[2],
                normals,
            )
        )
        if variant == "raw" and len(meshes) > 1:
            reference = RawReference(raw, row["volume_mm3"], row["area_mm2"], normals, SurfaceIndex(raw))
        if variant == "smoothed" and interface:
            prefixed = {
                k if k.startswith("interface_") else f"interface_{k}": v for k, v in interface.items()
            }
            unknown = set(prefixed) - set(INTERFACE_METRICS)
            if unknown:
                raise ValueError(f"unknown interface metrics {sorted(unknown)}")
            row.update(prefixed)
        rows.append(row)
    return rows


def disc_interface(
    structure: str,
    meshes: dict[str, dict[str, SurfaceMesh]],
    threshold: Callable[[int], float] | None = None,
    indexes: dict[int, SurfaceIndex] | None = None,
) -> dict[str, float] | None:
    """Interface numbers of a smoothed disc against its smoothed neighbour vertebrae.

    ``meshes`` is structure -> variant -> mesh of the whole subject; ``threshold`` maps a
    vertebra label to its contact distance in mm (default: the repository config's
    ``contact_threshold_mm``, :func:`default_contact_threshold`); ``indexes`` keeps vertebra
    label -> ``SurfaceIndex`` of the smoothed vertebra across the discs of a subject (filled
    in here).
    None when the disc is not smoothed or has no smoothed neighbour vertebra.
    """
    kind, label = parse_structure_name(structure)
    disc = meshes.get(structure, {}).get("smoothed")
    if kind != "disc" or disc is None:
        return None
    present = {parse_structure_name(n)[1] for n in meshes if n.startswith("vertebra-")}
    vertebrae = {
        v: meshes[f"vertebra-{v}"]["smoothed"]
        for v in disc_neighbours(label, present)
        if v is not None and "smoothed" in meshes.get(f"vertebra-{v}", {})
    }
    if not vertebrae:
        return None
    if threshold is None:
        threshold = default_contact_threshold
    if indexes is not None:
        for v, vertebra in vertebrae.items():
            if v not in indexes:
                indexes[v] = SurfaceIndex(vertebra)
    return interface_metrics(disc, vertebrae, threshold, raw=meshes[structure].get("raw"), indexes=indexes)


def subject_meshes(subject_dir: str | os.PathLike) -> dict[str, dict[str, SurfaceMesh]]:
    """structure name -> variant -> mesh, for every PLY under ``{subject_dir}/meshes/*/``."""
    subject_dir = Path(subject_dir)
    return variant_meshes({variant: subject_dir / "meshes" / variant for variant in VARIANTS})


def variant_meshes(folders: Mapping[str, str | os.PathLike | None]) -> dict[str, dict[str, SurfaceMesh]]:
    """structure name -> variant -> mesh, for every ``{structure}.ply`` in each variant's folder
    (``folders``: variant -> folder; a variant missing or None is skipped)."""
    found: dict[str, dict[str, SurfaceMesh]] = {}
    for variant in VARIANTS:
        if folders.get(variant) is None:
            continue
        for path in sorted(Path(folders[variant]).glob("*.ply")):
            try:
                parse_structure_name(path.stem)
            except ValueError:
                continue
            found.setdefault(path.stem, {})[variant] = read_ply(path)
    return found


def structure_sort_key(structure: str) -> tuple[int, int]:
    """Craniocaudal order: vertebra X and the disc below it together (X, 0/1)."""
    kind, label = parse_structure_name(structure)
    vertebra = label if kind == "vertebra" else label - 100
    return CRANIOCAUDAL_ORDER.index(vertebra), int(kind == "disc")


def subject_metrics(
    subject_dir: str | os.PathLike,
    subject: str | None = None,
    interface: dict[str, dict[str, float]] | None = None,
    compute_interface: bool = True,
) -> pd.DataFrame:
    """QC rows of every structure and variant of one subject's results folder.

    Parameters
    ----------
    subject_dir : ``results/{subject}`` holding ``meshes/{raw,smoothed,conventional}/*.ply``.
    subject : id written in the ``subject`` column (default: the folder name).
    interface : disc structure name -> interface numbers (see :data:`INTERFACE_METRICS`).
    compute_interface : compute them with :func:`disc_interface` for discs not in ``interface``.

    Returns
    -------
    DataFrame with columns :data:`ID_COLUMNS` + :data:`METRIC_NAMES`, one row per structure
    and variant, in craniocaudal order (empty with these columns when there are no meshes).
    """
    subject_dir = Path(subject_dir)
    subject = subject_dir.name if subject is None else subject
    rows: list[dict] = []
    meshes = subject_meshes(subject_dir)
    indexes: dict[int, SurfaceIndex] = {}
    for structure in sorted(meshes, key=structure_sort_key):
        numbers = (interface or {}).get(structure)
        if numbers is None and compute_interface:
            numbers = disc_interface(structure, meshes, indexes=indexes)
        rows += structure_metrics(subject, structure, meshes[structure], numbers)
    return metrics_frame(rows)


def default_contact_threshold(vertebra_label: int) -> float:
    """Contact distance in mm of ``vertebra_label`` from the repository config's table."""
    from ..config import default_config

    return contact_threshold_mm(default_config()["contact_threshold_mm"], vertebra_label)


def write_csv_atomic(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write ``frame`` as CSV (no index) through a temporary sibling and ``os.replace``."""
    with atomic_file(path) as temporary:
        frame.to_csv(temporary, index=False)
