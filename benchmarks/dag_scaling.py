"""DAG build time and memory of the workflow for large cohorts (``snakemake -n``).

    .venv/bin/python benchmarks/dag_scaling.py [--subjects 1000 10000] [--profile]

For each cohort size writes a sample sheet of that many subjects that all point to one small
real label map, runs ``snakemake --dry-run`` on it (a fresh working directory, so every job
is pending) under ``/usr/bin/time -v`` and prints wall time, peak memory (max RSS) and the
job counts per rule from Snakemake's job table. CPU time (user + system) is the number to
compare on a shared machine; wall time grows with the machine's load. ``--profile`` also
writes a cProfile of the largest run (``dag_profile.txt``: top functions by cumulative time).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "tests" / "data" / "real" / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz"


def job_table(output: str) -> dict[str, int]:
    """``{rule: count}`` from Snakemake's ``Job stats`` table."""
    table = output.split("Job stats:", 1)[1]
    counts = {}
    for line in table.splitlines()[3:]:
        parts = line.split()
        if len(parts) != 2 or not parts[1].isdigit():
            break
        counts[parts[0]] = int(parts[1])
    return counts


def dry_run(subjects: int, folder: Path, profile_to: Path | None = None) -> dict:
    work = folder / f"cohort-{subjects}"
    work.mkdir()
    rows = "".join(f"sub-{i:06d}\t{SAMPLE}\tspineps\n" for i in range(subjects))
    (work / "samples.tsv").write_text("subject\tsegmentation\tscheme\n" + rows)
    (work / "config.yaml").write_text("samples: samples.tsv\n")
    python = [sys.executable]
    if profile_to is not None:
        python += ["-m", "cProfile", "-o", str(folder / "dag.prof")]
    command = [
        "/usr/bin/time",
        "-v",
        *python,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "--directory",
        str(work),
        "--configfile",
        str(work / "config.yaml"),
        "--dry-run",
        "--quiet",
        "rules",
        "--cores",
        "1",
    ]
    start = time.monotonic()
    result = subprocess.run(command, capture_output=True, text=True)
    wall = time.monotonic() - start
    if result.returncode != 0:
        raise SystemExit(result.stderr[-3000:])
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", result.stderr)[1])
    cpu = sum(
        float(re.search(rf"{kind} time \(seconds\): ([\d.]+)", result.stderr)[1])
        for kind in ("User", "System")
    )
    counts = job_table(result.stdout + result.stderr)
    per_subject = {rule: n / subjects for rule, n in counts.items() if rule != "total" and n >= subjects}
    if profile_to is not None:
        import pstats

        with open(profile_to, "w") as stream:
            pstats.Stats(str(folder / "dag.prof"), stream=stream).sort_stats("cumulative").print_stats(40)
    return {
        "subjects": subjects,
        "jobs": counts.get("total"),
        "jobs_per_subject": round(sum(per_subject.values()), 3),
        "per_rule": counts,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "max_rss_mb": round(rss_kb / 1024),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--subjects", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument(
        "--profile", action="store_true", help="cProfile the largest run into dag_profile.txt"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for subjects in args.subjects:
            profile = Path("dag_profile.txt") if args.profile and subjects == max(args.subjects) else None
            row = dry_run(subjects, Path(tmp), profile)
            print(
                f"{row['subjects']:>6} subjects: {row['jobs']} jobs "
                f"({row['jobs_per_subject']} per subject; {row['per_rule']}), "
                f"snakemake -n {row['wall_s']} s wall, {row['cpu_s']} s CPU, "
                f"max RSS {row['max_rss_mb']} MB",
                flush=True,
            )


if __name__ == "__main__":
    main()
