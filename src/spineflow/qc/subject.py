"""The QC stage of one subject: flagged metrics and the report's viewer data, in one pass.

Reads the subject's mesh variants (one folder of ``{structure}.ply`` per variant: the stage
outputs ``meshes/raw``, ``meshes/smoothed``, ``meshes/conventional``), computes every QC row
(:mod:`spineflow.qc.metrics`, one mean-curvature pass per mesh, shared by the metrics and the
viewer), flags the rows and encodes the decimated viewer meshes
(:func:`spineflow.qc.view.subject_view`, the format the report's viewer reads). The files
written, ``qc/metrics.csv`` and ``qc/view.json``, are all the report reads of a subject.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from ..io.ply import SurfaceMesh
from .view import subject_view, write_json_atomic
from . import metrics as qc

MeshFolders = Mapping[str, "str | os.PathLike | None"]
"""variant (``raw``, ``smoothed``, ``conventional``) -> folder of ``{structure}.ply``."""


def subject_mesh_folders(subject_dir: str | os.PathLike) -> dict[str, Path]:
    """The variant folders of a results folder: ``{subject_dir}/meshes/{variant}``."""
    subject_dir = Path(subject_dir)
    return {variant: subject_dir / "meshes" / variant for variant in qc.VARIANTS}


def subject_qc(
    mesh_folders: MeshFolders | None,
    subject: str,
    interface: dict[str, dict[str, float]] | None = None,
    thresholds: dict[str, dict] | None = None,
    faces_per_structure: int | None = None,
    contact_threshold: Callable[[int], float] | None = None,
) -> tuple[pd.DataFrame, dict]:
    """Metrics (flagged) and viewer data of one subject, with one curvature pass per mesh.

    Parameters
    ----------
    mesh_folders : variant -> folder of that variant's ``{structure}.ply`` (see
        :func:`subject_mesh_folders`); missing variants are skipped. None for a subject
        without meshes (empty, well-formed outputs).
    subject : subject id (the ``subject`` column and the view's id).
    interface : disc name -> interface numbers (:data:`spineflow.qc.metrics.INTERFACE_METRICS`);
        discs not in it get :func:`spineflow.qc.metrics.disc_interface` (default contact thresholds).
    thresholds : flag rules (default: the repository config's `qc.thresholds`).
    faces_per_structure : viewer decimation target (triangles per structure and variant;
        default the repository config's ``qc.view_faces_per_structure``).
    contact_threshold : vertebra label -> contact distance in mm of the interface numbers'
        distance-defined zone (the workflow config's ``contact_threshold_mm``; default the
        repository config's table).

    Returns
    -------
    (metrics DataFrame with ``flag`` / ``flag_reason``, subject view dict)
    """
    meshes = {} if mesh_folders is None else qc.variant_meshes(mesh_folders)
    order = sorted(meshes, key=qc.structure_sort_key)
    curvatures: dict[str, dict[str, np.ndarray]] = {}
    rows: list[dict] = []
    indexes: dict = {}  # smoothed vertebra label -> SurfaceIndex, shared by its two discs
    for name in order:
        curvatures[name] = {}
        numbers = (interface or {}).get(name)
        if numbers is None:
            numbers = qc.disc_interface(name, meshes, contact_threshold, indexes=indexes)
        rows += qc.structure_metrics(subject, name, meshes[name], numbers, curvatures[name])
    frame = qc.flag_rows(qc.metrics_frame(rows), thresholds)
    areas: dict[str, dict[str, float]] = {}
    for row in rows:
        areas.setdefault(row["structure"], {})[row["variant"]] = row["area_mm2"]
    ordered: dict[str, dict[str, SurfaceMesh]] = {name: meshes[name] for name in order}
    masks = {name: qc.contact_mask(name, meshes[name]) for name in order}
    view = subject_view(
        subject, ordered, curvatures, qc.structure_flags(frame), faces_per_structure, areas, masks
    )
    return frame, view


def write_subject_qc(
    mesh_folders: MeshFolders | None,
    metrics_csv: str | os.PathLike,
    view_json: str | os.PathLike,
    subject: str,
    interface: dict[str, dict[str, float]] | None = None,
    thresholds: dict[str, dict] | None = None,
    faces_per_structure: int | None = None,
    contact_threshold: Callable[[int], float] | None = None,
) -> pd.DataFrame:
    """Run :func:`subject_qc` and write ``qc/metrics.csv`` and ``qc/view.json`` atomically.

    Returns the flagged metrics (one row per structure and variant).
    """
    frame, view = subject_qc(
        mesh_folders, subject, interface, thresholds, faces_per_structure, contact_threshold
    )
    qc.write_csv_atomic(frame, metrics_csv)
    write_json_atomic(view, view_json)
    return frame


def write_empty_qc(metrics_csv: str | os.PathLike, view_json: str | os.PathLike, subject: str) -> None:
    """The well-formed empty QC outputs of a subject without meshes (or whose QC failed):
    ``metrics.csv`` with the header only, ``view.json`` without structures."""
    write_subject_qc(None, metrics_csv, view_json, subject)
