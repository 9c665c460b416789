"""Quality metrics of triangle surface meshes, one row per structure and mesh variant.

Every function takes plain arrays: ``vertices`` float64 (n, 3) in world mm and
``faces`` int64 (m, 3) counter-clockwise from outside. The metrics, their units and
meanings are listed once in :data:`METRICS` (rendered into the README and the report
with :func:`metrics_markdown` / :func:`metrics_html`). Flags come from per-metric
thresholds (``qc.thresholds`` of the config) via :func:`flag_rows`.
"""

from __future__ import annotations

import html
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .interface import INTERFACE_METRICS as _DISC_INTERFACE_METRICS
from .interface import interface_metrics
from ..levels import contact_threshold_mm
from ..io.labels import CRANIOCAUDAL_ORDER, disc_neighbours, parse_structure_name
from .curvature import mean_curvature as quadric_mean_curvature
from .curvature import ring_neighbourhood
from ..geometry.distance import SurfaceIndex, surface_distance
from ..geometry.measures import (ZERO_AREA_MM2, face_areas, face_normals, flipped_face_mask,
                                 signed_volume, vertex_normals, zero_area_mask)
from ..geometry.intersection import faces_intersect as _faces_intersect
from ..geometry.topology import topology_counts
from ..io.atomic import atomic_file
from ..io.ply import SurfaceMesh, read_ply

VARIANTS = ("raw", "smoothed", "conventional")
CURVATURE_FIT_LIMIT = 20.0  # 1/mm: |H| beyond a 0.05 mm radius is a failed quadric fit


@dataclass(frozen=True)
class Metric:
    """One QC column: its name, unit, meaning and the mesh variants that have it."""

    name: str
    unit: str
    meaning: str
    variants: tuple[str, ...] = VARIANTS


_VS_RAW = ("smoothed", "conventional")

METRICS: tuple[Metric, ...] = (
    Metric("n_vertices", "count", "vertices of the mesh"),
    Metric("n_faces", "count", "triangles of the mesh"),
    Metric("boundary_edges", "count", "edges used by one face only (holes); 0 when closed"),
    Metric("nonmanifold_edges", "count", "edges used by more than two faces"),
    Metric("nonmanifold_vertices", "count",
           "vertices whose faces form more than one fan (two surfaces touching at a point)"),
    Metric("inconsistent_edges", "count",
           "edges whose two faces traverse them in the same direction (inconsistent orientation)"),
    Metric("components", "count", "connected components of faces (1 for one closed structure)"),
    Metric("watertight", "bool", "every edge is used by exactly two faces"),
    Metric("manifold", "bool", "no non-manifold edge or vertex and a consistent orientation"),
    Metric("volume_mm3", "mm^3", "signed enclosed volume (positive when faces point outward)"),
    Metric("area_mm2", "mm^2", "surface area"),
    Metric("volume_change_pct", "%", "volume change against the raw mesh", _VS_RAW),
    Metric("area_change_pct", "%", "area change against the raw mesh", _VS_RAW),
    Metric("self_intersecting_faces", "count",
           "faces crossing another face of the same mesh (pymeshlab candidates confirmed by an "
           "exact edge-triangle test; coplanar contact not counted)"),
    Metric("zero_area_faces", "count", f"faces with area at most {ZERO_AREA_MM2:g} mm^2"),
    Metric("flipped_faces", "count",
           "faces whose normal points against the same face's normal on the raw mesh "
           "(only when the faces are the raw faces)", _VS_RAW),
    Metric("mean_distance_to_raw_mm", "mm",
           "mean distance of the vertices to the raw surface (point to surface)", _VS_RAW),
    Metric("max_distance_to_raw_mm", "mm",
           "largest distance of a vertex to the raw surface (point to surface)", _VS_RAW),
    Metric("endplate_vertices", "count",
           "vertices of the endplate contact selection (vertebrae) or of the disc interface (discs)"),
    Metric("endplate_abs_h_mean", "1/mm",
           "mean |H| (mean curvature, quadric fitting) on the endplate / interface vertices; "
           "stair-steps make it large"),
    Metric("endplate_h_std", "1/mm",
           "standard deviation of signed H on the endplate / interface vertices (stair-step "
           "ridges alternate convex and concave)"),
    Metric("rest_abs_h_mean", "1/mm", "mean |H| on the other vertices"),
    Metric("curvature_failed_vertices", "count",
           f"vertices whose quadric fit failed (|H| > {CURVATURE_FIT_LIMIT:g} 1/mm or not finite), "
           "left out of the curvature columns"),
    Metric("rest_h_std", "1/mm", "standard deviation of signed H on the other vertices"),
    Metric("min_angle_deg", "deg", "smallest triangle angle of the mesh"),
    Metric("min_angle_p1_deg", "deg", "1st percentile of the per-triangle smallest angle"),
    Metric("min_angle_p5_deg", "deg", "5th percentile of the per-triangle smallest angle"),
    Metric("below_10_deg_pct", "%", "share of triangles whose smallest angle is below 10 deg"),
    Metric("max_aspect_ratio", "1",
           "largest triangle aspect ratio, circumradius / (2 inradius): 1 for equilateral"),
)


