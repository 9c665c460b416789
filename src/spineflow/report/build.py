"""The cohort QC report: one self-contained HTML file and the cohort metrics CSV.

The HTML embeds its stylesheet, its JavaScript and its data; a Content-Security-Policy
``default-src 'none'`` (scripts and styles allowed by hash only) keeps it from loading
anything, so it opens offline and an injected ``<script>`` would not run even if escaping
failed. Every user-supplied string (subject ids, paths, errors) is HTML-escaped, and the
embedded JSON escapes ``<``, ``>`` and ``&`` so no string can close its ``<script>`` block.

Size: interactive 3D data is embedded for at most ``max_3d_subjects`` subjects (subjects
with the most failing, then warning, structures first; ties in cohort order), each structure
and variant decimated to about ``faces_per_structure`` triangles; tables are capped at
``max_table_rows`` rows (the CSV always has every row).
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from ..fe.stage import QUALITY_COLUMNS
from ..io import atomic
from ..qc import table as qc
from .plots import level_box_plot, level_name

KEY_PLOTS = (  # metric, kind, variants, title
    (
        "endplate_abs_h_mean",
        "vertebra",
        ("raw", "smoothed", "conventional"),
        "Vertebra endplate mean |H| (stair-step signal)",
    ),
    ("endplate_h_std", "vertebra", ("raw", "smoothed", "conventional"), "Vertebra endplate std of H"),
    (
        "rest_abs_h_mean",
        "vertebra",
        ("raw", "smoothed", "conventional"),
        "Vertebra mean |H| away from the endplates",
    ),
    ("volume_change_pct", "vertebra", ("smoothed", "conventional"), "Vertebra volume change vs raw"),
    ("max_distance_to_raw_mm", "vertebra", ("smoothed", "conventional"), "Vertebra max distance to raw"),
    ("min_angle_deg", "vertebra", ("raw", "smoothed", "conventional"), "Vertebra min triangle angle"),
    ("volume_change_pct", "disc", ("smoothed",), "Disc volume change vs raw"),
    ("interface_shared_fraction", "disc", ("smoothed",), "Disc interface shared fraction"),
    ("interface_max_gap_mm", "disc", ("smoothed",), "Disc interface max gap"),
    ("interface_penetrating_vertices", "disc", ("smoothed",), "Disc vertices inside a vertebra"),
)
TABLE_METRICS = (
    "volume_change_pct",
    "max_distance_to_raw_mm",
    "self_intersecting_faces",
    "flipped_faces",
    "boundary_edges",
    "min_angle_deg",
    "interface_max_gap_mm",
)
VERDICT_VARIANTS = ("raw", "smoothed")


@dataclass(frozen=True)
class SubjectQcFiles:
    """The QC outputs of one subject, all the report reads of it (any may be missing).

    ``status``: ``status.json`` (ok / failed, failing stage, error, notes); ``metrics``:
    ``qc/metrics.csv``; ``view``: ``qc/view.json``.
    """

    subject: str
    status: Path | None = None
    metrics: Path | None = None
    view: Path | None = None

    @classmethod
    def in_folder(cls, folder: str | os.PathLike, subject: str) -> SubjectQcFiles:
        """The files of a ``results/{subject}`` folder."""
        folder = Path(folder)
        return cls(
            subject, folder / "status.json", folder / "qc" / "metrics.csv", folder / "qc" / "view.json"
        )


@dataclass(eq=False)
class SubjectRecord:
    """What the report knows of one subject."""

    subject: str
    files: SubjectQcFiles
    status: str  # ok, failed, missing (no status and no QC outputs)
    stage: str = ""
    error: str = ""
    notes: list[str] = field(default_factory=list)
    metrics: pd.DataFrame | None = None
    view: dict | None = None
    verdicts: dict[str, int] = field(default_factory=lambda: {"ok": 0, "warn": 0, "fail": 0})
    structures: int = 0
    fe: dict | None = None  # FE model summary from the fe_* columns (None: no FE model)


@dataclass
class ReportSummary:
    """Numbers shown in the report's summary (returned for logging and tests)."""

    subjects: int
    subjects_ok: int
    subjects_failed: int
    subjects_missing: int
    structures: int
    rows: int
    verdicts: dict[str, int]
    flags_by_variant: dict[str, dict[str, int]]
    subjects_3d: list[str]
    html_bytes: int = 0


def esc(value: object) -> str:
    """HTML-escape any value (quotes too), for text and attribute values."""
    return html.escape("" if value is None else str(value), quote=True)


