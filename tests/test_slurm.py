"""The cohort on a real one-node SLURM cluster (Debian's slurmctld/slurmd/munge on localhost)
through ``snakemake --executor slurm`` gives the same outputs as a local run.

Needs root and apt (CI runs as root on a fresh Debian machine): ``scripts/slurm/up.sh``
installs and starts the cluster, ``scripts/slurm/down.sh`` stops exactly the daemons it
started. Deselect with ``-m "not slurm"`` on a machine where neither is available.
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from cohort_helpers import REPO, assert_nothing_partial, assert_same_outputs, run_snakemake
from spineflow.cli import write_demo_cohort

pytestmark = [pytest.mark.slurm, pytest.mark.workflow]
SCRIPTS = REPO / "scripts" / "slurm"
LOCK = Path("/run/lock/spineflow-slurm.lock")  # one test cluster per machine at a time


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


class Cluster:
    """``scripts/slurm/up.sh`` running in the background (apt + daemons)."""

    def __init__(self, state: Path):
        self.state = state
        self.up = subprocess.Popen(
            ["timeout", "-k", "10", "300", "bash", str(SCRIPTS / "up.sh"), str(state)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.output: str | None = None

    def wait_ready(self) -> None:
        """Block until the node is idle; fail with up.sh's output if it could not start."""
        if self.output is None:
            self.output, _ = self.up.communicate(timeout=330)
        assert self.up.returncode == 0, f"cluster bring-up failed:\n{self.output}"

    def pids(self) -> list[int]:
        listing = self.state / "pids"
        return (
            [int(line.split()[1]) for line in listing.read_text().split("\n") if line.strip()]
            if listing.is_file()
            else []
        )


@pytest.fixture(scope="module")
def slurm_cluster(tmp_path_factory):
    """A one-node cluster coming up in the background while the test runs its local
    reference; every daemon it started is stopped after, by pid."""
    if os.geteuid() != 0:
        pytest.fail(
            "the SLURM test needs root (it installs and starts slurmctld/slurmd/munged); "
            "deselect it with -m 'not slurm'"
        )
    LOCK.parent.mkdir(parents=True, exist_ok=True)
    lock = open(LOCK, "w")
    deadline = time.monotonic() + 600
    while True:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            assert time.monotonic() < deadline, f"{LOCK} held by another SLURM test for 10 min"
            time.sleep(2)
    state = tmp_path_factory.mktemp("slurm-state")
    cluster = Cluster(state)
    pids: list[int] = []
    try:
        yield cluster
    finally:
        if cluster.up.poll() is None:
            try:
                cluster.up.communicate(timeout=330)
            except subprocess.TimeoutExpired:
                cluster.up.kill()
        pids = cluster.pids()
        subprocess.run(
            ["timeout", "-k", "5", "60", "bash", str(SCRIPTS / "down.sh"), str(state)],
            capture_output=True,
            text=True,
            timeout=80,
        )
        lock.close()
        left = [pid for pid in pids if _alive(pid)]
        assert not left, f"daemons still running after down.sh: {left}"
        conf = Path("/etc/slurm/slurm.conf")
        assert not (conf.is_file() and str(state) in conf.read_text()), "slurm.conf left behind"


def test_cohort_on_slurm_equals_local_run(slurm_cluster, tmp_path):
    """The whole demo cohort (5 real samples, 3 synthetic spines) on SLURM and locally."""
    demo = tmp_path / "demo"
    write_demo_cohort(demo)  # one copy of the inputs: manifests name the same paths
    subjects = [line.split("\t")[0] for line in (demo / "samples.tsv").read_text().splitlines()[1:]]
    local, cluster = tmp_path / "local", tmp_path / "slurm"  # same length: same report paths
    for folder in (local, cluster):
        folder.mkdir()
        shutil.copy(demo / "samples.tsv", folder / "samples.tsv")
        shutil.copy(demo / "config.yaml", folder / "config.yaml")
        # executor comparison only: the FE stage (tests/test_fe.py) is off to stay in budget
        with open(folder / "config.yaml", "a") as config:
            config.write("fe: {enabled: false}\n")

    result = run_snakemake(local, "--cores", "2")
    assert result.returncode == 0, result.stderr[-3000:]
    slurm_cluster.wait_ready()
    print(slurm_cluster.output)
    result = run_snakemake(
        cluster,
        "--jobs",
        "3",
        "--slurm-init-seconds-before-status-checks",
        "1",
        "--slurm-status-command",
        "squeue",
        profile="slurm",
        limit_s=400,
    )
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]

    job_ids = re.findall(r"submitted with SLURM jobid (\d+)", log)
    assert len(job_ids) >= 3 * len(subjects), log[-3000:]  # mesh, smooth, qc per subject
    states = subprocess.run(
        ["squeue", "--states=all", "--noheader", "--format=%i %T", "--jobs", ",".join(job_ids)],
        capture_output=True,
        text=True,
        timeout=30,
    ).stdout.split("\n")
    completed = {line.split()[0] for line in states if line.strip().endswith("COMPLETED")}
    assert completed == set(job_ids), states

    count = assert_same_outputs(local, cluster)
    assert count >= 5 * len(subjects)  # every subject's meshes and manifests at least
    for subject in subjects:
        assert list((cluster / "results" / subject / "meshes" / "raw").glob("vertebra-*.ply"))
    assert_nothing_partial(cluster)
