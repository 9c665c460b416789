"""The per-subject stages the workflow runs, as plain functions over paths and config.

Stages: :func:`mesh_subject` (label map -> raw meshes), then the smoothing stage and
QC stage. Each writes one output folder atomically with a ``manifest.json`` (see
:mod:`spineflow.stage`). Nothing here knows about Snakemake. Each stage imports the
modules only it needs (open3d, pymeshlab, pandas: about 1.3 s of CPU per process), so
the mesh job of a cohort does not pay for them.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
from pathlib import Path

import numpy as np

from .io.labels import (
    SubjectInputError,
    disc_neighbours,
    load_label_map,
    parse_structure_name,
    vertebra_above,
)
from .levels import contact_threshold_mm
from .io.plausibility import check_plausibility, plausibility_problem
from .io.ply import SurfaceMesh, read_ply, write_ply
from .stage import MANIFEST, atomic_folder, read_manifest, recorded_failure, run_isolated, write_json

log = logging.getLogger("spineflow")


def mesh_subject(
    subject: str,
    segmentation: str | os.PathLike,
    output_folder: str | os.PathLike,
    scheme: str = "spineps",
    discs: str | os.PathLike | None = None,
    config: dict | None = None,
    first_level: int | str | None = None,
    label: int | None = None,
) -> dict:
    """Read one subject's label map and write one raw surface per structure.

    Before meshing, :func:`spineflow.io.plausibility.check_plausibility` looks for labels that
    contradict a labelled spine; with config ``plausibility: fail`` (default) any finding
    fails the subject with a one-line reason, with ``warn`` it becomes a note.
    ``first_level`` and ``label`` are the sample sheet's columns for scheme ``binary``.
    ``config`` is the workflow config (:func:`spineflow.config.workflow_config`; its
    ``endplates``, ``plausibility`` and ``meshing`` keys), None the repository's
    ``config/config.yaml``.

    Writes ``output_folder/{vertebra-L,disc-D}.ply`` (binary PLY, float64 world mm,
    vertex properties ``outside_label`` and ``edge_axis``) and ``manifest.json`` with the
    label-map affine (voxel -> world mm), spacing, scheme notes and per-structure
    fragment records. Bad input gives ``status: failed`` with a one-line reason.
    Returns the manifest.
    """
    from .meshing.surfaces import MeshingParams, structure_surfaces  # scikit-image: mesh only

    if config is None:
        from .config import default_config

        config = default_config()
    manifest: dict = {
        "subject": subject,
        "stage": "mesh",
        "status": "ok",
        "segmentation": str(segmentation),
        "scheme": scheme,
        "discs_file": None if discs is None else str(discs),
        "structures": {},
    }
    with atomic_folder(output_folder) as folder:
        with recorded_failure(manifest, subject, "mesh"):
            label_map = load_label_map(
                segmentation,
                scheme,
                discs,
                config["endplates"],
                subject,
                first_level=first_level,
                foreground_label=label,
            )
            problems = check_plausibility(label_map)
            manifest["plausibility"] = problems
            if problems and config["plausibility"] == "fail":
                raise SubjectInputError(subject, segmentation, plausibility_problem(problems))
            label_map.notes += [f"plausibility warning: {problem}" for problem in problems]
            meshes, records = structure_surfaces(label_map, MeshingParams.from_config(config))
            if not meshes:
                reasons = "; ".join(f"{name}: {' '.join(r.notes)}" for name, r in records.items())
                raise SubjectInputError(
                    subject, segmentation, f"no structure large enough to mesh ({reasons})"
                )
            manifest.update(
                affine=label_map.affine,
                spacing_mm=label_map.spacing_mm,
                shape=list(label_map.labels.shape),
                notes=label_map.notes,
            )
            for name, mesh in meshes.items():
                write_ply(folder / f"{name}.ply", mesh)
            manifest["structures"] = {
                name: {
                    **dataclasses.asdict(record),
                    "meshed": name in meshes,
                    "vertices": len(meshes[name].vertices) if name in meshes else 0,
                    "faces": len(meshes[name].faces) if name in meshes else 0,
                }
                for name, record in records.items()
            }
            log.info("subject %s: %d structures meshed", subject, len(meshes))
        write_json(folder / MANIFEST, manifest)
    return manifest


def affine_from_manifest(manifest: dict) -> np.ndarray:
    """The (4, 4) voxel -> world mm affine a mesh manifest recorded."""
    return np.asarray(manifest["affine"], dtype=np.float64)


def mesh_paths(folder: str | os.PathLike) -> dict[str, Path]:
    """``{structure name: PLY path}`` of a stage output folder, vertebrae then discs."""
    folder = Path(folder)
    paths = {path.stem: path for path in folder.glob("*.ply")}

    def order(name: str) -> tuple[int, int]:
        kind, _, number = name.partition("-")
        return (0 if kind == "vertebra" else 1, int(number))

    return {name: paths[name] for name in sorted(paths, key=order)}


def read_meshes(folder: str | os.PathLike) -> dict[str, SurfaceMesh]:
    """Every structure mesh of a stage output folder, ``{name: mesh}``."""
    return {name: read_ply(path) for name, path in mesh_paths(folder).items()}


def _upstream_failed(manifest: dict, upstream: dict, stage: str) -> bool:
    if upstream.get("status") == "ok":
        return False
    manifest["status"] = "skipped"
    manifest["error"] = upstream.get("error", f"an earlier stage before {stage} failed")
    manifest["failure_class"] = upstream.get("failure_class", "internal")
    return True


def _disc_above(vertebra: int, present: set[int]) -> int | None:
    above = vertebra_above(vertebra, present)
    return None if above is None else 100 + above


def smooth_subject(
    subject: str,
    raw_folder: str | os.PathLike,
    smoothed_folder: str | os.PathLike,
    conventional_folder: str | os.PathLike,
    interfaces_folder: str | os.PathLike,
    config: dict | None = None,
) -> dict:
    """Selective vertebra smoothing, conventional baseline, then disc smoothing and snapping.

    Reads the raw meshes of :func:`mesh_subject`; writes ``smoothed_folder/{name}.ply``
    (vertebrae with vertex property ``endplate``, discs with ``interface`` and
    ``interface_vertebra``), ``conventional_folder/vertebra-{L}.ply`` (HC Laplace x10) and
    ``interfaces_folder/disc-{D}_vertebra-{L}.csv`` (shared nodes, see
    :func:`spineflow.discs.conforming.write_interface`). Each folder gets a manifest; the smoothed
    one records per-structure parameters and what happened. Returns that manifest.
    """
    config = config or {}
    raw_manifest = read_manifest(raw_folder)
    manifest: dict = {"subject": subject, "stage": "smooth", "status": "ok", "structures": {}}
    with (
        atomic_folder(smoothed_folder) as smoothed_out,
        atomic_folder(conventional_folder) as conventional_out,
        atomic_folder(interfaces_folder) as interfaces_out,
    ):
        if not _upstream_failed(manifest, raw_manifest, "smooth"):
            with recorded_failure(manifest, subject, "smooth"):
                _smooth_structures(
                    read_meshes(raw_folder),
                    affine_from_manifest(raw_manifest),
                    config,
                    manifest,
                    smoothed_out,
                    conventional_out,
                    interfaces_out,
                )
        for folder in (smoothed_out, conventional_out, interfaces_out):
            write_json(
                folder / MANIFEST,
                manifest
                if folder is smoothed_out
                else {"subject": subject, "stage": "smooth", "status": manifest["status"]},
            )
    return manifest


def _smooth_structures(
    raw: dict[str, SurfaceMesh],
    affine: np.ndarray,
    config: dict,
    manifest: dict,
    smoothed_out: Path,
    conventional_out: Path,
    interfaces_out: Path,
) -> None:
    from .discs.conforming import DiscParams, smooth_disc, write_interface
    from .geometry.distance import SurfaceIndex
    from .smoothing.params import resolve_vertebra_params
    from .smoothing.vertebra import conventional_vertebra, smooth_vertebra

    if not config:
        from .config import default_config

        config = default_config()
    disc_params = DiscParams.from_config(config)
    disc_indexes = {name: SurfaceIndex(mesh) for name, mesh in raw.items() if name.startswith("disc-")}
    present = {parse_structure_name(name)[1] for name in raw if name.startswith("vertebra-")}
    smoothed: dict[int, tuple[SurfaceMesh, SurfaceMesh]] = {}
    for name, mesh in raw.items():
        kind, label = parse_structure_name(name)
        if kind != "vertebra":
            continue
        neighbours = [f"disc-{d}" for d in (_disc_above(label, present), 100 + label) if d is not None]
        adjacent = [disc_indexes[n] for n in neighbours if n in disc_indexes]
        params = resolve_vertebra_params(config, label)
        result, record = smooth_vertebra(mesh, label, adjacent, params, affine)
        conventional = resolve_vertebra_params(config, label, "conventional")
        record["adjacent_disc_names"] = [n for n in neighbours if n in disc_indexes]
        write_ply(smoothed_out / f"{name}.ply", result)
        write_ply(conventional_out / f"{name}.ply", conventional_vertebra(mesh, conventional.hc_iterations))
        smoothed[label] = (mesh, result)
        manifest["structures"][name] = record
    indexes = {label: SurfaceIndex(result) for label, (_, result) in smoothed.items()}
    for name, mesh in raw.items():
        kind, label = parse_structure_name(name)
        if kind != "disc":
            continue
        neighbours = {v: smoothed[v] for v in disc_neighbours(label, present) if v in smoothed}
        result, records, info = smooth_disc(mesh, label, neighbours, disc_params, affine, indexes)
        write_ply(smoothed_out / f"{name}.ply", result)
        for record in records:
            write_interface(interfaces_out / f"{name}_vertebra-{record.vertebra_label}.csv", record)
        manifest["structures"][name] = info.as_dict()


def qc_subject(
    subject: str,
    raw_folder: str | os.PathLike,
    smoothed_folder: str | os.PathLike,
    conventional_folder: str | os.PathLike,
    qc_folder: str | os.PathLike,
    status_path: str | os.PathLike,
    config: dict | None = None,
    fe_folder: str | os.PathLike | None = None,
) -> dict:
    """QC metrics and viewer data of one subject, then its overall ``status.json``.

    Reads the mesh and smoothing stage folders (their manifests and ``{structure}.ply``);
    writes ``qc_folder/metrics.csv`` (one row per structure and variant, flagged with the
    config's ``qc.thresholds``), ``qc_folder/view.json`` (decimated meshes for the report),
    ``qc_folder/manifest.json`` and ``status_path``: ``{subject, status, stage, error,
    failure_class, notes}`` where ``stage`` is the first stage that failed and
    ``failure_class`` is ``input`` or ``internal`` for a recorded failure (None when ok; see
    :mod:`spineflow.stage`). A failed subject gets well-formed empty ``metrics.csv`` /
    ``view.json``. With ``fe_folder`` (the FE stage's output), its per-structure FE QC is
    joined onto the smoothed rows (``fe_*`` columns). Returns the status.
    """
    from .qc.subject import write_empty_qc, write_subject_qc

    if not config:
        from .config import default_config

        config = default_config()
    stages = {"mesh": read_manifest(raw_folder), "smooth": read_manifest(smoothed_folder)}
    status: dict = {
        "subject": subject,
        "status": "ok",
        "stage": None,
        "error": None,
        "failure_class": None,
        "notes": list(stages["mesh"].get("notes", [])),
    }
    for stage, manifest in stages.items():
        if manifest.get("status") != "ok":
            status.update(
                status="failed",
                stage=manifest.get("stage", stage),
                error=manifest.get("error"),
                failure_class=manifest.get("failure_class", "internal"),
            )
            break
    if status["status"] == "ok":
        status["notes"] += _structure_notes(stages)
    qc_config = config["qc"]
    manifest: dict = {"subject": subject, "stage": "qc", "status": status["status"]}
    mesh_folders = {"raw": raw_folder, "smoothed": smoothed_folder, "conventional": conventional_folder}
    with atomic_folder(qc_folder) as folder:
        if status["status"] == "ok":
            with recorded_failure(manifest, subject, "qc"):
                write_subject_qc(
                    mesh_folders,
                    folder / "metrics.csv",
                    folder / "view.json",
                    subject,
                    thresholds=qc_config["thresholds"],
                    faces_per_structure=qc_config["view_faces_per_structure"],
                    contact_threshold=functools.partial(contact_threshold_mm, config["contact_threshold_mm"]),
                )
            if manifest["status"] == "ok":
                if fe_folder is not None:
                    status["notes"] += _add_fe_columns(Path(fe_folder), folder / "metrics.csv")
            if manifest["status"] != "ok":
                status.update(
                    status="failed",
                    stage="qc",
                    error=manifest["error"],
                    failure_class=manifest.get("failure_class"),
                )
        if not (folder / "metrics.csv").exists():
            write_empty_qc(folder / "metrics.csv", folder / "view.json", subject)
        write_json(folder / MANIFEST, manifest)
    write_json(status_path, status)
    return status


def _add_fe_columns(fe_folder: Path, metrics_csv: Path) -> list[str]:
    """Join the FE stage's per-structure quality (``fe/quality.csv``) onto the ``smoothed``
    rows of ``metrics_csv`` (columns ``fe_*``); returns notes on the FE stage's outcome.
    Nothing happens when the FE stage is off (no ``fe`` folder)."""
    if not fe_folder.is_dir():
        return []
    import pandas as pd

    from .fe.stage import read_quality_csv
    from .qc.metrics import write_csv_atomic

    fe_manifest = read_manifest(fe_folder)
    if fe_manifest.get("status") != "ok":
        return [f"FE model not built: {fe_manifest.get('error')}"]
    rows = [row for row in read_quality_csv(fe_folder / "quality.csv") if row["structure"] != "all"]
    if not rows:
        return []
    metrics = pd.read_csv(metrics_csv, float_precision="round_trip")  # values unchanged
    fe = pd.DataFrame(rows).drop(columns=["subject"]).assign(variant="smoothed")
    merged = metrics.merge(fe, on=["structure", "variant"], how="left")
    write_csv_atomic(merged, metrics_csv)
    return []


def run_qc_stage(
    subject: str,
    raw_folder: str | os.PathLike,
    smoothed_folder: str | os.PathLike,
    conventional_folder: str | os.PathLike,
    qc_folder: str | os.PathLike,
    status_path: str | os.PathLike,
    config: dict | None = None,
    fe_folder: str | os.PathLike | None = None,
) -> int:
    """:func:`qc_subject` in a child process (:func:`spineflow.stage.run_isolated`).

    When the child crashes (native abort, out of memory) the subject is recorded as failed
    and still gets well-formed empty ``metrics.csv`` / ``view.json``, so every output the
    workflow declares exists and the report goes on. Returns the child's exit code.
    """
    from .qc.subject import write_empty_qc

    code = run_isolated(
        qc_subject,
        subject,
        raw_folder,
        smoothed_folder,
        conventional_folder,
        qc_folder,
        status_path,
        config,
        fe_folder,
        subject=subject,
        stage="qc",
        folders=[qc_folder],
        status_files=[status_path],
    )
    if code != 0:
        qc_folder = Path(qc_folder)
        write_empty_qc(qc_folder / "metrics.csv", qc_folder / "view.json", subject)
    return code


def _structure_notes(stages: dict[str, dict]) -> list[str]:
    """Human-readable notes on what meshing and smoothing recorded per structure."""
    notes = []
    for name, record in stages["mesh"].get("structures", {}).items():
        for note in record.get("notes", []):
            notes.append(f"{name}: {note}")
        if record.get("touches_field_of_view"):
            notes.append(f"{name}: touches the field of view (closed by padding)")
    for name, record in stages["smooth"].get("structures", {}).items():
        if record.get("note"):
            notes.append(f"{name}: {record['note']}")
        for note in record.get("notes", []):
            notes.append(f"{name}: {note}")
    return notes


def cohort_report(
    subjects: list[str],
    status_paths: list[str | os.PathLike],
    metrics_paths: list[str | os.PathLike],
    view_paths: list[str | os.PathLike],
    html_path: str | os.PathLike,
    csv_path: str | os.PathLike,
    rejected: list[dict] | None = None,
    config: dict | None = None,
    source: str | os.PathLike = "results",
):
    """Build the cohort report over ``subjects``; rejected sheet rows are listed as failed.

    ``status_paths``, ``metrics_paths``, ``view_paths``: each subject's ``status.json``,
    ``qc/metrics.csv`` and ``qc/view.json`` (same order as ``subjects``), the only files read.
    ``rejected`` rows are ``{subject, row, reason, stage}`` (``stage``: ``sample sheet``,
    the default, or ``output folder``); their ids are never used as paths, and rows sharing
    an id are listed one by one. ``source`` (the results folder) is only shown on the page.
    ``config``: the workflow config (its ``qc.thresholds`` and ``qc.report_3d_subjects``),
    None the repository's ``config/config.yaml``.
    The report computes nothing from meshes, so a subject whose QC crashed is listed as
    failed instead of crashing the report too.
    """
    from .report import SubjectQcFiles, build_cohort_report

    if config is None:
        from .config import default_config

        config = default_config()
    if not len(subjects) == len(status_paths) == len(metrics_paths) == len(view_paths):
        raise ValueError("cohort_report: one status, metrics and view file per subject")
    inputs = [
        SubjectQcFiles(subject, Path(status), Path(metrics), Path(view))
        for subject, status, metrics, view in zip(subjects, status_paths, metrics_paths, view_paths)
    ]
    rejected = list(rejected or [])
    counts: dict[str, int] = {}
    for row in rejected:
        counts[row["subject"]] = counts.get(row["subject"], 0) + 1
    statuses = {}
    for row in rejected:
        stage = row.get("stage", "sample sheet")
        # rows sharing an id are each listed: keyed by id and row, never merged
        key = (
            row["subject"]
            if counts[row["subject"]] == 1
            else f"{row['subject']} (sample sheet row {row['row']})"
        )
        error = (
            f"sample sheet row {row['row']}: {row['reason']}"
            if stage == "sample sheet"
            else f"subject {row['subject']}: {row['reason']}"
        )
        statuses[key] = {"status": "failed", "stage": stage, "error": error, "failure_class": "input"}
    qc_config = config["qc"]
    return build_cohort_report(
        inputs,
        html_path,
        csv_path,
        source=str(Path(source)),
        statuses=statuses,
        thresholds=qc_config["thresholds"],
        max_3d_subjects=qc_config["report_3d_subjects"],
    )