def json_for_script(data: object) -> str:
    """JSON text safe inside ``<script type="application/json">`` (no ``</``, ``<!--``)."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return (
        text.replace("<", "\\u003c")
        .replace(">", "\\u003e")
        .replace("&", "\\u0026")
        .replace("\u2028", "\\u2028")
        .replace("\u2029", "\\u2029")
    )


def _asset(name: str) -> str:
    return resources.files("spineflow.report").joinpath(name).read_text(encoding="utf-8")


def _csp_hash(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode("utf-8")).digest()).decode() + "'"


def read_status(path: Path | None) -> dict:
    """A subject's ``status.json`` ({} when missing or unreadable)."""
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _one_line(value: object, limit: int = 500) -> str:
    text = " ".join(str(value or "").split())
    return text if len(text) <= limit else text[: limit - 1] + "\u2026"


def find_subject_files(
    results_dir: str | os.PathLike, subjects: list[str] | None = None
) -> list[SubjectQcFiles]:
    """The QC outputs of every subject folder under ``results_dir`` plus any expected subject
    without one (for running the report by hand; the workflow passes its inputs instead).

    A folder counts when it holds ``status.json``, ``meshes/`` or ``qc/``; its subject id is
    ``status.json``'s ``subject`` when present, else the folder name. Order: ``subjects``
    first (in their order), then the others by id.
    """
    results_dir = Path(results_dir)
    found: dict[str, SubjectQcFiles] = {}
    folders = sorted(p for p in results_dir.iterdir() if p.is_dir()) if results_dir.is_dir() else []
    for folder in folders:
        if not any((folder / name).exists() for name in ("status.json", "meshes", "qc")):
            continue
        subject = str(read_status(folder / "status.json").get("subject") or folder.name)
        found[subject] = SubjectQcFiles.in_folder(folder, subject)
    for subject in subjects or []:
        if subject not in found:
            found[subject] = SubjectQcFiles.in_folder(results_dir / subject, subject)
    order = {s: i for i, s in enumerate(subjects or [])}
    return sorted(found.values(), key=lambda f: (order.get(f.subject, len(order)), f.subject))


def collect_subjects(
    inputs: Sequence[SubjectQcFiles], statuses: dict[str, dict] | None = None
) -> list[SubjectRecord]:
    """One record per subject of ``inputs`` (their ``status.json`` read) plus any subject only
    in ``statuses`` (subject -> status dict, overriding the files), in ``inputs`` order, then
    the others by id."""
    records: dict[str, SubjectRecord] = {}
    for files in inputs:
        status = read_status(files.status)
        records[files.subject] = SubjectRecord(
            files.subject,
            files,
            str(status.get("status") or ""),
            stage=str(status.get("stage") or ""),
            error=_one_line(status.get("error")),
            notes=[_one_line(n) for n in status.get("notes") or []],
        )
    for subject, status in (statuses or {}).items():
        record = records.setdefault(subject, SubjectRecord(subject, SubjectQcFiles(subject), ""))
        record.status = str(status.get("status") or record.status)
        record.stage = str(status.get("stage") or record.stage)
        record.error = _one_line(status.get("error") or record.error)
        record.notes = [_one_line(n) for n in status.get("notes") or record.notes]
    order = {files.subject: i for i, files in enumerate(inputs)}
    return sorted(records.values(), key=lambda r: (order.get(r.subject, len(order)), r.subject))


def load_metrics(record: SubjectRecord) -> None:
    """Fill ``record.metrics`` from ``qc/metrics.csv``, unflagged.

    Without a readable file the subject is ``missing`` (no status either) or ``failed``
    (its status says ok, but QC left no outputs).
    """
    frame = None
    path = record.files.metrics
    if path is not None and path.exists():
        try:
            frame = pd.read_csv(path)
        except (OSError, ValueError, pd.errors.EmptyDataError):
            frame = None
    if frame is not None:
        frame = frame.drop(columns=[c for c in ("flag", "flag_reason") if c in frame])
        frame["subject"] = record.subject
        record.metrics = frame
    if not record.status:
        record.status = "ok" if record.metrics is not None else "missing"
    elif record.status == "ok" and record.metrics is None:
        record.status, record.stage = "failed", "qc"
        record.error = _one_line(f"no QC outputs: {path} is missing or unreadable")


def load_view(record: SubjectRecord) -> None:
    """Fill ``record.view`` from ``qc/view.json``, its structure flags from ``record.metrics``
    (flagged with the report's thresholds) when present."""
    path = record.files.view
    if record.view is not None or path is None or not path.exists():
        return
    try:
        record.view = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        record.view = None
    if record.view is not None:
        record.view["subject"] = record.subject
        if record.metrics is not None:
            flags = qc.structure_flags(record.metrics)
            for structure in record.view.get("structures", []):
                structure["flag"] = flags.get(structure["name"], structure.get("flag", "ok"))


def _number(value: object) -> str:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return esc(value)
    if not math.isfinite(number):
        return ""
    return f"{number:.4g}"


def _card(ident: str, label: str, value: int, css: str = "") -> str:
    return f'<div class="card {css}"><span class="value" id="{ident}">{value}</span>{esc(label)}</div>'