def _interface_unit(key: str) -> str:
    for suffix, unit in (("_mm2", "mm^2"), ("_mm", "mm"), ("_deg", "deg"), ("_fraction", "1")):
        if key.endswith(suffix):
            return unit
    return "count"


# Disc interface numbers (spineflow.qc.interface.interface_metrics), on the smoothed disc rows.
METRICS += tuple(Metric(f"interface_{key}", _interface_unit(key), meaning, ("smoothed",))
                 for key, meaning in _DISC_INTERFACE_METRICS.items())
METRIC_NAMES = tuple(metric.name for metric in METRICS)
INTERFACE_METRICS = tuple(name for name in METRIC_NAMES if name.startswith("interface_"))
ID_COLUMNS = ("subject", "structure", "kind", "label", "variant")

# Metrics that are legitimately NaN on some rows of their variants (not defined there): a disc
# without smoothed neighbours has no interface numbers, a mesh without endplate vertices no
# endplate curvature, a re-triangulated mesh no flipped-face count. Every other non-finite
# value of a metric with a rule fails that rule (see flag_rows).
NAN_MEANS_UNDEFINED = frozenset({"flipped_faces", "endplate_abs_h_mean", "endplate_h_std",
                                 "rest_abs_h_mean", "rest_h_std", *INTERFACE_METRICS})
_METRIC_VARIANTS = {metric.name: metric.variants for metric in METRICS}
_RULE_KEYS = {"warn_above", "fail_above", "warn_below", "fail_below", "abs", "variants"}


# --- topology -------------------------------------------------------------------------------

# --- geometry -------------------------------------------------------------------------------

