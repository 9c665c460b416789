"""A cohort run killed with SIGKILL mid-cohort resumes with the documented commands
(docs/cluster.md: ``--unlock``, then the same command again): it finishes, subjects that had
finished are not recomputed (same inode and mtime of every output file), and nothing is
left half written."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

from cohort_helpers import (
    assert_nothing_partial,
    manifests,
    own_process_tree_gone,
    run_snakemake,
    snakemake_command,
    write_cohort,
)
from conftest import MRI

import pytest

pytestmark = pytest.mark.workflow
SUBJECTS = ["s1", "s2", "s3", "s4"]


def jobs_in_log(log: str) -> dict[int, list[str]]:
    """``{jobid: output paths}`` of every job Snakemake started, from its log."""
    jobs, outputs = {}, None
    for line in log.splitlines():
        if re.match(r"^(local)?rule \w+:", line):
            outputs = []
        elif outputs is not None and line.strip().startswith("output:"):
            outputs = [p.strip() for p in line.split(":", 1)[1].split(",")]
        elif outputs is not None and line.strip().startswith("jobid:"):
            jobs[int(line.split(":", 1)[1])] = outputs
            outputs = None
    return jobs


def finished_jobs(log: str) -> set[int]:
    return {int(n) for n in re.findall(r"Finished jobid: (\d+)", log)}


def file_identities(workdir: Path, outputs: list[str]) -> dict[str, tuple[int, int]]:
    """``{path: (inode, mtime_ns)}`` of every file in or at the given outputs."""
    found = {}
    for output in outputs:
        path = workdir / output
        for file in [path] if path.is_file() else sorted(path.rglob("*")):
            if file.is_file():
                stat = file.stat()
                found[str(file.relative_to(workdir))] = (stat.st_ino, stat.st_mtime_ns)
    return found


def hidden_temporaries(workdir: Path) -> list[Path]:
    return [p for p in (workdir / "results").rglob(".*.tmp")]


def test_sigkill_mid_cohort_then_documented_resume(tmp_path):
    work = tmp_path / "work"
    # cohort machinery only: the FE stage (tests/test_fe.py, test_workflow.py) is off here
    write_cohort(
        work,
        [(subject, MRI, "spineps") for subject in SUBJECTS],
        config="samples: samples.tsv\nfe: {enabled: false}\n",
    )
    log_path = tmp_path / "killed.log"
    with open(log_path, "w") as log_file:
        run = subprocess.Popen(
            snakemake_command(work, "--cores", "1")[4:],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    # kill the whole process group once a subject has finished and another job is writing
    deadline, killed_mid_job = time.monotonic() + 240, False
    try:
        while time.monotonic() < deadline and run.poll() is None:
            if finished_jobs(log_path.read_text()) and hidden_temporaries(work):
                os.killpg(run.pid, signal.SIGKILL)
                killed_mid_job = True
                break
            time.sleep(0.02)
    finally:
        if run.poll() is None and not killed_mid_job:
            os.killpg(run.pid, signal.SIGKILL)
        run.wait(timeout=30)
    assert killed_mid_job, "the run ended before it could be killed mid-job:\n" + log_path.read_text()[-2000:]
    for _ in range(100):  # the group is gone (its job's script process included)
        if own_process_tree_gone(run.pid):
            break
        time.sleep(0.05)
    assert own_process_tree_gone(run.pid)

    killed_log = log_path.read_text()
    started = jobs_in_log(killed_log)
    done = finished_jobs(killed_log) & set(started)
    assert done and set(started) - done, "need one finished job and one killed mid-run"
    assert hidden_temporaries(work), "the killed job left no temporary: not killed mid-write"
    kept = {}
    for jobid in done:
        kept.update(file_identities(work, started[jobid]))
    assert kept
    # what is visible after the kill is complete: every output folder has a valid manifest
    assert all(m["status"] in ("ok", "failed", "skipped") for m in manifests(work).values())

    # the stale lock is not detected by Snakemake 9: the documented resume is --unlock, then rerun
    unlock = run_snakemake(work, "--cores", "1", "--unlock")
    assert unlock.returncode == 0, unlock.stderr[-2000:]
    resumed = run_snakemake(work, "--cores", "1")
    assert resumed.returncode == 0, resumed.stderr[-3000:]

    assert file_identities(work, sorted({o for j in done for o in started[j]})) == kept
    rerun_outputs = {o for outputs in jobs_in_log(resumed.stdout + resumed.stderr).values() for o in outputs}
    for jobid in done:
        assert not set(started[jobid]) & rerun_outputs, f"finished job {jobid} was re-run"
    assert_nothing_partial(work)
    statuses = {name: m["status"] for name, m in manifests(work).items()}
    for subject in SUBJECTS:
        assert statuses[f"results/{subject}/meshes/raw/manifest.json"] == "ok", statuses
        assert len(list((work / "results" / subject / "meshes" / "raw").glob("*.ply"))) == 5
    assert not list((work / ".snakemake" / "incomplete").iterdir())
