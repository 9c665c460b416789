"""Run CalculiX (``ccx``, Debian package ``calculix-ccx``) on a deck and read its results."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_NUMBER = r"[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?"


@dataclass
class SolverResult:
    """What one ccx run gave.

    Attributes
    ----------
    finished : ccx printed "Job finished" and no "*ERROR".
    reaction : (3,) total reaction force (N) of node set FIXED.
    displacements : (k, 3) displacement (mm) of the nodes of set LOADED.
    log : ccx's standard output and error.
    """

    finished: bool
    reaction: np.ndarray
    displacements: np.ndarray
    log: str


def ccx_executable() -> str | None:
    """Path of ``ccx`` (or ``ccx_2.20``), or None when CalculiX is not installed."""
    for name in ("ccx", "ccx_2.20"):
        found = shutil.which(name)
        if found:
            return found
    return None


def read_dat(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(total force of the first ``total force`` block (3,), displacements (k, 3)) from a
    ccx .dat file written by the requests of :func:`spineflow.fe.writers.model_inp_text`."""
    text = Path(path).read_text()
    reaction = np.full(3, np.nan)
    displacements = []
    block = None
    for line in text.splitlines():
        lower = line.strip().lower()
        if lower.startswith("total force"):
            block = "force"
            continue
        if lower.startswith("displacements"):
            block = "u"
            continue
        numbers = re.findall(_NUMBER, line)
        if not numbers:
            continue
        if block == "force" and len(numbers) == 3:
            reaction = np.array([float(x) for x in numbers])
            block = None
        elif block == "u" and len(numbers) == 4:
            displacements.append([float(x) for x in numbers[1:]])
    return reaction, np.array(displacements).reshape(-1, 3)


def run_ccx(deck: str | os.PathLike, timeout_s: float = 600, threads: int = 1) -> SolverResult:
    """Solve ``deck`` (``JOB.inp``) with ccx in its folder; read ``JOB.dat``."""
    executable = ccx_executable()
    if executable is None:
        raise FileNotFoundError("CalculiX ccx is not installed (apt-get install calculix-ccx)")
    deck = Path(deck)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), CCX_NPROC_EQUATION_SOLVER=str(threads))
    process = subprocess.run(
        [executable, "-i", deck.stem],
        cwd=deck.parent,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    log = process.stdout + process.stderr
    finished = process.returncode == 0 and "Job finished" in log and "*ERROR" not in log
    dat = deck.with_suffix(".dat")
    if dat.is_file():
        reaction, displacements = read_dat(dat)
    else:
        reaction, displacements = np.full(3, np.nan), np.zeros((0, 3))
    return SolverResult(finished, reaction, displacements, log)
