"""A tiny synthetic results folder (two vertebrae and a disc per subject) for tests and docs.

It mimics the pipeline's layout: ``{subject}/meshes/{raw,smoothed,conventional}/*.ply``
with the ``endplate`` / ``interface`` vertex masks, and ``{subject}/status.json``.
Vertebrae get a stand-in smoothing (uniform Taubin; HC Laplace as conventional), discs the
pipeline's :func:`spineflow.discs.conforming.smooth_disc` against them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..discs.conforming import smooth_disc
from ..geometry.topology import vertex_adjacency
from ..io import atomic
from ..io.ply import SurfaceMesh, write_ply
from ..meshing.surfaces import mask_surface
from ..qc.subject import subject_mesh_folders, write_subject_qc
from ..smoothing.kernels import hc_laplace_smooth, taubin_smooth, uniform_laplacian

SPACING_MM = (1.0, 1.0, 2.0)


def sample_labels(radius: float = 9.0, tilt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Label volume (vertebra 20, disc 120, vertebra 21 stacked along k) and its affine."""
    i, j, k = np.meshgrid(np.arange(28), np.arange(28), np.arange(26), indexing="ij")
    r = np.hypot(i - 13.5, j - 13.5)
    height = k + tilt * (i - 13.5) / 13.5
    labels = np.zeros(i.shape, dtype=np.int16)
    labels[(r < radius) & (height >= 2) & (height < 10)] = 20
    labels[(r < radius - 1) & (height >= 10) & (height < 13)] = 120
    labels[(r < radius) & (height >= 13) & (height < 22)] = 21
    return labels, np.diag([*SPACING_MM, 1.0])


def sample_meshes(radius: float = 9.0, tilt: float = 0.0) -> dict[str, dict[str, SurfaceMesh]]:
    """structure -> variant -> mesh of one synthetic subject."""
    labels, affine = sample_labels(radius, tilt)
    result: dict[str, dict[str, SurfaceMesh]] = {}
    raw = {
        label: mask_surface(labels == label, affine, outside_labels=np.where(labels == label, 0, labels))
        for label in (20, 120, 21)
    }
    for label in (20, 21):
        mesh = raw[label]
        average = uniform_laplacian(vertex_adjacency(mesh.faces, len(mesh.vertices)))
        contact = mesh.vertex_data["outside_label"] >= 100
        smoothed = taubin_smooth(mesh.vertices, average, 0.5, -0.53, 30)
        result[f"vertebra-{label}"] = {
            "raw": mesh,
            "smoothed": mesh.with_vertices(smoothed, endplate=contact.astype(np.uint8)),
            "conventional": mesh.with_vertices(hc_laplace_smooth(mesh.vertices, mesh.faces, 10)),
        }
    neighbours = {v: (raw[v], result[f"vertebra-{v}"]["smoothed"]) for v in (20, 21)}
    disc, _, _ = smooth_disc(raw[120], 120, neighbours, affine=affine)
    result["disc-120"] = {"raw": raw[120], "smoothed": disc}
    return result


def write_status(folder: Path, status: dict) -> None:
    """Write ``status.json`` (atomically)."""
    atomic.write_text(folder / "status.json", json.dumps(status))


def write_sample_results(
    results_dir: str | os.PathLike,
    subjects: tuple[str, ...] = ("sub-01", "sub-02"),
    failed: dict[str, str] | None = None,
    spike_mm: float = 4.0,
    qc: bool = False,
) -> Path:
    """Write synthetic subjects (and failed ones: folder name -> subject id) under ``results_dir``.

    The last subject's smoothed ``vertebra-21`` gets one vertex pushed ``spike_mm`` outward,
    so it is flagged (distance to raw). Failed subjects get only a ``status.json``. With
    ``qc`` every synthetic subject also gets its QC outputs (``qc/metrics.csv``,
    ``qc/view.json``) from the QC stage's entry point, as the report needs.
    """
    results_dir = Path(results_dir)
    for index, subject in enumerate(subjects):
        folder = results_dir / subject
        meshes = sample_meshes(radius=8.0 + index, tilt=0.8 * index)
        if index == len(subjects) - 1 and spike_mm:
            smoothed = meshes["vertebra-21"]["smoothed"]
            vertices = smoothed.vertices.copy()
            top = int(np.argmax(vertices[:, 0]))
            vertices[top, 0] += spike_mm
            meshes["vertebra-21"]["smoothed"] = smoothed.with_vertices(vertices)
        for name, variants in meshes.items():
            for variant, mesh in variants.items():
                write_ply(folder / "meshes" / variant / f"{name}.ply", mesh)
        write_status(
            folder,
            {
                "subject": subject,
                "status": "ok",
                "stage": "done",
                "error": "",
                "notes": [f"synthetic subject {index + 1}"],
            },
        )
        if qc:
            write_subject_qc(
                subject_mesh_folders(folder),
                folder / "qc" / "metrics.csv",
                folder / "qc" / "view.json",
                subject,
            )
    for folder_name, subject in (failed or {}).items():
        write_status(
            results_dir / folder_name,
            {
                "subject": subject,
                "status": "failed",
                "stage": "mesh",
                "error": f"SubjectInputError: cannot read {subject}.nii.gz <b>bold</b>",
                "notes": [],
            },
        )
    return results_dir
