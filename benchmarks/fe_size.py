"""FE element size: tets, remeshing and segment solve times on a synthetic spine.

Builds (once, cached) a phantom spine (default C3-L5 at 1 mm isotropic, PIR, seed 0: the
speed benchmark's), meshes and smooths it with the default config, then for every element
size builds the FE model (``spineflow.fe.stage.build_model``) and reports the stack's tets,
nodes, surface triangles, remeshing rounds, smallest dihedral angle, % tets below 5 and 10
deg and the build time; with ``--solve LEVELS`` (e.g. ``L4-L5``) it also writes those
segment models and times CalculiX's default (direct, SPOOLES) solve of each on ``--threads``.

    .venv/bin/python benchmarks/fe_size.py --sizes 2.0,2.25 --solve L4-L5,L3-L4
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def smoothed_phantom(
    cache: Path, spacing_mm: float, levels: tuple[str, str], seed: int, orientation: str = "PIR"
) -> Path:
    """The smoothed meshes folder of the phantom (built on first use)."""
    from spineflow.pipeline import mesh_subject, smooth_subject
    from spineflow.testing.phantom import make_spine_phantom, spine_levels

    folder = cache / f"fe-size-{levels[0]}-{levels[1]}-{spacing_mm}mm-{orientation}-seed{seed}"
    if not (folder / "smoothed" / "manifest.json").is_file():
        from spineflow.io.labels import LEVEL_LABELS

        phantom = make_spine_phantom(
            levels=spine_levels(LEVEL_LABELS[levels[0]], LEVEL_LABELS[levels[1]]),
            spacing_mm=(spacing_mm,) * 3,
            orientation=orientation,
            seed=seed,
        )
        phantom.save(folder / "src", truth=False)
        mesh_subject("phantom", folder / "src" / "labels.nii.gz", folder / "raw")
        manifest = smooth_subject(
            "phantom", folder / "raw", folder / "smoothed", folder / "conventional", folder / "interfaces"
        )
        if manifest["status"] != "ok":
            raise SystemExit(f"smoothing failed: {manifest.get('error')}")
    return folder / "smoothed"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="2.25", help="comma-separated fe.element_size_mm")
    parser.add_argument("--spacing", type=float, default=1.0, help="phantom voxel size (mm)")
    parser.add_argument("--levels", default="C3-L5", help="first-last vertebra of the phantom")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--orientation", default="PIR", help="voxel axes code of the phantom")
    parser.add_argument("--solve", default="", help="segments to solve, e.g. L4-L5,L3-L4")
    parser.add_argument("--threads", type=int, default=2, help="ccx solver threads")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "spineflow-fe-size")
    args = parser.parse_args(argv)

    from spineflow.config import default_config
    from spineflow.fe.quality import min_dihedral_deg
    from spineflow.fe.segments import segment_meshes
    from spineflow.fe.solver import run_ccx
    from spineflow.fe.stage import build_model, write_model
    from spineflow.pipeline import read_meshes

    first, last = args.levels.split("-")
    smoothed = smoothed_phantom(args.cache, args.spacing, (first, last), args.seed, args.orientation)
    surfaces = read_meshes(smoothed)
    print(
        f"phantom {args.levels} {args.spacing} mm {args.orientation} seed {args.seed}: "
        f"{sum(len(m.vertices) for m in surfaces.values()):,} smoothed surface vertices",
        file=sys.stderr,
    )
    print(
        "| size (mm) | tets | nodes | surface triangles | rounds | kept structures | "
        "min dihedral | % < 5 deg | % < 10 deg | build (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    solves = []
    for size in (float(x) for x in args.sizes.split(",")):
        started = time.perf_counter()
        mesh, assembly, _ = build_model(surfaces, {"element_size_mm": size})
        seconds = time.perf_counter() - started
        record = assembly.records["remesh"]
        angles = min_dihedral_deg(mesh.nodes, mesh.elements)
        print(
            f"| {size:g} | {len(mesh.elements):,} | {len(mesh.nodes):,} | "
            f"{record['triangles_after']:,} | {record['rounds']} | "
            f"{', '.join(record['kept_structures']) or '-'} | {angles.min():.2f} | "
            f"{100 * (angles < 5).mean():.3f} | {100 * (angles < 10).mean():.3f} | "
            f"{seconds:.1f} |",
            flush=True,
        )
        if not args.solve:
            continue
        segments = segment_meshes(mesh)
        settings = default_config()["fe"]
        with tempfile.TemporaryDirectory() as folder:
            for name in (f"segment-{s}" for s in args.solve.split(",")):
                record = write_model(Path(folder) / name, segments[name], settings, name)
                started = time.perf_counter()
                result = run_ccx(Path(folder) / name / "model.inp", timeout_s=3600, threads=args.threads)
                solve_s = time.perf_counter() - started
                equilibrium = float(
                    np.linalg.norm(result.reaction + (-np.asarray(record["axis"]) * record["load_n"]))
                )
                solves.append(
                    f"| {size:g} | {name} | {record['tets']:,} | {record['nodes']:,} | "
                    f"{result.finished} | {solve_s:.1f} | {equilibrium:.2e} |"
                )
    if solves:
        print("\n| size (mm) | segment | tets | nodes | ccx finished | solve (s) | |reaction + load| (N) |")
        print("|---|---|---|---|---|---|---|")
        print("\n".join(solves))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
