"""The Snakemake workflow end to end, from a working directory outside the repository."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cohort_helpers import write_cohort
from conftest import MRI, VERSE014

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.workflow


def snakemake(workdir: Path, *extra: str) -> subprocess.CompletedProcess:
    """The README's plain command (no profile) for ``workdir``."""
    command = [
        sys.executable,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "--directory",
        str(workdir),
        "--configfile",
        str(workdir / "config.yaml"),
        "--cores",
        "2",
        "--keep-going",
        *extra,
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


def test_cohort_with_bad_subject_runs_from_any_directory(tmp_path):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    shutil.copy(MRI, inputs / "mri.nii.gz")
    (inputs / "broken.nii.gz").write_bytes(b"\x1f\x8b\x08 truncated")
    work = tmp_path / "work"
    write_cohort(
        work,
        [
            ("mri", "../inputs/mri.nii.gz", "spineps"),
            ("verse", VERSE014, "verse"),
            ("broken", "../inputs/broken.nii.gz", "spineps"),
            ("missing", "../inputs/nothing.nii.gz", "spineps"),
            ("../escape", "../inputs/mri.nii.gz", "spineps"),
        ],
    )
    (work / "samples.tsv").rename(work / "sheet.tsv")
    (work / "config.yaml").write_text("samples: sheet.tsv\n")
    result = snakemake(work)
    assert result.returncode == 0, result.stderr[-3000:]
    raw = work / "results" / "mri" / "meshes" / "raw"
    assert sorted(p.name for p in raw.glob("*.ply")) == [
        "disc-105.ply",
        "disc-106.ply",
        "vertebra-5.ply",
        "vertebra-6.ply",
        "vertebra-7.ply",
    ]
    assert len(list((work / "results" / "verse" / "meshes" / "raw").glob("vertebra-*.ply"))) == 5
    broken = json.loads((work / "results" / "broken" / "meshes" / "raw" / "manifest.json").read_text())
    assert broken["status"] == "failed"
    assert "broken" in broken["error"] and "broken.nii.gz" in broken["error"]
    missing = json.loads((work / "results" / "missing" / "meshes" / "raw" / "manifest.json").read_text())
    assert missing["status"] == "failed" and "does not exist" in missing["error"]
    assert "rejected" in result.stderr and "'..'" in result.stderr
    assert not (tmp_path / "escape").exists() and not (work / "escape").exists()
    # the FE stage ran by default: a model for the MRI, its QC in metrics.csv and the report
    fe = work / "results" / "mri" / "fe"
    assert json.loads((fe / "manifest.json").read_text())["status"] == "ok"
    assert all((fe / name).stat().st_size > 0 for name in ("mesh.inp", "model.inp", "mesh.vtu"))
    import pandas as pd

    metrics = pd.read_csv(work / "results" / "mri" / "qc" / "metrics.csv")
    smoothed = metrics[metrics["variant"] == "smoothed"]
    assert (smoothed["fe_tets"] > 0).all() and (smoothed["fe_inverted"] == 0).all()
    cohort = pd.read_csv(work / "reports" / "cohort_metrics.csv")
    cohort_smoothed = cohort[(cohort["subject"] == "mri") & (cohort["variant"] == "smoothed")]
    assert (
        cohort_smoothed.set_index("structure")["fe_tets"].to_dict()
        == smoothed.set_index("structure")["fe_tets"].to_dict()
    )
    # VerSe has no discs: a mesh, but no stack to compress
    verse_fe = json.loads((work / "results" / "verse" / "fe" / "manifest.json").read_text())
    assert verse_fe["status"] == "ok" and verse_fe["model"]["load_case"].startswith("no model.inp")
    # nothing half written anywhere
    assert not list(work.rglob("*.tmp"))
    # the cohort report lists the failures; Snakemake's own report embeds it
    html = (work / "reports" / "cohort_qc.html").read_text()
    assert "broken" in html and "does not exist" in html
    assert 'id="fe-models"' in html
    # fe: {enabled: false} takes the stage out of the DAG
    (work / "config.yaml").write_text("samples: sheet.tsv\nfe: {enabled: false}\n")
    dry = snakemake(work, "--dry-run", "--forceall")
    assert dry.returncode == 0 and "rule fe:" not in dry.stdout + dry.stderr
    assert "rule smooth:" in dry.stdout + dry.stderr
    (work / "config.yaml").write_text("samples: sheet.tsv\n")
    report = snakemake(work, "--report", "snakemake-report.zip")
    assert report.returncode == 0, report.stderr[-2000:]
    import zipfile

    with zipfile.ZipFile(work / "snakemake-report.zip") as archive:
        assert any(name.endswith("cohort_qc.html") for name in archive.namelist())


@pytest.mark.parametrize(
    "line, message",
    [
        ("smoothnig: 3", "'smoothnig' was unexpected"),
        ("endplates: discs", "config endplates: 'discs' is not one of"),
        ("smoothing: {preset: papr}", "unknown preset 'papr'"),
    ],
)
def test_bad_config_is_a_clear_error(tmp_path, line, message):
    work = tmp_path / "work"
    write_cohort(work, [("mri", MRI, "spineps")], f"samples: samples.tsv\n{line}\n")
    result = snakemake(work, "-n")
    assert result.returncode != 0
    assert message in result.stdout + result.stderr