def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total area in mm^2."""
    return float(face_areas(vertices, faces).sum())


def triangle_quality(vertices: np.ndarray, faces: np.ndarray,
                     normals: np.ndarray | None = None) -> dict[str, float]:
    """Triangle angles and aspect ratios.

    ``normals`` is ``spineflow.geometry.measures.face_normals(vertices, faces)`` (m, 3) when already
    computed (it is the cross product at corner 0).

    Returns
    -------
    dict with ``min_angle_deg`` (smallest angle of any face, degrees), ``min_angle_p1_deg``
    and ``min_angle_p5_deg`` (1st and 5th percentile of each face's smallest angle),
    ``below_10_deg_pct`` (share of faces whose smallest angle is below 10 degrees, %) and
    ``max_aspect_ratio`` (largest circumradius / (2 inradius), 1 for an equilateral
    triangle, inf for a degenerate one).
    """
    if len(faces) == 0:
        return {"min_angle_deg": math.nan, "min_angle_p1_deg": math.nan,
                "min_angle_p5_deg": math.nan, "below_10_deg_pct": math.nan,
                "max_aspect_ratio": math.nan}
    corners = vertices[faces]
    # edges[k] runs from corner k to corner k + 1, so it is the side opposite corner k + 2,
    # and corner k sits between edges[k] and -edges[k - 1]
    edges = [corners[:, (k + 1) % 3] - corners[:, k] for k in range(3)]
    lengths = np.stack([np.linalg.norm(edges[(k + 1) % 3], axis=1) for k in range(3)],
                       axis=1)  # lengths[:, k] is the side opposite corner k
    angles = []
    for k in range(3):
        before = edges[(k + 2) % 3]
        cross = normals if k == 0 and normals is not None else np.cross(edges[k], before)
        angles.append(np.arctan2(np.linalg.norm(cross, axis=1),
                                 -np.einsum("ij,ij->i", edges[k], before)))
    min_angle = np.degrees(np.minimum(np.minimum(angles[0], angles[1]), angles[2]))
    a, b, c = lengths.T
    s = 0.5 * (a + b + c)
    area = np.sqrt(np.clip(s * (s - a) * (s - b) * (s - c), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = (a * b * c) * s / (8.0 * area * area)  # R / (2 r) with R = abc/4A, r = A/s
    aspect = np.where(area > 0, aspect, np.inf)
    return {"min_angle_deg": float(min_angle.min()),
            "min_angle_p1_deg": float(np.percentile(min_angle, 1)),
            "min_angle_p5_deg": float(np.percentile(min_angle, 5)),
            "below_10_deg_pct": float(100.0 * np.mean(min_angle < 10.0)),
            "max_aspect_ratio": float(aspect.max())}


def self_intersecting_faces(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Faces crossing another face of the same mesh.

    pymeshlab's per-face self-intersection selection proposes the candidates; it also selects
    coplanar faces that merely touch at a shared vertex (common on raw marching-cubes walls), so
    each candidate pair is confirmed by an exact edge-through-triangle test
    (:func:`spineflow.geometry.intersection.faces_intersect`). Returns the number of faces
    with at least one confirmed crossing.

    A compiled grid search (:func:`spineflow.qc._kernels.crossing_candidate_pairs`) first lists
    every pair of faces with overlapping bounding boxes that a loosened form of the exact test
    keeps; only when there is one is pymeshlab asked, and the exact test then runs on those
    pairs whose two faces pymeshlab selected. The count is the one pymeshlab's candidates and
    the exact test give over all pairs; a mesh without crossings (nearly every mesh) never
    reaches pymeshlab.
    """
    from ._kernels import crossing_candidate_pairs  # numba: only the QC stage compiles it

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


def mean_curvature(vertices: np.ndarray, faces: np.ndarray,
                   neighbourhood: tuple[np.ndarray, np.ndarray] | None = None,
                   normals: np.ndarray | None = None) -> np.ndarray:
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
        vertices, faces, rings=2, neighbourhood=neighbourhood,
        normals=None if normals is None else vertex_normals(vertices, faces, normals))
    values[~np.isfinite(values) | (np.abs(values) > CURVATURE_FIT_LIMIT)] = np.nan
    return values


def curvature_summary(curvature: np.ndarray, endplate: np.ndarray | None) -> dict[str, float]:
    """Mean |H| and std of H on the endplate vertices and on the rest (1/mm, NaN if empty)."""
    endplate = np.zeros(len(curvature), bool) if endplate is None else np.asarray(endplate) != 0
    result: dict[str, float] = {"endplate_vertices": int(endplate.sum()),
                                "curvature_failed_vertices": int(np.sum(~np.isfinite(curvature)))}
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
    return RawReference(raw, signed_volume(raw.vertices, raw.faces),
                        float(_areas(normals).sum()), normals, SurfaceIndex(raw))


def _areas(normals: np.ndarray) -> np.ndarray:
    """(m,) triangle areas in mm^2 from their ``face_normals`` (as geometry.face_areas)."""
    return 0.5 * np.linalg.norm(normals, axis=1)


