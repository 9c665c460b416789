"""Start-up cost of each workflow job, and the numba kernels' compile cost (on demand).

Run from the repository root::

    .venv/bin/python benchmarks/startup.py [--repeats 5] [--out benchmarks/results/startup.csv]

Each Snakemake job is a fresh Python process running ``workflow/scripts/{stage}.py``: it
imports ``spineflow.pipeline`` (and ``spineflow.stage``, ``spineflow.workflow_support``), then
the stage function imports what it needs. For each stage this script starts a fresh child
(``sys.executable``), which does the script's imports, then calls the stage function twice on
a small prepared subject (a two-level phantom, 1.5 mm) in-process. It records CPU seconds
(``resource.getrusage``, user + system, so other load on the machine inflates them little):

- ``imports_cpu_s``: interpreter start plus the script's top-level imports;
- ``first_cpu_s`` and ``second_cpu_s``: the stage function's first and second call;
- ``startup_cpu_s`` = imports + first - second: what a fresh job pays on top of the work
  (its lazy imports, numba loading its cached kernels, first-use initialisation);
- ``heavy_modules``: which of open3d, open3d.visualization, dash, plotly, pymeshlab, numba,
  pandas, skimage, nibabel, scipy.ndimage, scipy.sparse the process had imported at the end.

Medians over ``--repeats`` children. ``--compile`` adds rows for the numba kernels: a child
running :func:`spineflow.warm_up.compile_kernels` (QC kernels, and a two-vertebra phantom meshed
and smoothed: fairing and relaxation kernels) with an empty ``NUMBA_CACHE_DIR`` (compiles and
writes the cache), and the same reading that cache; the difference is the compile cost.
"""

from __future__ import annotations

import argparse
import csv
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HEAVY = (
    "open3d",
    "open3d.visualization",
    "dash",
    "plotly",
    "pymeshlab",
    "numba",
    "pandas",
    "skimage",
    "nibabel",
    "scipy.ndimage",
    "scipy.sparse",
)

CHILD = r"""
import json, resource, sys
def cpu():
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime
from spineflow.pipeline import {function}
from spineflow.stage import run_isolated
from spineflow.workflow_support import logged
imports = cpu()
times = []
for _ in range(2):
    start = cpu()
    {function}(*json.loads(sys.argv[1]))
    times.append(cpu() - start)
heavy = [name for name in json.loads(sys.argv[2]) if name in sys.modules]
print(json.dumps({{"imports": imports, "first": times[0], "second": times[1], "heavy": heavy}}))
"""

COMPILE = r"""
import resource
def cpu():
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime
start = cpu()
from spineflow.warm_up import compile_kernels
compile_kernels()
print(cpu() - start)
"""


def prepare(folder: Path) -> dict[str, list]:
    """A two-level phantom meshed, smoothed and QC'd once; the arguments of each stage."""
    from spineflow.config import workflow_config
    from spineflow.pipeline import cohort_report, mesh_subject, qc_subject, smooth_subject
    from spineflow.testing.phantom import make_spine_phantom

    repo = Path(__file__).resolve().parents[1]
    config = workflow_config({"samples": "unused.tsv"}, repo)
    phantom = make_spine_phantom(levels=(20, 21), spacing_mm=(1.5, 1.5, 1.5), seed=5)
    labels = phantom.save(folder / "input", truth=False) / "labels.nii.gz"
    subject = folder / "results" / "s"
    meshes = subject / "meshes"
    qc, status = subject / "qc", subject / "status.json"
    arguments = {
        "mesh_subject": ["s", str(labels), str(meshes / "raw"), "spineps", None, config],
        "smooth_subject": [
            "s",
            str(meshes / "raw"),
            str(meshes / "smoothed"),
            str(meshes / "conventional"),
            str(subject / "interfaces"),
            config,
        ],
    }
    if "raw_folder" in inspect.signature(qc_subject).parameters:  # the stages read their inputs
        arguments["qc_subject"] = [
            "s",
            str(meshes / "raw"),
            str(meshes / "smoothed"),
            str(meshes / "conventional"),
            str(qc),
            str(status),
            config,
        ]
        arguments["cohort_report"] = [
            ["s"],
            [str(status)],
            [str(qc / "metrics.csv")],
            [str(qc / "view.json")],
            str(folder / "report.html"),
            str(folder / "cohort.csv"),
            [],
            config,
            str(folder / "results"),
        ]
    else:  # before commit 17f7dbe: the QC stage and the report found them in the results folder
        arguments["qc_subject"] = ["s", str(subject), str(qc), str(status), config]
        arguments["cohort_report"] = [
            str(folder / "results"),
            str(folder / "report.html"),
            str(folder / "cohort.csv"),
            ["s"],
            [],
            config,
        ]
    for function in (mesh_subject, smooth_subject, qc_subject, cohort_report):
        function(*arguments[function.__name__])
    return arguments


def run_stage(function: str, arguments: list, environment: dict) -> dict:
    code = CHILD.format(function=function)
    result = subprocess.run(
        [sys.executable, "-c", code, json.dumps(arguments), json.dumps(HEAVY)],
        check=True,
        capture_output=True,
        text=True,
        env=environment,
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--compile", action="store_true", help="also time the numba compile")
    parser.add_argument("--out", type=Path, help="CSV of the medians")
    args = parser.parse_args(argv)
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    rows = []
    with tempfile.TemporaryDirectory(prefix="spineflow-startup-") as work:
        arguments = prepare(Path(work))
        for function, stage_arguments in arguments.items():
            runs = [run_stage(function, stage_arguments, environment) for _ in range(args.repeats)]
            median = {
                key: statistics.median(run[key] for run in runs) for key in ("imports", "first", "second")
            }
            rows.append(
                {
                    "job": function,
                    "imports_cpu_s": round(median["imports"], 3),
                    "first_cpu_s": round(median["first"], 3),
                    "second_cpu_s": round(median["second"], 3),
                    "startup_cpu_s": round(median["imports"] + median["first"] - median["second"], 3),
                    "heavy_modules": " ".join(runs[-1]["heavy"]),
                }
            )
        if args.compile:
            with tempfile.TemporaryDirectory(prefix="spineflow-numba-") as cache:
                for label in ("numba kernels, empty cache (compile)", "numba kernels, cached"):
                    seconds = []
                    for _ in range(1 if "compile" in label else args.repeats):
                        out = subprocess.run(
                            [sys.executable, "-c", COMPILE],
                            check=True,
                            capture_output=True,
                            text=True,
                            env={**environment, "NUMBA_CACHE_DIR": cache},
                        )
                        seconds.append(float(out.stdout.strip().splitlines()[-1]))
                    rows.append(
                        {
                            "job": label,
                            "imports_cpu_s": round(statistics.median(seconds), 3),
                            "first_cpu_s": "",
                            "second_cpu_s": "",
                            "startup_cpu_s": "",
                            "heavy_modules": "",
                        }
                    )
    columns = list(rows[0])
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for row in rows:
        print("| " + " | ".join(str(row[c]) for c in columns) + " |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "w", newline="") as stream:
            writer = csv.DictWriter(stream, columns)
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