def _summary_html(summary: ReportSummary) -> str:
    cards = [
        _card("summary-subjects", "subjects", summary.subjects),
        _card("summary-subjects-ok", "subjects ok", summary.subjects_ok),
        _card("summary-subjects-failed", "subjects failed", summary.subjects_failed, "fail"),
        _card("summary-subjects-missing", "subjects without results", summary.subjects_missing, "warn"),
        _card("summary-structures", "structures", summary.structures),
        _card("summary-rows", "metric rows", summary.rows),
        _card("summary-verdict-ok", "structures ok", summary.verdicts["ok"]),
        _card("summary-verdict-warn", "structures warn", summary.verdicts["warn"], "warn"),
        _card("summary-verdict-fail", "structures fail", summary.verdicts["fail"], "fail"),
    ]
    rows = "".join(
        f'<tr><td>{esc(variant)}</td>'
        + "".join(
            f'<td class="num {level}" id="flags-{esc(variant)}-{level}">{counts.get(level, 0)}</td>'
            for level in qc.FLAG_LEVELS
        )
        + "</tr>"
        for variant, counts in summary.flags_by_variant.items()
    )
    table = (
        "<table><thead><tr><th>variant</th><th>ok</th><th>warn</th><th>fail</th></tr></thead>"
        f"<tbody>{rows}</tbody></table>"
    )
    return (
        f'<div class="cards">{"".join(cards)}</div><p>A structure\'s verdict is its worst flag '
        f'over the {" and ".join(VERDICT_VARIANTS)} meshes. Rows per variant:</p>{table}'
    )


def _failed_html(records: list[SubjectRecord], max_rows: int) -> str:
    bad = [r for r in records if r.status != "ok"]
    if not bad:
        return "<p>No failed subjects.</p>"
    note = f"<p>Showing {max_rows} of {len(bad)} subjects.</p>" if len(bad) > max_rows else ""
    bad = bad[:max_rows]
    rows = "".join(
        f'<tr class="failed-subject"><td>{esc(r.subject)}</td><td class="{"fail" if r.status == "failed" else "warn"}">'
        f'{esc(r.status)}</td><td>{esc(r.stage)}</td><td class="error">{esc(r.error)}</td></tr>'
        for r in bad
    )
    return (
        note
        + '<div class="scroll"><table class="sortable" id="failed-subjects"><thead><tr><th>subject</th><th>status</th>'
        f'<th>stage</th><th>error</th></tr></thead><tbody>{rows}</tbody></table></div>'
    )


def _flagged_html(shown: pd.DataFrame, total: int) -> str:
    if total == 0:
        return "<p>No flagged structures.</p>"
    header = (
        "<tr><th>subject</th><th>structure</th><th>level</th><th>variant</th><th>flag</th>"
        "<th>reason</th>" + "".join(f"<th>{esc(m)}</th>" for m in TABLE_METRICS) + "</tr>"
    )
    body = []
    for row in shown.itertuples(index=False):
        values = row._asdict()
        cells = "".join(
            f'<td class="num" data-v="{_number(values.get(m))}">{_number(values.get(m))}</td>'
            for m in TABLE_METRICS
        )
        body.append(
            f'<tr><td>{esc(values["subject"])}</td><td>{esc(values["structure"])}</td>'
            f'<td>{esc(level_name(values["kind"], int(values["label"])))}</td><td>{esc(values["variant"])}</td>'
            f'<td class="{esc(values["flag"])}" data-v="{0 if values["flag"] == "fail" else 1}">'
            f'{esc(values["flag"])}</td><td>{esc(values["flag_reason"])}</td>{cells}</tr>'
        )
    note = (
        f"<p>Showing {len(shown)} of {total} flagged rows (fail first); the CSV has all.</p>"
        if len(shown) < total
        else f"<p>{total} flagged rows (click a header to sort).</p>"
    )
    return (
        note + '<div class="scroll"><table class="sortable" id="flagged"><thead>'
        f'{header}</thead><tbody>{"".join(body)}</tbody></table></div>'
    )


def _subjects_html(records: list[SubjectRecord], anchors: dict[str, str], max_rows: int) -> str:
    body = []
    for record in records[:max_rows]:
        verdicts, structures = record.verdicts, record.structures
        link = f'<a href="#{anchors[record.subject]}">3D</a>' if record.subject in anchors else ""
        body.append(
            f'<tr><td>{esc(record.subject)}</td><td class="{"ok" if record.status == "ok" else "fail"}">'
            f'{esc(record.status)}</td><td class="num" data-v="{structures}">{structures}</td>'
            f'<td class="num fail" data-v="{verdicts["fail"]}">{verdicts["fail"]}</td>'
            f'<td class="num warn" data-v="{verdicts["warn"]}">{verdicts["warn"]}</td>'
            f'<td>{esc("; ".join(record.notes))}</td><td>{link}</td></tr>'
        )
    note = f"<p>Showing {max_rows} of {len(records)} subjects.</p>" if len(records) > max_rows else ""
    return (
        note + '<div class="scroll"><table class="sortable" id="subjects"><thead><tr><th>subject</th>'
        "<th>status</th><th>structures</th><th>fail</th><th>warn</th><th>notes</th><th>view</th>"
        f'</tr></thead><tbody>{"".join(body)}</tbody></table></div>'
    )


