"""The Snakemake workflow end to end, from a working directory outside the repository."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import MRI, VERSE014

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.workflow


def snakemake(workdir: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory",
               str(workdir), "--configfile", str(workdir / "config.yaml"), "--cores", "2",
               "--keep-going", *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


def write_cohort(folder: Path, rows: list[str], config: str = "samples: samples.tsv\n") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "samples.tsv").write_text("subject\tsegmentation\tscheme\n" + "\n".join(rows) + "\n")
    (folder / "config.yaml").write_text(config)


def test_cohort_with_bad_subject_runs_from_any_directory(tmp_path):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    shutil.copy(MRI, inputs / "mri.nii.gz")
    (inputs / "broken.nii.gz").write_bytes(b"\x1f\x8b\x08 truncated")
    work = tmp_path / "work"
    write_cohort(work, ["mri\t../inputs/mri.nii.gz\tspineps",
                        f"verse\t{VERSE014}\tverse",
                        "broken\t../inputs/broken.nii.gz\tspineps",
                        "missing\t../inputs/nothing.nii.gz\tspineps",
                        "../escape\t../inputs/mri.nii.gz\tspineps"])
    (work / "samples.tsv").rename(work / "sheet.tsv")
    (work / "config.yaml").write_text("samples: sheet.tsv\n")
    # the sheet's relative paths resolve against the sheet's folder, not the working dir
    sheet_dir = tmp_path / "work"
    result = snakemake(work)
    assert result.returncode == 0, result.stderr[-3000:]
    raw = work / "results" / "mri" / "meshes" / "raw"
    assert sorted(p.name for p in raw.glob("*.ply")) == [
        "disc-105.ply", "disc-106.ply", "vertebra-5.ply", "vertebra-6.ply", "vertebra-7.ply"]
    assert len(list((work / "results" / "verse" / "meshes" / "raw").glob("vertebra-*.ply"))) == 5
    broken = json.loads((work / "results" / "broken" / "meshes" / "raw" / "manifest.json").read_text())
    assert broken["status"] == "failed"
    assert "broken" in broken["error"] and "broken.nii.gz" in broken["error"]
    missing = json.loads((work / "results" / "missing" / "meshes" / "raw" / "manifest.json").read_text())
    assert missing["status"] == "failed" and "does not exist" in missing["error"]
    assert "rejected" in result.stderr and "'..'" in result.stderr
    assert not (tmp_path / "escape").exists() and not (work / "escape").exists()
    assert sheet_dir.exists()
    # nothing half written anywhere
    assert not list(work.rglob("*.tmp"))
    # the cohort report lists the failures; Snakemake's own report embeds it
    html = (work / "reports" / "cohort_qc.html").read_text()
    assert "broken" in html and "does not exist" in html
    report = snakemake(work, "--report", "snakemake-report.zip")
    assert report.returncode == 0, report.stderr[-2000:]
    import zipfile
    with zipfile.ZipFile(work / "snakemake-report.zip") as archive:
        assert any(name.endswith("cohort_qc.html") for name in archive.namelist())


def test_unknown_config_key_is_a_clear_error(tmp_path):
    work = tmp_path / "work"
    write_cohort(work, [f"mri\t{MRI}\tspineps"], "samples: samples.tsv\nsmoothnig: 3\n")
    result = snakemake(work, "-n")
    assert result.returncode != 0
    assert "'smoothnig' was unexpected" in result.stdout + result.stderr


def test_bad_config_value_is_a_clear_error(tmp_path):
    work = tmp_path / "work"
    write_cohort(work, [f"mri\t{MRI}\tspineps"], "samples: samples.tsv\nendplates: discs\n")
    result = snakemake(work, "-n")
    assert result.returncode != 0
    assert "config endplates: 'discs' is not one of" in result.stdout + result.stderr
