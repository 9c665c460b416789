"""Time the FE stage (``spineflow.fe.stage.fe_subject``) on one subject's smoothed meshes.

Run from the repository root, for example old and new code side by side on the two cores::

    PYTHONPATH=/path/to/old/checkout/src taskset -c 0 nice -n -20 .venv/bin/python \\
        benchmarks/fe_time.py SMOOTHED_DIR /tmp/fe_old &
    taskset -c 1 nice -n -20 .venv/bin/python benchmarks/fe_time.py SMOOTHED_DIR /tmp/fe_new

``SMOOTHED_DIR`` is a subject's ``meshes/smoothed`` folder; the stage runs with config.yaml's
``fe`` settings and writes into ``OUT_DIR`` (emptied first). Prints which spineflow ran, wall
and CPU seconds (``resource.getrusage``) and the stage's status.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("smoothed", type=Path, help="a subject's meshes/smoothed folder")
    parser.add_argument("out", type=Path, help="output folder (emptied first)")
    args = parser.parse_args()
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(variable, "1")
    import spineflow
    from spineflow.config import workflow_config
    from spineflow.fe.stage import fe_subject

    repo = Path(spineflow.__file__).resolve().parents[2]
    config = workflow_config({"samples": "unused.tsv"}, repo)
    shutil.rmtree(args.out, ignore_errors=True)
    start, before = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    manifest = fe_subject("bench", args.smoothed, args.out, config["fe"])
    after = resource.getrusage(resource.RUSAGE_SELF)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    wall = time.perf_counter() - start
    status = manifest.get("status")
    print(f"{spineflow.__file__}: fe_subject wall {wall:.1f} s, cpu {cpu:.1f} s, status {status}")


if __name__ == "__main__":
    main()