def fe_summary(metrics: pd.DataFrame) -> dict | None:
    """One subject's FE model from the ``fe_*`` columns of its metrics (smoothed rows):
    tets, tet-weighted mean and longest edge (mm), smallest dihedral angle, tet-weighted %
    below 10 / 5 deg, inverted tets, worst contact shared fraction, size of all model files
    (stack and segments, MB), element type. None when the subject has no FE columns."""
    if "fe_tets" not in metrics.columns:
        return None
    rows = metrics[(metrics["variant"] == "smoothed") & metrics["fe_tets"].notna()]
    if rows.empty:
        return None
    tets = rows["fe_tets"].astype(float)
    total = float(tets.sum())
    shared = pd.to_numeric(rows.get("fe_shared_fraction"), errors="coerce")
    return {
        "tets": int(total),
        "min_dihedral_deg": float(rows["fe_min_dihedral_deg"].min()),
        "pct_below_10deg": float((rows["fe_pct_below_10deg"] * tets).sum() / total),
        "pct_below_5deg": float((rows["fe_pct_below_5deg"] * tets).sum() / total),
        "inverted": int(rows["fe_inverted"].sum()),
        "edge_mean_mm": _weighted(rows, "fe_edge_mean_mm", tets),
        "edge_max_mm": _largest(rows, "fe_edge_max_mm"),
        "files_mb": _largest(rows, "fe_files_mb"),
        "shared_fraction": float(shared.min()) if shared is not None and shared.notna().any() else None,
        "element": str(rows["fe_element_type"].iloc[0]),
    }


def _weighted(rows: pd.DataFrame, column: str, weights: pd.Series) -> float | None:
    """Mean of ``column`` weighted by ``weights`` (None when the column is missing)."""
    if column not in rows.columns:
        return None
    values = pd.to_numeric(rows[column], errors="coerce")
    return float((values * weights).sum() / weights.sum()) if values.notna().all() else None


def _largest(rows: pd.DataFrame, column: str) -> float | None:
    if column not in rows.columns:
        return None
    values = pd.to_numeric(rows[column], errors="coerce")
    return float(values.max()) if values.notna().any() else None


def _fe_html(records: list[SubjectRecord], max_rows: int) -> str:
    """Per-subject FE summary (:func:`fe_summary`); subjects without a model are left out
    (an FE stage failure is in the subject's notes)."""
    body = []
    for record in records[:max_rows]:
        fe = record.fe
        if not fe:
            continue

        def number(key: str, digits: int) -> str:
            return "-" if fe.get(key) is None else f"{fe[key]:.{digits}f}"

        cells = [
            f"{fe['tets']}",
            number("edge_mean_mm", 2),
            number("edge_max_mm", 2),
            f"{fe['min_dihedral_deg']:.2f}",
            f"{fe['pct_below_10deg']:.2f}",
            f"{fe['pct_below_5deg']:.2f}",
            f"{fe['inverted']}",
            "-" if fe["shared_fraction"] is None else f"{100 * fe['shared_fraction']:.3f}",
            number("files_mb", 1),
        ]
        body.append(
            f"<tr><td>{esc(record.subject)}</td><td>{esc(fe['element'])}</td>"
            + "".join(f'<td class="num" data-v="{c}">{c}</td>' for c in cells)
            + "</tr>"
        )
    if not body:
        return "<p>No FE models (the FE stage is off or built none).</p>"
    return (
        '<div class="scroll"><table class="sortable" id="fe-models"><thead><tr>'
        "<th>subject</th><th>elements</th><th>tets</th><th>edge mean (mm)</th>"
        "<th>edge max (mm)</th><th>min dihedral (deg)</th>"
        "<th>% tets &lt; 10 deg</th><th>% tets &lt; 5 deg</th><th>inverted</th>"
        "<th>contact area shared (%, worst pair)</th><th>model files (MB)</th>"
        f'</tr></thead><tbody>{"".join(body)}</tbody></table></div>'
    )