def mesh_metrics(vertices: np.ndarray, faces: np.ndarray,
                 raw: SurfaceMesh | RawReference | None = None,
                 endplate: np.ndarray | None = None,
                 curvature: np.ndarray | None = None,
                 topology: dict[str, int | bool] | None = None,
                 normals: np.ndarray | None = None) -> dict[str, float | int | bool]:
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
    row.update(triangle_quality(vertices, faces, normals))
    if curvature is None:
        curvature = mean_curvature(vertices, faces)
    row.update(curvature_summary(curvature, endplate))
    if raw is not None:
        reference = raw_reference(raw) if isinstance(raw, SurfaceMesh) else raw
        row["volume_change_pct"] = _percent_change(row["volume_mm3"], reference.volume_mm3)
        row["area_change_pct"] = _percent_change(row["area_mm2"], reference.area_mm2)
        raw_faces = reference.mesh.faces
        if raw_faces.shape == faces.shape and np.array_equal(raw_faces, faces):
            row["flipped_faces"] = int(flipped_face_mask(
                reference.mesh.vertices, vertices, faces, reference.face_normals, normals).sum())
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


def structure_metrics(subject: str, structure: str, meshes: dict[str, SurfaceMesh],
                      interface: dict[str, float] | None = None,
                      curvatures: dict[str, np.ndarray] | None = None) -> list[dict]:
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
        known = next((entry for entry in by_faces if entry[1] == n
                      and entry[0].shape == mesh.faces.shape
                      and np.array_equal(entry[0], mesh.faces)), None)
        if known is None:
            known = (mesh.faces, n, topology_counts(mesh.faces, n),
                     ring_neighbourhood(mesh.faces, n, rings=2))
            by_faces.append(known)
        normals = face_normals(mesh.vertices, mesh.faces)
        curvature = mean_curvature(mesh.vertices, mesh.faces, known[3], normals)
        if curvatures is not None:
            curvatures[variant] = curvature
        row = {"subject": subject, "structure": structure, "kind": kind, "label": label,
               "variant": variant}
        row.update(mesh_metrics(mesh.vertices, mesh.faces, reference if variant != "raw" else None,
                                variant_mask, curvature, known[2], normals))
        if variant == "raw" and len(meshes) > 1:
            reference = RawReference(raw, row["volume_mm3"], row["area_mm2"], normals,
                                     SurfaceIndex(raw))
        if variant == "smoothed" and interface:
            prefixed = {k if k.startswith("interface_") else f"interface_{k}": v
                        for k, v in interface.items()}
            unknown = set(prefixed) - set(INTERFACE_METRICS)
            if unknown:
                raise ValueError(f"unknown interface metrics {sorted(unknown)}")
            row.update(prefixed)
        rows.append(row)
    return rows


def disc_interface(structure: str, meshes: dict[str, dict[str, SurfaceMesh]],
                   threshold: Callable[[int], float] | None = None,
                   indexes: dict[int, SurfaceIndex] | None = None) -> dict[str, float] | None:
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
    vertebrae = {v: meshes[f"vertebra-{v}"]["smoothed"] for v in disc_neighbours(label, present)
                 if v is not None and "smoothed" in meshes.get(f"vertebra-{v}", {})}
    if not vertebrae:
        return None
    if threshold is None:
        threshold = default_contact_threshold
    if indexes is not None:
        for v, vertebra in vertebrae.items():
            if v not in indexes:
                indexes[v] = SurfaceIndex(vertebra)
    return interface_metrics(disc, vertebrae, threshold, raw=meshes[structure].get("raw"),
                             indexes=indexes)


def subject_meshes(subject_dir: str | os.PathLike) -> dict[str, dict[str, SurfaceMesh]]:
    """structure name -> variant -> mesh, for every PLY under ``{subject_dir}/meshes/*/``."""
    subject_dir = Path(subject_dir)
    return variant_meshes({variant: subject_dir / "meshes" / variant for variant in VARIANTS})


def variant_meshes(folders: Mapping[str, str | os.PathLike | None]
                   ) -> dict[str, dict[str, SurfaceMesh]]:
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


def subject_metrics(subject_dir: str | os.PathLike, subject: str | None = None,
                    interface: dict[str, dict[str, float]] | None = None,
                    compute_interface: bool = True) -> pd.DataFrame:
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


