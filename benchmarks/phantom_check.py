"""Run one synthetic spine through every per-subject stage and print what a user would check.

Mesh, smooth, QC and (unless ``--no-fe``) the FE stage, with the repository's config, on a
phantom of the given levels, spacing, orientation and seed (``spineflow.testing.phantom``),
for checking the pipeline on phantoms it was not tuned on; or on a given label map
(``--segmentation``, ``--scheme``, ``--discs``), with ragged borders added if asked. Run from
the repository root::

    .venv/bin/python benchmarks/phantom_check.py --levels 3-24 --spacing 0.7 --orientation LPS \\
        --seed 11 --out /tmp/phantom-check

Prints one JSON line: QC flags of the smoothed structures (and the reasons of those not ok),
their faces crossing another face, the smallest triangle angle, seconds, and the FE outcome
(status, tets, MMGS runs, structures kept at smoothed triangles, raw fallbacks, % of tets
below 5 and 10 deg, smallest dihedral angle).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path


def ragged_borders_in_place(path: Path, fraction: float, seed: int) -> None:
    """:func:`spineflow.testing.phantom.ragged_borders` on the label map at ``path``
    (rewritten in place, same affine and data type)."""
    import nibabel as nib
    import numpy as np

    from spineflow.testing.phantom import ragged_borders

    image = nib.load(path)
    noisy = ragged_borders(np.asarray(image.dataobj), fraction, seed)
    nib.save(nib.Nifti1Image(noisy, image.affine, image.header), path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--levels", default="20-24", help="first-last vertebra label, e.g. 3-24 (C3-L5)")
    parser.add_argument("--spacing", default="1.0", help="mm: one value, or three comma-separated")
    parser.add_argument("--orientation", default="PIR")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="work folder (emptied first)")
    parser.add_argument("--no-fe", action="store_true", help="skip the FE stage")
    parser.add_argument("--osteophyte-mm", type=float, default=0.0, help="rim osteophyte height, mm")
    parser.add_argument("--lordosis-deg", type=float, default=3.5, help="sagittal bend per level, degrees")
    parser.add_argument("--coronal-tilt-deg", type=float, default=8.0, help="coronal tilt, degrees")
    parser.add_argument(
        "--boundary-noise",
        type=float,
        default=0.0,
        help="fraction of the voxels on a label boundary that take a random face neighbour's "
        "label, as a segmentation network's ragged borders (0: none)",
    )
    parser.add_argument(
        "--segmentation",
        type=Path,
        help="a label map to run instead of a phantom (the other shape options are ignored; "
        "--boundary-noise and --seed still apply), e.g. one of tests/data/real",
    )
    parser.add_argument("--scheme", default="spineps", help="label scheme of --segmentation")
    parser.add_argument("--discs", type=Path, help="separate disc label map of --segmentation")
    args = parser.parse_args()

    import pandas as pd

    import spineflow
    import spineflow.pipeline as pipeline
    from spineflow.config import workflow_config
    from spineflow.fe.stage import fe_subject
    from spineflow.testing.phantom import make_spine_phantom

    first, last = (int(x) for x in args.levels.split("-"))
    spacing = [float(x) for x in args.spacing.split(",")]
    spacing = tuple(spacing * 3 if len(spacing) == 1 else spacing)
    shutil.rmtree(args.out, ignore_errors=True)
    discs = None
    if args.segmentation is None:
        phantom = make_spine_phantom(
            levels=tuple(range(first, last + 1)),
            spacing_mm=spacing,
            orientation=args.orientation,
            seed=args.seed,
            lordosis_deg=args.lordosis_deg,
            coronal_tilt_deg=args.coronal_tilt_deg,
            osteophyte_mm=args.osteophyte_mm,
        )
        phantom.save(args.out / "src", truth=False)
    else:
        (args.out / "src").mkdir(parents=True)
        shutil.copyfile(args.segmentation, args.out / "src" / "labels.nii.gz")
        if args.discs is not None:
            discs = args.out / "src" / "discs.nii.gz"
            shutil.copyfile(args.discs, discs)
    if args.boundary_noise > 0:
        ragged_borders_in_place(args.out / "src" / "labels.nii.gz", args.boundary_noise, args.seed)
    config = workflow_config({"samples": "unused.tsv"}, Path(spineflow.__file__).resolve().parents[2])
    name, out = "phantom", args.out
    scheme = "spineps" if args.segmentation is None else args.scheme
    started = time.perf_counter()
    pipeline.mesh_subject(name, out / "src" / "labels.nii.gz", out / "raw", scheme, discs, config)
    pipeline.smooth_subject(
        name, out / "raw", out / "smoothed", out / "conventional", out / "interfaces", config
    )
    pipeline.qc_subject(
        name, out / "raw", out / "smoothed", out / "conventional", out / "qc", out / "status.json", config
    )
    chain = time.perf_counter() - started
    metrics = pd.read_csv(out / "qc" / "metrics.csv")
    smoothed = metrics[metrics.variant == "smoothed"]
    report = {
        "phantom": (
            f"levels {args.levels}, {args.spacing} mm, {args.orientation}, seed {args.seed}, "
            f"osteophyte {args.osteophyte_mm} mm, lordosis {args.lordosis_deg} deg, "
            f"coronal tilt {args.coronal_tilt_deg} deg, boundary noise {args.boundary_noise}"
            if args.segmentation is None
            else f"{args.segmentation} ({scheme}), seed {args.seed}, boundary noise {args.boundary_noise}"
        ),
        "structures": int(len(smoothed)),
        "flags": {k: int(v) for k, v in smoothed.flag.value_counts().items()},
        "not_ok": smoothed[smoothed.flag != "ok"][["structure", "flag_reason"]].values.tolist(),
        "self_intersecting_faces": int(smoothed.self_intersecting_faces.sum()),
        "smallest_angle_deg": round(float(smoothed.min_angle_deg.min()), 2),
        "mesh_smooth_qc_s": round(chain, 1),
    }
    if not args.no_fe:
        started = time.perf_counter()
        manifest = fe_subject(name, out / "smoothed", out / "fe", config["fe"])
        remesh = manifest.get("assembly", {}).get("remesh", {})
        report.update(fe_s=round(time.perf_counter() - started, 1), fe_status=manifest["status"])
        report.update(
            fe_error=manifest.get("error"), tets=manifest.get("elements"), mmgs_runs=remesh.get("rounds")
        )
        report.update(
            kept_structures=remesh.get("kept_structures"), raw_fallback=manifest.get("raw_fallback")
        )
        if (out / "fe" / "quality.csv").exists():
            whole = pd.read_csv(out / "fe" / "quality.csv").set_index("structure").loc["all"]
            report.update(
                pct_below_5_deg=round(float(whole.fe_pct_below_5deg), 4),
                pct_below_10_deg=round(float(whole.fe_pct_below_10deg), 4),
                min_dihedral_deg=round(float(whole.fe_min_dihedral_deg), 3),
            )
    print(json.dumps(report))


if __name__ == "__main__":
    main()