def _view_section(index: int, anchor: str, record: SubjectRecord) -> str:
    view = record.view or {}
    structures = view.get("structures", [])
    variants = [v for v in qc.VARIANTS if any(v in s["variants"] for s in structures)]

    def variant_select(panel: int, default: str) -> str:
        options = "".join(
            f'<option value="{v}"{" selected" if v == default else ""}>{v}</option>' for v in variants
        )
        return f'<select data-control="variant-{panel}">{options}</select>'

    left = "smoothed" if "smoothed" in variants else (variants[0] if variants else "raw")
    right = "conventional" if "conventional" in variants else ("raw" if "raw" in variants else left)
    structure_options = '<option value="all">all structures</option>' + "".join(
        f'<option value="{esc(s["name"])}">{esc(s["name"])} ({esc(s.get("flag", "ok"))})</option>'
        for s in structures
    )
    frame = record.metrics
    table = ""
    if frame is not None and not frame.empty:
        rows = frame[frame["variant"] == "smoothed"]
        columns = (
            "endplate_abs_h_mean",
            "rest_abs_h_mean",
            "volume_change_pct",
            "max_distance_to_raw_mm",
            "interface_shared_fraction",
            "interface_max_gap_mm",
        )
        body = "".join(
            f'<tr><td>{esc(r["structure"])}</td><td class="{esc(r["flag"])}">{esc(r["flag"])}</td>'
            + "".join(
                f'<td class="num" data-v="{_number(r.get(c))}">{_number(r.get(c))}</td>' for c in columns
            )
            + f'<td>{esc(r["flag_reason"])}</td></tr>'
            for _, r in rows.iterrows()
        )
        table = (
            '<details><summary>smoothed structures of this subject</summary><table class="sortable">'
            "<thead><tr><th>structure</th><th>flag</th>"
            + "".join(f"<th>{esc(c)}</th>" for c in columns)
            + f"<th>reason</th></tr></thead><tbody>{body}</tbody></table></details>"
        )
    return f"""
<section class="subject-view" id="{anchor}" data-view="{index}">
<h3>{esc(record.subject)}</h3>
<div class="controls">
<label>colour <select data-control="colour">
<option value="curvature">mean curvature H</option>
<option value="selection">endplate selection / disc interface</option>
<option value="flag">QC flag</option></select></label>
<label>|H| range <select data-control="hrange"><option value="0.1">0.1</option>
<option value="0.25">0.25</option><option value="0.5" selected>0.5</option>
<option value="1">1.0</option></select> 1/mm</label>
<label>show <select data-control="structure">{structure_options}</select></label>
<label><input type="checkbox" data-control="vertebrae" checked> vertebrae</label>
<label><input type="checkbox" data-control="discs" checked> discs</label>
<button type="button" data-yaw="-1.5708">lateral</button>
<button type="button" data-yaw="0">anterior</button>
</div>
<div class="legend"><span><span class="swatch sw-concave"></span>H &lt; 0 (concave)</span>
<span><span class="swatch sw-flat"></span>H = 0</span><span><span class="swatch sw-convex"></span>H &gt; 0 (convex)</span>
<span><span class="swatch sw-bone"></span>vertebra</span><span><span class="swatch sw-endplate"></span>endplate selection</span>
<span><span class="swatch sw-disc"></span>disc</span><span><span class="swatch sw-interface"></span>disc interface (shared with a vertebra)</span>
<span>drag: rotate, wheel: zoom, double-click: reset</span></div>
<div class="panels">
<div class="panel"><label>left {variant_select(0, left)}</label><canvas class="view3d" data-panel="0"></canvas></div>
<div class="panel"><label>right {variant_select(1, right)}</label><canvas class="view3d" data-panel="1"></canvas></div>
</div>
{table}
</section>"""


# the FE stage's per-structure numbers (fe_*), joined onto the smoothed rows by the QC stage
FE_COLUMNS = [name for name in QUALITY_COLUMNS if name.startswith("fe_")]
CSV_COLUMNS = list(qc.ID_COLUMNS) + list(qc.METRIC_NAMES) + FE_COLUMNS + ["flag", "flag_reason"]
_PLOT_COLUMNS = sorted({metric for metric, *_ in KEY_PLOTS})
_FLAGGED_COLUMNS = ["subject", "structure", "kind", "label", "variant", "flag", "flag_reason", *TABLE_METRICS]
_RANK = {level: i for i, level in enumerate(qc.FLAG_LEVELS)}
_VARIANT_INDEX = {variant: i for i, variant in enumerate(qc.VARIANTS)}


