"""The per-subject stages the workflow runs, as plain functions over paths and config.

Stages: :func:`mesh_subject` (label map -> raw meshes), then the smoothing stage and
QC stage. Each writes one output folder atomically with a ``manifest.json`` (see
:mod:`spineflow.stage`). Nothing here knows about Snakemake.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

import numpy as np

from .labels import SubjectInputError, load_label_map
from .mesh import write_ply
from .stage import MANIFEST, atomic_folder, recorded_failure, write_json
from .surface import structure_surfaces

log = logging.getLogger("spineflow")


def mesh_subject(subject: str, segmentation: str | os.PathLike, output_folder: str | os.PathLike,
                 scheme: str = "spineps", discs: str | os.PathLike | None = None,
                 config: dict | None = None) -> dict:
    """Read one subject's label map and write one raw surface per structure.

    Writes ``output_folder/{vertebra-L,disc-D}.ply`` (binary PLY, float64 world mm,
    vertex properties ``outside_label`` and ``edge_axis``) and ``manifest.json`` with the
    label-map affine (voxel -> world mm), spacing, scheme notes and per-structure
    fragment records. Bad input gives ``status: failed`` with a one-line reason.
    Returns the manifest.
    """
    config = config or {}
    meshing = config.get("meshing", {})
    manifest: dict = {"subject": subject, "stage": "mesh", "status": "ok",
                      "segmentation": str(segmentation), "scheme": scheme,
                      "discs_file": None if discs is None else str(discs), "structures": {}}
    with atomic_folder(output_folder) as folder:
        with recorded_failure(manifest, subject, "mesh"):
            label_map = load_label_map(segmentation, scheme, discs,
                                       config.get("endplates", "disc"), subject)
            meshes, records = structure_surfaces(
                label_map,
                min_fragment_fraction=meshing.get("min_fragment_fraction", 0.05),
                min_structure_voxels=meshing.get("min_structure_voxels", 100),
                fill_cavities=meshing.get("fill_cavities", True))
            if not meshes:
                reasons = "; ".join(f"{name}: {' '.join(r.notes)}" for name, r in records.items())
                raise SubjectInputError(subject, segmentation,
                                        f"no structure large enough to mesh ({reasons})")
            manifest.update(affine=label_map.affine, spacing_mm=label_map.spacing_mm,
                            shape=list(label_map.labels.shape), notes=label_map.notes)
            for name, mesh in meshes.items():
                write_ply(folder / f"{name}.ply", mesh)
            manifest["structures"] = {
                name: {**dataclasses.asdict(record), "meshed": name in meshes,
                       "vertices": len(meshes[name].vertices) if name in meshes else 0,
                       "faces": len(meshes[name].faces) if name in meshes else 0}
                for name, record in records.items()}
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