def metrics_frame(rows: list[dict]) -> pd.DataFrame:
    """Rows -> DataFrame with the identifier and metric columns in the documented order."""
    frame = pd.DataFrame(rows, columns=list(ID_COLUMNS) + list(METRIC_NAMES))
    extra = [c for c in pd.DataFrame(rows).columns if c not in frame.columns] if rows else []
    for column in extra:
        frame[column] = [row.get(column) for row in rows]
    return frame


# --- flags ----------------------------------------------------------------------------------

FLAG_LEVELS = ("ok", "warn", "fail")


_BOUND = {"type": "number"}
THRESHOLDS_SCHEMA: dict = {
    "type": "object",
    "additionalProperties": {
        "type": "object", "additionalProperties": False,
        "properties": {**{key: _BOUND for key in ("warn_above", "fail_above", "warn_below",
                                                  "fail_below")},
                       "abs": {"type": "boolean"},
                       "variants": {"type": "array", "minItems": 1, "uniqueItems": True,
                                    "items": {"enum": list(VARIANTS)}}}},
}


def default_thresholds() -> dict[str, dict]:
    """The flag rules of the repository config (``qc.thresholds`` in ``config/config.yaml``)."""
    from ..config import default_config

    return default_config()["qc"]["thresholds"]


def default_contact_threshold(vertebra_label: int) -> float:
    """Contact distance in mm of ``vertebra_label`` from the repository config's table."""
    from ..config import default_config

    return contact_threshold_mm(default_config()["contact_threshold_mm"], vertebra_label)


def check_thresholds(thresholds: dict[str, dict]) -> None:
    """Raise ValueError on an unknown metric or rule key, a bound that is not a finite
    number, a non-boolean ``abs`` or an unknown variant (the message names the metric)."""
    if not isinstance(thresholds, dict):
        raise ValueError(f"QC thresholds must be a mapping metric -> rule, got "
                         f"{type(thresholds).__name__}")
    for metric, rule in thresholds.items():
        if metric not in METRIC_NAMES:
            raise ValueError(f"QC threshold for unknown metric {metric!r}")
        if not isinstance(rule, dict):
            raise ValueError(f"QC threshold {metric!r}: must be a mapping, got {rule!r}")
        unknown = set(rule) - _RULE_KEYS
        if unknown:
            raise ValueError(f"QC threshold {metric!r}: unknown keys {sorted(unknown)}")
        for key in _RULE_KEYS - {"abs", "variants"}:
            bound = rule.get(key)
            if bound is None:
                continue
            if (isinstance(bound, bool) or not isinstance(bound, (int, float))
                    or not math.isfinite(bound)):
                raise ValueError(f"QC threshold {metric}.{key}: must be a finite number, "
                                 f"got {bound!r}")
        if "abs" in rule and not isinstance(rule["abs"], bool):
            raise ValueError(f"QC threshold {metric}.abs: must be true or false, got "
                             f"{rule['abs']!r}")
        variants = rule.get("variants", VARIANTS)
        if (not isinstance(variants, (list, tuple)) or not variants
                or any(v not in VARIANTS for v in variants)):
            raise ValueError(f"QC threshold {metric}.variants: must be a list of "
                             f"{', '.join(VARIANTS)}, got {variants!r}")


