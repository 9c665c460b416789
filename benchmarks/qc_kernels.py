"""QC kernels against their numpy predecessors: CPU time and equality (on demand).

Run from the repository root on any results folder of the workflow::

    .venv/bin/python benchmarks/qc_kernels.py RESULTS_FOLDER [--repeats 3]

For every ``RESULTS_FOLDER/*/meshes/*/*.ply`` it computes the self-intersecting face count
(``spineflow.qc.metrics.self_intersecting_faces``), the quadric mean curvature
(``spineflow.qc.curvature.mean_curvature``, with the 2-ring and vertex normals given, as the QC
stage calls it), the triangle quality (``spineflow.qc.metrics.triangle_quality``), the topology
counts (``spineflow.geometry.topology.topology_counts``) and the two-ring neighbourhood
(``spineflow.qc.curvature.ring_neighbourhood``) with the compiled kernels and with the numpy /
scipy code they replaced (``tests/qc_reference.py``; scipy's sparse products for the two-ring),
checks that the counts are equal and the other numbers bit-identical (the two-ring in order),
and prints the CPU seconds (``time.process_time``, minimum over ``--repeats``) of each, summed
over the meshes. The first call of the compiled kernels (loading numba's cache, or compiling
when it is empty) is timed apart.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("results", type=Path)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(REPO / "tests"))
    import qc_reference as reference

    from spineflow.geometry.measures import face_normals, vertex_normals
    from spineflow.geometry.topology import topology_counts
    from spineflow.io.ply import read_ply
    from spineflow.qc import curvature, metrics
    from spineflow.qc.curvature import mean_curvature, ring_neighbourhood

    # scipy's two-ring (before the compiled one it was ring_neighbourhood itself)
    sparse_ring = getattr(curvature, "sparse_ring_neighbourhood", ring_neighbourhood)

    start = time.process_time()
    tiny = np.random.default_rng(0).random((7, 3))
    tiny_faces = np.array([[0, 1, 2], [3, 4, 5], [0, 3, 6]])
    metrics.self_intersecting_faces(tiny, tiny_faces)
    mean_curvature(tiny, tiny_faces)
    metrics.triangle_quality(tiny, tiny_faces)
    topology_counts(tiny_faces, len(tiny))
    first_call = time.process_time() - start

    paths = sorted(args.results.glob("*/meshes/*/*.ply"))
    if not paths:
        parser.error(f"no meshes under {args.results}/*/meshes/*/")
    kernels = ("self", "curv", "tri", "topo", "ring")
    totals = {f"{kernel}_{version}": 0.0 for kernel in kernels for version in ("new", "old")}

    summary = getattr(metrics, "face_quality_summary", None)  # None in trees before 81fec99

    faces_total, crossing_meshes = 0, 0

    def best(function):
        times, value = [], None
        for _ in range(args.repeats):
            begin = time.process_time()
            value = function()
            times.append(time.process_time() - begin)
        return min(times), value

    for path in paths:
        mesh = read_ply(path)
        v, f = mesh.vertices, mesh.faces
        faces_total += len(f)
        neighbourhood = ring_neighbourhood(f, len(v))
        normals = vertex_normals(v, f, face_normals(v, f))
        seconds, new = best(lambda: metrics.self_intersecting_faces(v, f))
        totals["self_new"] += seconds
        seconds, old = best(lambda: reference.self_intersecting_faces(v, f))
        totals["self_old"] += seconds
        if new != old:
            raise SystemExit(f"{path}: self-intersecting faces {new} != {old} (numpy reference)")
        crossing_meshes += new > 0
        seconds, h_new = best(lambda: mean_curvature(v, f, 2, neighbourhood, normals))
        totals["curv_new"] += seconds
        seconds, h_old = best(lambda: reference.mean_curvature(v, f, 2, neighbourhood, normals))
        totals["curv_old"] += seconds
        if not np.array_equal(h_new, h_old, equal_nan=True):
            raise SystemExit(f"{path}: mean curvature differs from the numpy reference")
        seconds, q_new = best(lambda: metrics.triangle_quality(v, f))
        totals["tri_new"] += seconds
        # the reference's numbers as the QC reports them (per face, then summarised)
        seconds, q_old = best(
            lambda: q_new if summary is None else summary(*reference.face_angle_quality(v, f))
        )
        totals["tri_old"] += seconds
        if q_new != q_old:
            raise SystemExit(f"{path}: triangle quality {q_new} != {q_old} (numpy reference)")
        seconds, t_new = best(lambda: topology_counts(f, len(v)))
        totals["topo_new"] += seconds
        seconds, t_old = best(lambda: reference.topology_counts(f, len(v)))
        totals["topo_old"] += seconds
        if t_new != t_old:
            raise SystemExit(f"{path}: topology {t_new} != {t_old} (numpy reference)")
        seconds, r_new = best(lambda: ring_neighbourhood(f, len(v)))
        totals["ring_new"] += seconds
        seconds, r_old = best(lambda: sparse_ring(f, len(v), 2))
        totals["ring_old"] += seconds
        if not all(np.array_equal(a, b) for a, b in zip(r_new, r_old)):
            raise SystemExit(f"{path}: two-ring neighbourhood differs from scipy's")
    print(
        f"{len(paths)} meshes, {faces_total} faces, {crossing_meshes} with crossings; "
        "counts equal, curvatures, triangle quality, topology and two-rings identical to the references"
    )
    print(f"first compiled call (cache load or compile): {first_call:.3f} CPU s")
    print("| kernel | numpy reference CPU s | compiled CPU s | ratio |")
    print("|---|---|---|---|")
    for name, key in (
        ("self_intersecting_faces", "self"),
        ("mean_curvature", "curv"),
        ("triangle_quality", "tri"),
        ("topology_counts", "topo"),
        ("ring_neighbourhood (2 rings)", "ring"),
    ):
        old, new = totals[f"{key}_old"], totals[f"{key}_new"]
        print(f"| {name} | {old:.3f} | {new:.3f} | {new / old:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
