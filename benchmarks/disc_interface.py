"""Disc interface and fidelity numbers for the disc presets (not a test; prints a table).

For the TPTBox MRI sample and synthetic phantoms (1 x 1 x 3.3 mm PIR and 1.5 mm RAS), each
vertebra is smoothed with the vertebra preset of the same name, then each disc with the disc
preset, and the disc is scored with :func:`spineflow.qc.interface.interface_metrics` and, on the
phantoms, against its true surface (volume change and symmetric mean surface distance, raw
marching cubes beside it).

    .venv/bin/python benchmarks/disc_interface.py [--seeds 0 1] [--levels 20 21 22 23]
        [--demo] [--csv out.csv]

``--demo`` scores the demo cohort's synthetic spines (:data:`spineflow.testing.phantom.DEMO_SUBJECTS`)
instead of the seeded phantoms.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from spineflow.geometry import measures as geometry
from spineflow.config import default_config
from spineflow.discs.conforming import DiscParams, smooth_disc
from spineflow.qc.metrics import default_contact_threshold as contact_threshold
from spineflow.geometry.distance import surface_distance
from spineflow.qc.interface import interface_metrics
from spineflow.io.labels import disc_neighbours, load_label_map, parse_structure_name, vertebra_above
from spineflow.smoothing.params import resolve_vertebra_params
from spineflow.testing.phantom import DEMO_SUBJECTS, make_spine_phantom
from spineflow.meshing.surfaces import structure_surfaces
from spineflow.smoothing.vertebra import smooth_vertebra

ROOT = Path(__file__).resolve().parents[1]
TPTBOX = ROOT / "tests" / "data" / "real" / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz"
COLUMNS = [
    "shared_fraction",
    "near_shared_fraction",
    "max_gap_mm",
    "penetrating_vertices",
    "max_penetration_mm",
    "vertebra_penetrating_vertices",
    "duplicate_collapses",
    "zero_area_faces",
    "min_face_area_mm2",
    "min_face_angle_deg",
    "flipped_faces",
    "conforming_face_fraction",
]


def signed_volume(mesh) -> float:
    return geometry.signed_volume(mesh.vertices, mesh.faces)


def mean_distance(mesh, truth) -> float:
    """Symmetric mean surface distance, mm."""
    return 0.5 * (
        surface_distance(mesh.vertices, truth).mean() + surface_distance(truth.vertices, mesh).mean()
    )


def score(subject: str, label_map, truth=None) -> list[dict]:
    meshes, _ = structure_surfaces(label_map)
    rows = []
    for preset in ("paper", "default"):
        vertebrae = {}
        for name, raw in meshes.items():
            kind, label = parse_structure_name(name)
            if kind != "vertebra":
                continue
            above = vertebra_above(label)
            discs = [
                meshes[f"disc-{d}"]
                for d in (100 + label, None if above is None else 100 + above)
                if d is not None and f"disc-{d}" in meshes
            ]
            params = resolve_vertebra_params(None, label, preset=preset)
            vertebrae[label] = (raw, smooth_vertebra(raw, label, discs, params, label_map.affine)[0])
        for name, raw in meshes.items():
            kind, label = parse_structure_name(name)
            if kind != "disc":
                continue
            nearby = {x: vertebrae[x] for x in disc_neighbours(label) if x in vertebrae}
            disc, _, info = smooth_disc(
                raw, label, nearby, DiscParams.from_config(default_config(), preset), label_map.affine
            )
            metrics = interface_metrics(
                disc, {x: v[1] for x, v in nearby.items()}, contact_threshold, raw=raw
            )
            row = {
                "subject": subject,
                "disc": name,
                "preset": preset,
                **{k: metrics[k] for k in COLUMNS},
                "projected": info.projected_vertices,
            }
            if truth is not None:
                true = truth(name)
                row["volume_vs_truth_pct"] = 100 * (signed_volume(disc) / signed_volume(true) - 1)
                row["raw_volume_vs_truth_pct"] = 100 * (signed_volume(raw) / signed_volume(true) - 1)
                row["distance_mm"] = mean_distance(disc, true)
                row["raw_distance_mm"] = mean_distance(raw, true)
            rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--levels", type=int, nargs="+", default=[20, 21, 22, 23])
    parser.add_argument("--demo", action="store_true")
    parser.add_argument("--csv", type=Path)
    args = parser.parse_args(argv)
    rows = score("tptbox_mri", load_label_map(TPTBOX))
    if args.demo:
        for spec in DEMO_SUBJECTS:
            spec = dict(spec)
            subject = spec.pop("subject")
            spine = make_spine_phantom(**spec)
            rows += score(subject, spine.label_map(), spine.truth_mesh)
    for seed in [] if args.demo else args.seeds:
        for spacing, orientation in (((1.0, 1.0, 3.3), "PIR"), (1.5, "RAS")):
            spine = make_spine_phantom(
                levels=tuple(args.levels), spacing_mm=spacing, orientation=orientation, seed=seed
            )
            tag = "x".join(str(s) for s in np.broadcast_to(spacing, (3,)))
            rows += score(f"phantom-s{seed}-{tag}-{orientation}", spine.label_map(), spine.truth_mesh)
    table = pd.DataFrame(rows)
    with pd.option_context(
        "display.width", 250, "display.max_columns", 40, "display.float_format", "{:.4g}".format
    ):
        print(table.to_string(index=False))
    if args.csv:
        table.to_csv(args.csv, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