def flag_rows(frame: pd.DataFrame, thresholds: dict[str, dict] | None = None) -> pd.DataFrame:
    """Copy of ``frame`` with ``flag`` (ok / warn / fail) and ``flag_reason`` columns.

    Parameters
    ----------
    frame : QC rows (columns of :func:`subject_metrics`).
    thresholds : metric -> rule with any of ``warn_above``, ``fail_above``, ``warn_below``,
        ``fail_below`` (strict comparisons), ``abs`` (compare |value|) and ``variants`` (the
        variants the rule applies to, default all). Default: ``qc.thresholds`` of the
        repository config (:func:`default_thresholds`).

    ``flag_reason`` lists every broken bound as ``metric=value > bound (level)``, joined by
    ``"; "``; it is empty for ok rows. A non-finite value of a metric with a rule fails
    (``metric=inf not finite (fail)``): +-inf always, NaN unless the metric is one of
    :data:`NAN_MEANS_UNDEFINED` or not defined for the row's variant. A metric missing from
    the frame never flags.
    """
    thresholds = default_thresholds() if thresholds is None else thresholds
    check_thresholds(thresholds)
    frame = frame.copy(deep=False)  # new columns only; the caller's frame is left as it is
    level = np.zeros(len(frame), dtype=np.int64)
    reasons: list[list[str]] = [[] for _ in range(len(frame))]
    variant = frame["variant"].to_numpy() if "variant" in frame else np.full(len(frame), "")
    of_variants: dict[tuple, np.ndarray] = {}
    for metric, rule in thresholds.items():
        if metric not in frame:
            continue
        try:
            values = frame[metric].to_numpy(dtype=np.float64, na_value=np.nan)
        except (TypeError, ValueError):
            values = pd.to_numeric(frame[metric], errors="coerce").to_numpy(dtype=np.float64)
        compared = np.abs(values) if rule.get("abs") else values
        variants = tuple(rule.get("variants", VARIANTS))
        if variants not in of_variants:
            of_variants[variants] = np.isin(variant, list(variants))
        finite = np.isfinite(values)
        defined = np.isin(variant, list(_METRIC_VARIANTS.get(metric, VARIANTS)))
        broken_value = of_variants[variants] & ~finite & (
            np.isinf(values) | (defined & (metric not in NAN_MEANS_UNDEFINED)))
        for i in np.flatnonzero(broken_value):
            reasons[i].append(f"{metric}={values[i]:g} not finite (fail)")
            level[i] = 2
        applies = of_variants[variants] & finite
        for bound_level, side in ((2, "fail"), (1, "warn")):
            for direction, symbol in (("above", ">"), ("below", "<")):
                bound = rule.get(f"{side}_{direction}")
                if bound is None:
                    continue
                broken = applies & (compared > bound if direction == "above" else compared < bound)
                for i in np.flatnonzero(broken):
                    if side == "warn" and any(_reason_metric(r) == metric for r in reasons[i]):
                        continue  # already failed on this metric
                    name = f"|{metric}|" if rule.get("abs") else metric
                    reasons[i].append(f"{name}={_format(compared[i])} {symbol} {bound:g} ({side})")
                    level[i] = max(level[i], bound_level)
    frame["flag"] = [FLAG_LEVELS[k] for k in level]
    frame["flag_reason"] = ["; ".join(r) for r in reasons]
    return frame


def structure_flags(frame: pd.DataFrame, variants: tuple[str, ...] = ("raw", "smoothed")) -> dict[str, str]:
    """structure -> worst flag over the flagged rows of ``variants`` (the structure's verdict)."""
    if "flag" not in frame or frame.empty:
        return {}
    rows = frame[frame["variant"].isin(variants)]
    rank = rows["flag"].map({level: i for i, level in enumerate(FLAG_LEVELS)})
    worst = rank.groupby(rows["structure"]).max()
    return {name: FLAG_LEVELS[int(level)] for name, level in worst.items()}


def _format(value: float) -> str:
    return f"{value:.6g}"


def _reason_metric(reason: str) -> str:
    return reason.split("=", 1)[0].strip("|")


# --- documentation and files ----------------------------------------------------------------

