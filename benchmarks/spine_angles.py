"""Triangle quality of every smoothed vertebra and disc of full-spine phantoms (not a test).

Each phantom (:func:`spineflow.testing.phantom.make_spine_phantom`: levels, isotropic voxel
size, orientation, seed) goes through the workflow's own stage functions
(:func:`spineflow.pipeline.mesh_subject`, :func:`spineflow.pipeline.smooth_subject`, the
repository config); each smoothed surface is scored by the smallest corner angle of its
triangles (:func:`spineflow.smoothing.relaxation.smallest_angles`, degrees): the smallest
over all triangles and the 1st percentile.

    .venv/bin/python benchmarks/spine_angles.py [--phantoms C3-L5,1.0,PIR,0 ...] [--csv out.csv]

Prints one markdown row per phantom: the smallest angle of any vertebra and of any
structure, the worst structure's 1st percentile and how many structures are below 20 deg.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from spineflow.io.labels import LEVEL_NAMES
from spineflow.pipeline import mesh_subject, read_meshes, smooth_subject
from spineflow.smoothing.relaxation import smallest_angles
from spineflow.testing.phantom import make_spine_phantom

# levels, voxel size (mm), orientation, seed: the first 13 as in the README since 0d70cfc,
# the rest added at the rescue-angle change (2.5 and 3 mm, 1.0-2.0 mm in new orientations)
LABELS = {name: label for label, name in LEVEL_NAMES.items()}
PHANTOMS = (
    "C3-L5,1.0,PIR,0 C3-L5,1.0,LPS,3 C3-L5,1.0,RAS,7 C3-L5,0.9,PIR,13 C3-L5,1.1,LAS,15 "
    "C3-L5,2.0,SAL,21 T1-L5,0.8,RAS,5 T1-L5,1.2,ASL,11 T1-L5,1.5,IRP,19 T8-L5,0.7,LPS,9 "
    "T11-L5,1.25,LPS,1 T11-L5,1.5,PIR,2 L1-L5,0.6,RPI,17 "
    "C3-L5,2.0,LIA,31 T1-L5,1.8,PLS,33 T8-L5,1.6,ARI,35 C3-L5,1.75,RSA,37 T1-L5,2.0,IPL,39 "
    "C3-L5,1.3,SRA,41 C3-L5,1.0,AIL,43 C3-L5,2.5,PIR,45 T1-L5,3.0,RAS,47"
).split()


def phantom_angles(spec: str) -> pd.DataFrame:
    """One row per smoothed structure of the phantom ``spec`` ("C3-L5,1.0,PIR,0"):
    ``structure``, ``min_angle_deg``, ``p1_angle_deg``."""
    span, spacing, orientation, seed = spec.split(",")
    first, last = (LABELS[level] for level in span.split("-"))
    phantom = make_spine_phantom(
        levels=tuple(range(first, last + 1)),
        spacing_mm=(float(spacing),) * 3,
        orientation=orientation,
        seed=int(seed),
    )
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        labels = phantom.save(tmp / "input", truth=False) / "labels.nii.gz"
        for manifest in (
            mesh_subject(spec, labels, tmp / "raw"),
            smooth_subject(spec, tmp / "raw", tmp / "smoothed", tmp / "conventional", tmp / "interfaces"),
        ):
            if manifest["status"] != "ok":
                raise RuntimeError(f"{spec}: {manifest.get('error')}")
        meshes = read_meshes(tmp / "smoothed")
    rows = []
    for name, mesh in sorted(meshes.items()):
        angles = smallest_angles(mesh.vertices, mesh.faces)
        rows.append(
            {
                "phantom": spec,
                "structure": name,
                "min_angle_deg": angles.min(),
                "p1_angle_deg": np.percentile(angles, 1),
            }
        )
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phantoms", nargs="+", default=PHANTOMS)
    parser.add_argument("--csv", type=Path)
    args = parser.parse_args()
    print(
        "| phantom (levels, voxel mm, orientation, seed) | smallest vertebra angle | smallest angle "
        "| worst 1st percentile | structures below 20 deg |"
    )
    print("|---|---|---|---|---|")
    tables = []
    for spec in args.phantoms:
        table = phantom_angles(spec)
        tables.append(table)
        vertebrae = table[table.structure.str.startswith("vertebra-")]
        worst = table.loc[table.p1_angle_deg.idxmin()]
        below = int((table.p1_angle_deg < 20).sum())
        print(
            f"| {spec.replace(',', ', ')} | {vertebrae.min_angle_deg.min():.1f} "
            f"| {table.min_angle_deg.min():.1f} | {worst.p1_angle_deg:.1f} ({worst.structure}) "
            f"| {below} of {len(table)} |",
            flush=True,
        )
    if args.csv:
        pd.concat(tables).to_csv(args.csv, index=False)


if __name__ == "__main__":
    main()
