"""Faults a cluster throws, through the documented Snakemake command (issue 16): a full disk
fails the jobs with nothing recorded and a plain rerun completes the cohort; a stray file
or a read-only folder in the output tree fails only that subject; a bad config value is
refused before any job. Mounts (tmpfs, read-only bind mounts) need root, as CI runs."""

from __future__ import annotations

import json
import stat
import subprocess
from contextlib import contextmanager
from pathlib import Path

import pytest

from cohort_helpers import run_snakemake, write_cohort
from conftest import CT, MRI

pytestmark = pytest.mark.workflow

# the faults hit every stage's writes alike; the FE stage (tests/test_fe*.py, test_workflow.py)
# is off here to keep the test run in budget
NO_FE = "samples: samples.tsv\nfe: {enabled: false}\n"


def _mount(*args: str) -> None:
    result = subprocess.run(["mount", *args], capture_output=True, text=True)
    if result.returncode:
        pytest.fail(f"mount {' '.join(args)} failed (these tests run as root): {result.stderr}")


@contextmanager
def tmpfs(path: Path, size: str):
    path.mkdir(parents=True, exist_ok=True)
    _mount("-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(path))
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)


@contextmanager
def read_only(path: Path):
    _mount("--bind", str(path), str(path))
    try:
        _mount("-o", "remount,ro,bind", str(path))
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)


def statuses(work: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in (work / "results").glob("*/status.json")}


def test_full_disk_fails_the_jobs_and_a_plain_rerun_completes(tmp_path):
    work = tmp_path / "work"
    write_cohort(work, [("mri", MRI, "spineps"), ("ct", CT, "spineps")], config=NO_FE)
    with tmpfs(work / "results", "3m"):
        full = run_snakemake(work, "--cores", "2", limit_s=400)
        log = full.stdout + full.stderr
        assert full.returncode != 0, log[-3000:]
        lines = [l for l in log.splitlines() if "No space left on device" in l and "spineflow:" in l]
        assert lines, log[-3000:]
        for line in lines:  # subject, stage, output and problem on one line
            assert "subject " in line and " stage" in line and "results/" in line, line
        # nothing recorded as a subject failure, nothing half written or final-named failed
        assert all(s["status"] == "ok" for s in statuses(work).values()), statuses(work)
        results = work / "results"
        for manifest in results.rglob("manifest.json"):
            assert json.loads(manifest.read_text())["status"] == "ok", manifest
        assert not [p for p in results.rglob("*") if p.name.endswith(".tmp")]
        assert not (work / "reports" / "cohort_qc.html").exists()

        # space freed: the same command redoes exactly what failed
        subprocess.run(["mount", "-o", "remount,size=300m", str(results)], check=True)
        rerun = run_snakemake(work, "--cores", "2", limit_s=400)
        assert rerun.returncode == 0, (rerun.stdout + rerun.stderr)[-3000:]
        assert {k: v["status"] for k, v in statuses(work).items()} == {"mri": "ok", "ct": "ok"}
        assert (work / "reports" / "cohort_qc.html").is_file()
        # outputs follow the umask (022 here): readable by the lab's group
        for path in [results, *results.rglob("*"), *(work / "reports").rglob("*")]:
            mode = stat.S_IMODE(path.stat().st_mode)
            assert mode == (0o755 if path.is_dir() else 0o644), (path, oct(mode))


def test_output_tree_problems_fail_only_that_subject(tmp_path):
    work = tmp_path / "work"
    write_cohort(work, [("good", MRI, "spineps"), ("frozen", CT, "spineps")], config=NO_FE)
    first = run_snakemake(work, "--cores", "2", limit_s=400)
    assert first.returncode == 0, (first.stdout + first.stderr)[-3000:]
    smoothed = work / "results" / "frozen" / "meshes" / "smoothed"
    before = {p.name: p.read_bytes() for p in smoothed.iterdir()}
    assert len(before) > 2
    (work / "results" / "blocked").write_text("a stray file where a subject folder belongs\n")
    write_cohort(
        work, [("good", MRI, "spineps"), ("frozen", CT, "spineps"), ("blocked", MRI, "spineps")], config=NO_FE
    )
    with read_only(smoothed):
        second = run_snakemake(work, "--cores", "2", limit_s=400)
        log = second.stdout + second.stderr
        assert second.returncode == 0, log[-3000:]
        assert "subject blocked not run: " in log and "is a file, not a folder" in log
        assert "subject frozen not run: " in log and "is not writable" in log
        # the finished folder is untouched, the stray file too
        assert {p.name: p.read_bytes() for p in smoothed.iterdir()} == before
    assert (work / "results" / "blocked").read_text().startswith("a stray file")
    report = (work / "reports" / "cohort_qc.html").read_text()
    assert "results/blocked is a file, not a folder" in report
    assert "results/frozen/meshes/smoothed is not writable" in report
    assert statuses(work)["good"]["status"] == "ok"
    assert "good" in report


def test_bad_config_is_refused_before_any_job(tmp_path):
    work = tmp_path / "work"
    write_cohort(
        work,
        [("mri", MRI, "spineps")],
        config="samples: samples.tsv\nmeshing: {min_fragment_fraction: .nan}\n",
    )
    result = run_snakemake(work, "--cores", "1", limit_s=120)
    assert result.returncode != 0
    lines = [
        l
        for l in (result.stdout + result.stderr).splitlines()
        if "config meshing.min_fragment_fraction: must be a finite number, got nan" in l
    ]
    assert lines, (result.stdout + result.stderr)[-2000:]
    assert not (work / "results").exists() and not (work / "reports").exists()