TRIANGLE_QUALITY_DOC = """
## Triangle quality

The smoothed surfaces are meant to seed finite-element meshes: a tetrahedral mesher that keeps
the surface (TetGen with `-Y`) must build its tets on these very triangles, so a sliver on the
surface becomes a flat tet next to it. Measured here (`shared/METHOD.md`, TetGen 1.6,
`pq1.5/10Y`, TPTBox MRI vertebra): a surface with a 1.1 deg smallest triangle angle gave tets
with dihedral angles down to 0.22 deg (4.2 % of tets below 10 deg); the raw marching-cubes surface
(30 deg) 1.5 deg (0.55 %); the relaxed surface (19.5 deg) 1.8 deg (0.65-1.0 %). So the flags
mark what harms an FE model:

- `min_angle_deg` below 5 deg warns: the target of the `default` presets' quality step
  (`relax_iterations`); below 1 deg fails: the triangle is all but degenerate (its stiffness
  contribution is ill-conditioned, about 1/sin of the angle, and the tets the mesher must attach
  to it are near-flat).
- `min_angle_p1_deg` below 10 deg warns: more than 1 % of the triangles are poor (< 10 deg),
  a structure-wide problem rather than one bad spot (the `default` presets give at least 13 deg
  even on 1 x 1 x 3.3 mm voxels, whose raw marching cubes has 11.8 deg; 20-30 deg on isotropic
  voxels).
- `max_aspect_ratio` above 20 warns (circumradius / 2 inradius; a triangle with a
  smallest angle of 5 deg between two equal sides has 6.0, an isosceles cap with a largest angle
  of 160 deg 16.7, one of 163 deg about 20): caps whose largest angle approaches 180 deg spoil the gradient
  accuracy of linear elements even when no angle is small.
- `interface_min_face_angle_deg` uses the same 5 / 1 deg bounds on the disc-vertebra interface
  triangles.

Raw and conventional rows are not flagged for triangle quality (they are references, not FE
input).
"""


def metrics_markdown() -> str:
    """The :data:`METRICS` table as Markdown (for the README)."""
    lines = ["| metric | unit | meaning | variants |", "|---|---|---|---|"]
    for metric in METRICS:
        lines.append(f"| `{metric.name}` | {metric.unit} | {metric.meaning} | "
                     f"{', '.join(metric.variants)} |")
    return "\n".join(lines) + "\n"


def metrics_doc() -> str:
    """``docs/qc-metrics.md``: the metrics table and the default thresholds as config YAML.

    Regenerate with ``python -c "from spineflow.qc.metrics import metrics_doc; print(metrics_doc(), end='')"
    > docs/qc-metrics.md`` (a test keeps the file in sync).
    """
    import yaml

    thresholds = yaml.safe_dump({"qc": {"thresholds": default_thresholds()}}, sort_keys=False,
                                default_flow_style=None)
    return ("# QC metrics\n\n"
            "One row per structure (`vertebra-L`, `disc-D`) and mesh variant (raw, smoothed, "
            "conventional) in `results/{subject}/qc/metrics.csv` and `reports/cohort_metrics.csv`, "
            "after the identifier columns `subject, structure, kind, label, variant` and followed by "
            "`flag` (ok / warn / fail) and `flag_reason`. Generated from `spineflow.qc.metrics.METRICS`.\n\n"
            + metrics_markdown() +
            "\n## Flags\n\n"
            "Each rule compares a metric (its absolute value with `abs: true`) with strict bounds "
            "`warn_above`, `fail_above`, `warn_below`, `fail_below`, on the listed `variants` (all "
            "when omitted). A non-finite value fails its rule (`metric=inf not finite`): +-inf "
            "always, NaN unless the metric is not defined for that row (the interface columns on "
            "discs without smoothed neighbours, the endplate/rest curvature columns, "
            "`flipped_faces`, or a variant the metric does not have). A row's flag is its "
            "worst broken bound; a structure's verdict in the report is its worst flag over its raw "
            "and smoothed rows. Defaults (`qc.thresholds` in `config/config.yaml`):\n\n"
            "```yaml\n" + thresholds + "```\n" + TRIANGLE_QUALITY_DOC)


def metrics_html() -> str:
    """The :data:`METRICS` table as an HTML ``<table>`` (for the report)."""
    rows = "".join(
        f"<tr><td><code>{html.escape(m.name)}</code></td><td>{html.escape(m.unit)}</td>"
        f"<td>{html.escape(m.meaning)}</td><td>{html.escape(', '.join(m.variants))}</td></tr>"
        for m in METRICS)
    return ("<table class=\"metrics\"><thead><tr><th>metric</th><th>unit</th><th>meaning</th>"
            f"<th>variants</th></tr></thead><tbody>{rows}</tbody></table>")


def write_csv_atomic(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write ``frame`` as CSV (no index) through a temporary sibling and ``os.replace``."""
    with atomic_file(path) as temporary:
        frame.to_csv(temporary, index=False)