class CohortRows:
    """One pass over the subjects' flagged QC rows: streams the cohort CSV, keeps only what
    the page needs (counts, compact plot columns, the first flagged rows).

    Memory stays near 50 bytes per row (float32 plot metrics, categorical ids) instead of the
    whole table, so a cohort of 30,000 subjects x 120 rows fits a small report job.
    """

    def __init__(self, handle, max_flagged: int) -> None:
        self.handle = handle
        self.max_flagged = max_flagged
        handle.write(",".join(CSV_COLUMNS) + "\n")
        self.rows = 0
        self.structures = 0
        self.verdicts = {level: 0 for level in qc.FLAG_LEVELS}
        self.by_variant = {v: {level: 0 for level in qc.FLAG_LEVELS} for v in qc.VARIANTS}
        self.flagged = {"fail": [], "warn": []}
        self.flagged_kept = {"fail": 0, "warn": 0}
        self.flagged_total = 0
        self._plots: list[tuple[np.ndarray, ...]] = []

    def add(self, frame: pd.DataFrame) -> dict[str, int]:
        """Add one subject's flagged rows; returns its structure verdict counts."""
        if list(frame.columns) != CSV_COLUMNS:
            frame = frame.reindex(columns=CSV_COLUMNS)
        frame.to_csv(self.handle, header=False, index=False)
        self.rows += len(frame)
        rank = frame["flag"].map(_RANK).to_numpy()
        variant = frame["variant"].to_numpy()
        codes, names = pd.factorize(frame["structure"])
        worst = np.full(len(names), -1)
        chosen = np.isin(variant, VERDICT_VARIANTS)
        np.maximum.at(worst, codes[chosen], rank[chosen])
        counts = np.bincount(worst[worst >= 0], minlength=3)
        verdicts = {level: int(counts[i]) for i, level in enumerate(qc.FLAG_LEVELS)}
        for level, count in verdicts.items():
            self.verdicts[level] += count
        self.structures += len(names)
        for name in np.unique(variant):
            per = np.bincount(rank[variant == name], minlength=3)
            counts_of = self.by_variant.setdefault(str(name), {lv: 0 for lv in qc.FLAG_LEVELS})
            for i, level in enumerate(qc.FLAG_LEVELS):
                counts_of[level] += int(per[i])
        n = len(frame)
        self._plots.append(
            (
                (frame["kind"].to_numpy() == "disc").astype(np.int8),
                frame["label"].to_numpy(dtype=np.int16),
                np.array([_VARIANT_INDEX.get(v, -1) for v in variant], dtype=np.int8),
                np.column_stack(
                    [
                        frame[c].to_numpy(dtype=np.float32, na_value=np.nan)
                        if c in frame
                        else np.full(n, np.nan, np.float32)
                        for c in _PLOT_COLUMNS
                    ]
                ),
            )
        )
        for level in ("fail", "warn"):
            rows = frame[frame["flag"] == level]
            self.flagged_total += len(rows)
            room = self.max_flagged - self.flagged_kept[level]
            if room > 0 and len(rows):
                self.flagged[level].append(rows.reindex(columns=_FLAGGED_COLUMNS).head(room))
                self.flagged_kept[level] += min(room, len(rows))
        return verdicts

    def plot_frame(self) -> pd.DataFrame:
        """Compact rows (kind, label, variant, plotted metrics) of the whole cohort."""
        if not self._plots:
            return pd.DataFrame(columns=["kind", "label", "variant", *_PLOT_COLUMNS])
        kind, label, variant, values = (np.concatenate(parts) for parts in zip(*self._plots))
        frame = pd.DataFrame(values, columns=_PLOT_COLUMNS)
        frame.insert(0, "kind", np.array(["vertebra", "disc"])[kind])
        frame.insert(1, "label", label)
        frame.insert(2, "variant", np.array([*qc.VARIANTS, ""])[variant])
        return frame

    def flagged_frame(self) -> pd.DataFrame:
        """The first flagged rows, failing before warning, in cohort order."""
        parts = self.flagged["fail"] + self.flagged["warn"]
        if not parts:
            return pd.DataFrame(columns=_FLAGGED_COLUMNS)
        return pd.concat(parts, ignore_index=True).head(self.max_flagged)


