"""The QC metrics table and its flag rules: what each column means and how it is flagged.

The one home of the QC table's definition, shared by the QC stage (:mod:`spineflow.qc.metrics`
computes the columns and imports these from here) and the cohort report, which reads the QC
outputs and needs only these definitions (no QC computation module): :data:`METRICS` (name,
unit, meaning, variants of every column), the identifier columns, the flag rules' schema and
check (``qc.thresholds`` of the config), :func:`flag_rows` and the rendered documentation
(:func:`metrics_markdown`, :func:`metrics_html`, :func:`metrics_doc`).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..geometry.measures import ZERO_AREA_MM2

# Disc interface numbers (spineflow.qc.interface.interface_metrics): key -> meaning.
DISC_INTERFACE_METRICS: dict[str, str] = {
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
    Metric(
        "nonmanifold_vertices",
        "count",
        "vertices whose faces form more than one fan (two surfaces touching at a point)",
    ),
    Metric(
        "inconsistent_edges",
        "count",
        "edges whose two faces traverse them in the same direction (inconsistent orientation)",
    ),
    Metric("components", "count", "connected components of faces (1 for one closed structure)"),
    Metric("watertight", "bool", "every edge is used by exactly two faces"),
    Metric("manifold", "bool", "no non-manifold edge or vertex and a consistent orientation"),
    Metric("volume_mm3", "mm^3", "signed enclosed volume (positive when faces point outward)"),
    Metric("area_mm2", "mm^2", "surface area"),
    Metric("volume_change_pct", "%", "volume change against the raw mesh", _VS_RAW),
    Metric("area_change_pct", "%", "area change against the raw mesh", _VS_RAW),
    Metric(
        "self_intersecting_faces",
        "count",
        "faces crossing another face of the same mesh (pymeshlab candidates confirmed by an "
        "exact edge-triangle test; coplanar contact not counted)",
    ),
    Metric("zero_area_faces", "count", f"faces with area at most {ZERO_AREA_MM2:g} mm^2"),
    Metric(
        "folded_faces",
        "count",
        "faces folded flat onto a neighbour across an edge (one plane, facing the other way: "
        "they overlap, which the crossing test does not count; TetGen rejects such a surface)",
    ),
    Metric(
        "flipped_faces",
        "count",
        "faces whose normal points against the same face's normal on the raw mesh "
        "(only when the faces are the raw faces)",
        _VS_RAW,
    ),
    Metric(
        "mean_distance_to_raw_mm",
        "mm",
        "mean distance of the vertices to the raw surface (point to surface)",
        _VS_RAW,
    ),
    Metric(
        "max_distance_to_raw_mm",
        "mm",
        "largest distance of a vertex to the raw surface (point to surface)",
        _VS_RAW,
    ),
    Metric(
        "endplate_vertices",
        "count",
        "vertices of the endplate contact selection (vertebrae) or of the disc interface (discs)",
    ),
    Metric(
        "endplate_abs_h_mean",
        "1/mm",
        "mean |H| (mean curvature, quadric fitting) on the endplate / interface vertices; "
        "stair-steps make it large",
    ),
    Metric(
        "endplate_h_std",
        "1/mm",
        "standard deviation of signed H on the endplate / interface vertices (stair-step "
        "ridges alternate convex and concave)",
    ),
    Metric("rest_abs_h_mean", "1/mm", "mean |H| on the other vertices"),
    Metric(
        "curvature_failed_vertices",
        "count",
        f"vertices whose quadric fit failed (|H| > {CURVATURE_FIT_LIMIT:g} 1/mm or not finite), "
        "left out of the curvature columns",
    ),
    Metric("rest_h_std", "1/mm", "standard deviation of signed H on the other vertices"),
    Metric("min_angle_deg", "deg", "smallest triangle angle of the mesh"),
    Metric("min_angle_p1_deg", "deg", "1st percentile of the per-triangle smallest angle"),
    Metric("min_angle_p5_deg", "deg", "5th percentile of the per-triangle smallest angle"),
    Metric("below_10_deg_pct", "%", "share of triangles whose smallest angle is below 10 deg"),
    Metric(
        "max_aspect_ratio",
        "1",
        "largest triangle aspect ratio, circumradius / (2 inradius): 1 for equilateral",
    ),
)


def _interface_unit(key: str) -> str:
    for suffix, unit in (("_mm2", "mm^2"), ("_mm", "mm"), ("_deg", "deg"), ("_fraction", "1")):
        if key.endswith(suffix):
            return unit
    return "count"


# Disc interface numbers (spineflow.qc.interface.interface_metrics), on the smoothed disc rows.
METRICS += tuple(
    Metric(f"interface_{key}", _interface_unit(key), meaning, ("smoothed",))
    for key, meaning in DISC_INTERFACE_METRICS.items()
)
METRIC_NAMES = tuple(metric.name for metric in METRICS)
INTERFACE_METRICS = tuple(name for name in METRIC_NAMES if name.startswith("interface_"))
ID_COLUMNS = ("subject", "structure", "kind", "label", "variant")

# Metrics that are legitimately NaN on some rows of their variants (not defined there): a disc
# without smoothed neighbours has no interface numbers, a mesh without endplate vertices no
# endplate curvature, a re-triangulated mesh no flipped-face count. Every other non-finite
# value of a metric with a rule fails that rule (see flag_rows).
NAN_MEANS_UNDEFINED = frozenset(
    {
        "flipped_faces",
        "endplate_abs_h_mean",
        "endplate_h_std",
        "rest_abs_h_mean",
        "rest_h_std",
        *INTERFACE_METRICS,
    }
)
_METRIC_VARIANTS = {metric.name: metric.variants for metric in METRICS}
_RULE_KEYS = {"warn_above", "fail_above", "warn_below", "fail_below", "abs", "variants"}


def metrics_frame(rows: list[dict]) -> pd.DataFrame:
    """Rows -> DataFrame with the identifier and metric columns in the documented order."""
    frame = pd.DataFrame(rows, columns=list(ID_COLUMNS) + list(METRIC_NAMES))
    extra = [c for c in pd.DataFrame(rows).columns if c not in frame.columns] if rows else []
    for column in extra:
        frame[column] = [row.get(column) for row in rows]
    return frame


FLAG_LEVELS = ("ok", "warn", "fail")


_BOUND = {"type": "number"}
THRESHOLDS_SCHEMA: dict = {
    "type": "object",
    "additionalProperties": {
        "type": "object",
        "additionalProperties": False,
        "properties": {
            **{key: _BOUND for key in ("warn_above", "fail_above", "warn_below", "fail_below")},
            "abs": {"type": "boolean"},
            "variants": {
                "type": "array",
                "minItems": 1,
                "uniqueItems": True,
                "items": {"enum": list(VARIANTS)},
            },
        },
    },
}


def default_thresholds() -> dict[str, dict]:
    """The flag rules of the repository config (``qc.thresholds`` in ``config/config.yaml``)."""
    from ..config import default_config

    return default_config()["qc"]["thresholds"]


def check_thresholds(thresholds: dict[str, dict]) -> None:
    """Raise ValueError on an unknown metric or rule key, a bound that is not a finite
    number, a non-boolean ``abs`` or an unknown variant (the message names the metric)."""
    if not isinstance(thresholds, dict):
        raise ValueError(f"QC thresholds must be a mapping metric -> rule, got {type(thresholds).__name__}")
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
            if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not math.isfinite(bound):
                raise ValueError(f"QC threshold {metric}.{key}: must be a finite number, got {bound!r}")
        if "abs" in rule and not isinstance(rule["abs"], bool):
            raise ValueError(f"QC threshold {metric}.abs: must be true or false, got {rule['abs']!r}")
        variants = rule.get("variants", VARIANTS)
        if (
            not isinstance(variants, (list, tuple))
            or not variants
            or any(v not in VARIANTS for v in variants)
        ):
            raise ValueError(
                f"QC threshold {metric}.variants: must be a list of {', '.join(VARIANTS)}, got {variants!r}"
            )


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
        broken_value = (
            of_variants[variants]
            & ~finite
            & (np.isinf(values) | (defined & (metric not in NAN_MEANS_UNDEFINED)))
        )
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
        lines.append(f"| `{metric.name}` | {metric.unit} | {metric.meaning} | {', '.join(metric.variants)} |")
    return "\n".join(lines) + "\n"


def metrics_doc() -> str:
    """``docs/qc-metrics.md``: the metrics table and the default thresholds as config YAML.

    Regenerate with ``python -c "from spineflow.qc.table import metrics_doc; print(metrics_doc(), end='')"
    > docs/qc-metrics.md`` (a test keeps the file in sync).
    """
    import yaml

    thresholds = yaml.safe_dump(
        {"qc": {"thresholds": default_thresholds()}}, sort_keys=False, default_flow_style=None
    )
    return (
        "# QC metrics\n\n"
        "One row per structure (`vertebra-L`, `disc-D`) and mesh variant (raw, smoothed, "
        "conventional) in `results/{subject}/qc/metrics.csv` and `reports/cohort_metrics.csv`, "
        "after the identifier columns `subject, structure, kind, label, variant` and followed by "
        "`flag` (ok / warn / fail) and `flag_reason`. Generated from `spineflow.qc.table.METRICS`.\n\n"
        + metrics_markdown()
        + "\n## Flags\n\n"
        "Each rule compares a metric (its absolute value with `abs: true`) with strict bounds "
        "`warn_above`, `fail_above`, `warn_below`, `fail_below`, on the listed `variants` (all "
        "when omitted). A non-finite value fails its rule (`metric=inf not finite`): +-inf "
        "always, NaN unless the metric is not defined for that row (the interface columns on "
        "discs without smoothed neighbours, the endplate/rest curvature columns, "
        "`flipped_faces`, or a variant the metric does not have). A row's flag is its "
        "worst broken bound; a structure's verdict in the report is its worst flag over its raw "
        "and smoothed rows. Defaults (`qc.thresholds` in `config/config.yaml`):\n\n"
        "```yaml\n" + thresholds + "```\n" + TRIANGLE_QUALITY_DOC
    )


def metrics_html() -> str:
    """The :data:`METRICS` table as an HTML ``<table>`` (for the report)."""
    rows = "".join(
        f"<tr><td><code>{html.escape(m.name)}</code></td><td>{html.escape(m.unit)}</td>"
        f"<td>{html.escape(m.meaning)}</td><td>{html.escape(', '.join(m.variants))}</td></tr>"
        for m in METRICS
    )
    return (
        "<table class=\"metrics\"><thead><tr><th>metric</th><th>unit</th><th>meaning</th>"
        f"<th>variants</th></tr></thead><tbody>{rows}</tbody></table>"
    )
