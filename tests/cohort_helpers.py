"""Helpers for the cohort-operation tests (SLURM, resume, bad inputs): run the workflow in a
working directory, compare result trees, check that nothing is half written."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from spineflow.io.ply import read_ply

REPO = Path(__file__).resolve().parents[1]
PROFILES = REPO / "workflow" / "profiles"
STATUSES = {"ok", "failed", "skipped"}
# Manifest keys / CSV columns allowed to differ between two runs of the same cohort.
VOLATILE = re.compile(r"time|elapsed|duration|seconds|date|host|pid|started|finished", re.I)


def write_cohort(
    folder: Path,
    rows: list[tuple[str, ...]],
    config: str = "samples: samples.tsv\n",
    header: tuple[str, ...] = ("subject", "segmentation", "scheme"),
) -> None:
    """A working directory with ``samples.tsv`` (tab-separated ``rows``) and ``config.yaml``."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["\t".join(header)] + ["\t".join(str(v) for v in row) for row in rows]
    (folder / "samples.tsv").write_text("\n".join(lines) + "\n")
    (folder / "config.yaml").write_text(config)


def snakemake_command(
    workdir: Path, *extra: str, profile: str = "workstation", limit_s: int = 300
) -> list[str]:
    """The documented run command for ``workdir`` under ``timeout -k`` (killed after limit_s)."""
    return [
        "timeout",
        "-k",
        "10",
        str(limit_s),
        sys.executable,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "--directory",
        str(workdir),
        "--configfile",
        str(workdir / "config.yaml"),
        "--profile",
        str(PROFILES / profile),
        *extra,
    ]


def run_snakemake(
    workdir: Path, *extra: str, profile: str = "workstation", limit_s: int = 300
) -> subprocess.CompletedProcess:
    return subprocess.run(
        snakemake_command(workdir, *extra, profile=profile, limit_s=limit_s),
        capture_output=True,
        text=True,
        timeout=limit_s + 30,
        start_new_session=True,
    )


def output_files(root: Path) -> dict[str, Path]:
    """Every file under ``root/results`` and ``root/reports`` except logs, by relative path."""
    files = {}
    for top in ("results", "reports"):
        for path in sorted((root / top).rglob("*")):
            relative = path.relative_to(root).as_posix()
            if path.is_file() and "/logs/" not in relative and not path.name.endswith(".log"):
                files[relative] = path
    return files


def _stable_json(value):
    if isinstance(value, dict):
        return {k: _stable_json(v) for k, v in value.items() if not VOLATILE.search(k)}
    if isinstance(value, list):
        return [_stable_json(v) for v in value]
    return value


def _stable_csv(text: str) -> list[dict]:
    rows = list(csv.DictReader(io.StringIO(text)))
    return [{k: v for k, v in row.items() if k is None or not VOLATILE.search(k)} for row in rows]


def same_content(a: Path, b: Path) -> bool:
    """Equal bytes, or for PLY equal vertices and faces, JSON/CSV equal apart from timings."""
    if a.read_bytes() == b.read_bytes():
        return True
    if a.suffix == ".ply":
        mesh_a, mesh_b = read_ply(a), read_ply(b)
        return np.array_equal(mesh_a.vertices, mesh_b.vertices) and np.array_equal(mesh_a.faces, mesh_b.faces)
    if a.suffix == ".json":
        return _stable_json(json.loads(a.read_text())) == _stable_json(json.loads(b.read_text()))
    if a.suffix == ".csv":
        return _stable_csv(a.read_text()) == _stable_csv(b.read_text())
    if a.suffix == ".html":  # the report embeds its creation time; same size is enough here
        return abs(len(a.read_bytes()) - len(b.read_bytes())) < 200
    return False


def assert_same_outputs(first: Path, second: Path) -> int:
    """Both working dirs hold the same output files with the same content; returns the count."""
    files_a, files_b = output_files(first), output_files(second)
    assert sorted(files_a) == sorted(files_b), (
        f"only in {first}: {sorted(set(files_a) - set(files_b))[:10]}; "
        f"only in {second}: {sorted(set(files_b) - set(files_a))[:10]}"
    )
    different = [name for name in files_a if not same_content(files_a[name], files_b[name])]
    assert not different, f"outputs differ between {first} and {second}: {different[:10]}"
    return len(files_a)


def manifests(root: Path) -> dict[str, dict]:
    """Every ``manifest.json`` under ``root/results`` parsed (fails on invalid JSON)."""
    found = {}
    for path in sorted((root / "results").rglob("manifest.json")):
        text = path.read_text()
        try:
            found[path.relative_to(root).as_posix()] = json.loads(text)
        except json.JSONDecodeError as error:
            raise AssertionError(f"{path} is not valid JSON ({error}): {text[:200]!r}") from None
    return found


def assert_nothing_partial(root: Path) -> None:
    """No temporary or half-written file or folder anywhere under ``root``; manifests valid."""
    leftovers = [
        p
        for p in root.rglob("*")
        if p.name.endswith(".tmp") or ".tmp." in p.name or p.name.endswith(".partial")
    ]
    assert not leftovers, f"partial files left: {leftovers[:10]}"
    for name, manifest in manifests(root).items():
        assert manifest.get("status") in STATUSES, f"{name}: status {manifest.get('status')!r}"
    for folder in (root / "results").glob("*/*/*"):
        if folder.is_dir() and folder.parent.name == "meshes":
            assert (folder / "manifest.json").is_file(), f"{folder} has no manifest: half written"


def own_process_tree_gone(pid: int) -> bool:
    """True when no process of session ``pid`` (a start_new_session child) is left."""
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if os.getsid(int(proc.name)) == pid:
                    return False
            except (ProcessLookupError, PermissionError):
                continue
    return True