def build_cohort_report(
    inputs: Sequence[SubjectQcFiles],
    output_html: str | os.PathLike,
    output_csv: str | os.PathLike,
    *,
    source: str = "",
    statuses: dict[str, dict] | None = None,
    thresholds: dict[str, dict] | None = None,
    max_3d_subjects: int | None = None,
    faces_per_structure: int | None = None,
    max_table_rows: int = 5000,
    title: str = "spineflow cohort QC",
    notes: list[str] | None = None,
) -> ReportSummary:
    """Write the cohort HTML report and the cohort metrics CSV; never fails on a bad subject.

    Parameters
    ----------
    inputs : every subject's QC outputs, in cohort order (the workflow's declared inputs, or
        :func:`find_subject_files` of a results folder). Only these files are read: a subject
        without ``qc/metrics.csv`` is listed as missing (no status) or failed.
    output_html, output_csv : files written (atomically).
    source : where the results are, shown under the title (e.g. the results folder).
    statuses : subject -> ``{"status", "stage", "error", "notes"}`` overriding ``status.json``
        (subjects not in ``inputs`` are added, e.g. rejected sample-sheet rows).
    thresholds : flag rules (default: the repository config's `qc.thresholds`); flags are
        recomputed here, so changing thresholds needs no QC rerun.
    max_3d_subjects : subjects with an embedded 3D view (worst first; see the module docstring;
        default: the repository config's `qc.report_3d_subjects`).
    faces_per_structure : decimation target named in the 3D note when no view records its own.
    max_table_rows : cap of the flagged-rows and subjects tables.
    title : page title. notes : extra lines shown under the title (e.g. the label scheme).

    Returns
    -------
    ReportSummary with the numbers shown in the summary.
    """
    thresholds = qc.default_thresholds() if thresholds is None else thresholds
    qc.check_thresholds(thresholds)
    if max_3d_subjects is None:
        from ..config import default_config

        max_3d_subjects = default_config()["qc"]["report_3d_subjects"]
    if faces_per_structure is None:
        from ..config import default_config

        faces_per_structure = int(default_config()["qc"]["view_faces_per_structure"])
    records = collect_subjects(inputs, statuses)
    cohort = write_cohort_csv(records, Path(output_csv), thresholds, max_table_rows)
    chosen = choose_3d_subjects(records, max_3d_subjects)
    shown = view_sections(records, chosen, thresholds)
    summary = summarise(records, cohort, chosen, shown)
    page = render_page(
        title,
        source,
        notes,
        summary,
        records,
        cohort,
        shown,
        thresholds,
        max_3d_subjects,
        faces_per_structure,
        max_table_rows,
    )
    atomic.write_text(output_html, page)
    summary.html_bytes = len(page.encode("utf-8"))
    return summary


def _add_subject_rows(cohort: CohortRows, record: SubjectRecord, thresholds: dict) -> None:
    """Read one subject's QC rows, flag them and add them to ``cohort``; a subject whose rows
    cannot be read or flagged is listed as failed at the qc stage."""
    try:
        load_metrics(record)
        if record.metrics is not None and not record.metrics.empty:
            flagged = qc.flag_rows(record.metrics, thresholds)
            record.verdicts = cohort.add(flagged)
            record.structures = int(flagged["structure"].nunique())
            record.fe = fe_summary(record.metrics)
        record.metrics = None  # re-read for the few 3D subjects only (memory)
    except Exception as error:  # one broken subject must not block the report
        record.metrics = None
        record.status = "failed"
        record.stage = record.stage or "qc"
        record.error = _one_line(f"{type(error).__name__}: {error}")


def write_cohort_csv(
    records: list[SubjectRecord], output_csv: Path, thresholds: dict, max_table_rows: int
) -> CohortRows:
    """Stream every subject's flagged rows into the cohort CSV (written atomically); returns
    what the page needs of them (counts, plot columns, the first flagged rows)."""
    with atomic.atomic_file(output_csv) as temporary_csv:
        with open(temporary_csv, "w", encoding="utf-8", newline="") as handle:
            cohort = CohortRows(handle, max_table_rows)
            for record in records:
                _add_subject_rows(cohort, record, thresholds)
    return cohort


def choose_3d_subjects(records: list[SubjectRecord], max_3d_subjects: int) -> list[SubjectRecord]:
    """The subjects with QC rows that get a 3D view: most failing, then warning, structures
    first (ties in cohort order), at most ``max_3d_subjects``."""
    candidates = [r for r in records if r.structures > 0]
    chosen = sorted(candidates, key=lambda r: (-r.verdicts["fail"], -r.verdicts["warn"]))
    return chosen[: max(0, max_3d_subjects)]


@dataclass
class ViewSections:
    """The 3D views of the page: their data (embedded JSON), HTML sections and anchors."""

    views: list[dict] = field(default_factory=list)
    sections: list[str] = field(default_factory=list)
    anchors: dict[str, str] = field(default_factory=dict)  # subject -> section id


def view_sections(
    records: list[SubjectRecord], chosen: list[SubjectRecord], thresholds: dict
) -> ViewSections:
    """Load the chosen subjects' ``qc/view.json`` (flags recomputed) and their sections; a
    subject whose view cannot be read gets a note instead."""
    shown = ViewSections()
    for record in chosen:
        try:
            load_metrics(record)
            if record.metrics is not None:
                record.metrics = qc.flag_rows(record.metrics, thresholds)
        except Exception:
            record.metrics = None
    for record in chosen:
        try:
            load_view(record)
        except Exception as error:
            record.notes.append(_one_line(f"3D view failed: {type(error).__name__}: {error}"))
            continue
        if not record.view or not record.view.get("structures"):
            continue
        anchor = f"subject-{records.index(record)}"
        shown.anchors[record.subject] = anchor
        shown.sections.append(_view_section(len(shown.views), anchor, record))
        shown.views.append(record.view)
        record.view = None
    return shown


def summarise(
    records: list[SubjectRecord], cohort: CohortRows, chosen: list[SubjectRecord], shown: ViewSections
) -> ReportSummary:
    """The numbers of the page's summary."""
    return ReportSummary(
        subjects=len(records),
        subjects_ok=sum(r.status == "ok" for r in records),
        subjects_failed=sum(r.status == "failed" for r in records),
        subjects_missing=sum(r.status not in ("ok", "failed") for r in records),
        structures=cohort.structures,
        rows=cohort.rows,
        verdicts=cohort.verdicts,
        flags_by_variant=cohort.by_variant,
        subjects_3d=[r.subject for r in chosen if r.subject in shown.anchors],
    )


def _plots_html(cohort: CohortRows) -> str:
    plot_rows = cohort.plot_frame()
    if not len(plot_rows):
        return ""
    return "".join(
        level_box_plot(
            plot_rows, metric, kind, variants, title, next(m.unit for m in qc.METRICS if m.name == metric)
        )
        for metric, kind, variants, title in KEY_PLOTS
    )


def _three_d_note(shown: ViewSections, subjects: int, max_3d_subjects: int, faces_per_structure: int) -> str:
    targets = sorted({int(v.get("faces_per_structure", faces_per_structure)) for v in shown.views})
    return (
        f"3D views for {len(shown.views)} of {subjects} subjects (at most {max_3d_subjects}, "
        "the subjects with the most failing then warning structures first), meshes "
        "decimated by vertex clustering to about "
        f"{' / '.join(map(str, targets or [faces_per_structure]))} triangles; mean "
        "curvature is computed on the full meshes (quadric fitting) and averaged per cluster."
    )


def render_page(
    title: str,
    source: str,
    notes: list[str] | None,
    summary: ReportSummary,
    records: list[SubjectRecord],
    cohort: CohortRows,
    shown: ViewSections,
    thresholds: dict,
    max_3d_subjects: int,
    faces_per_structure: int,
    max_table_rows: int,
) -> str:
    """The whole HTML page (stylesheet, script and data embedded)."""
    plots = _plots_html(cohort)
    script = _asset("viewer.js")
    style = _asset("report.css")
    csp = (
        f"default-src 'none'; script-src {_csp_hash(script)}; style-src {_csp_hash(style)}; "
        "img-src data:; base-uri 'none'; form-action 'none'"
    )
    generated = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    threshold_rows = "".join(
        f"<tr><td><code>{esc(k)}</code></td><td><code>{esc(json.dumps(v))}</code></td></tr>"
        for k, v in thresholds.items()
    )
    note_lines = "".join(f"<p class=\"meta\">{esc(n)}</p>" for n in notes or [])
    three_d_note = _three_d_note(shown, len(records), max_3d_subjects, faces_per_structure)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{esc(csp)}">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{esc(title)}</title>
<style>{style}</style></head>
<body>
<h1>{esc(title)}</h1>
<p class="meta">Generated {esc(generated)} from <code>{esc(source)}</code>.</p>{note_lines}
<h2 id="summary">Cohort summary</h2>
{_summary_html(summary)}
<h2 id="failed">Failed and missing subjects</h2>
{_failed_html(records, max_table_rows)}
<h2 id="distributions">Metrics per vertebral level</h2>
<p>Box: quartiles and median; whiskers: min and max over the cohort. Hover a box for its numbers.</p>
<div class="plots">{plots or "<p>No metrics.</p>"}</div>
<h2 id="flagged-structures">Flagged structures</h2>
{_flagged_html(cohort.flagged_frame(), cohort.flagged_total)}
<h2 id="subjects-list">Subjects</h2>
{_subjects_html(records, shown.anchors, max_table_rows)}
<h2 id="fe-models-summary">FE models</h2>
<p>One conforming tetrahedral model per subject (<code>fe/mesh.inp</code>, <code>model.inp</code>,
<code>mesh.vtu</code>) and one per motion segment (<code>fe/segment-&lt;upper&gt;-&lt;lower&gt;/</code>),
surfaces remeshed to <code>fe.element_size_mm</code>; edge lengths are those of the tets (corner to
corner); per-structure numbers are the <code>fe_*</code> columns of metrics.csv.</p>
{_fe_html(records, max_table_rows)}
<h2 id="views">3D views</h2>
<p>{esc(three_d_note)} Left and right panels share the camera: selective smoothing (smoothed)
beside the conventional HC Laplace baseline, or raw beside smoothed to see the stair-steps go.</p>
{"".join(shown.sections) or "<p>No meshes to show.</p>"}
<h2 id="metrics-reference">Metrics reference</h2>
{qc.metrics_html()}
<h3>Flag thresholds</h3>
<table><thead><tr><th>metric</th><th>rule</th></tr></thead><tbody>{threshold_rows}</tbody></table>
<script type="application/json" id="spineflow-data">{json_for_script({"views": shown.views})}</script>
<script>{script}</script>
</body></html>
"""
