"""Bad input in one cohort (one Snakemake run): every bad subject fails with a one-line
reason naming subject, file and problem, or its sheet row is rejected; odd but usable input
(a vertebra cut by the field of view, single-voxel noise) succeeds and is recorded; the
other subjects complete; nothing is written outside the results folder; the report (when
the workflow has a report rule) lists every failure, escaped."""

from __future__ import annotations

import faulthandler
import gzip
import html
import json
import os
import re
import signal
import struct
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from cohort_helpers import REPO, assert_nothing_partial, manifests, run_snakemake, write_cohort
from conftest import MRI, edge_counts
from spineflow.io.ply import read_ply
from spineflow.testing.phantom import make_spine_phantom
from spineflow.stage import MANIFEST, atomic_folder, run_isolated, write_json

pytestmark = pytest.mark.workflow

# The report rule exists once workflow/rules/*.smk define it; then the report must list the
# failures. (Switches itself on: no edit needed when the rule lands.)
HAS_REPORT_RULE = any("rule report" in p.read_text() for p in (REPO / "workflow").rglob("*.smk"))

# subject -> (file name, problem words that the one-line error must contain)
FAILING = {
    "not-nifti": ("not-nifti.nii.gz", "not a readable nifti"),
    "truncated": ("truncated.nii.gz", "cannot be read"),
    "four-d": ("four-d.nii.gz", "4-d"),
    "empty": ("empty.nii.gz", "empty mask"),
    "fractional": ("fractional.nii.gz", "not integral"),
    "outside-scheme": ("outside-scheme.nii.gz", "outside the spineps scheme"),
    "zero-spacing": ("zero-spacing.nii.gz", "spacing"),
    "nan-spacing": ("nan-spacing.nii.gz", "spacing"),
    "missing": ("missing.nii.gz", "does not exist"),
    # readable but implausible: fails before meshing, saying what contradicts what
    "swapped-levels": ("swapped-levels.nii.gz", "order: vertebra-7 (c7) centroid"),
    "binary-as-verse": ("binary-as-verse.nii.gz", "volume: vertebra-1 (c1) is"),
}
SUCCEEDING = ("good", "cut-by-fov", "noisy", "binary-levels")
SCHEMES = {"binary-as-verse": ("verse", ""), "binary-levels": ("binary", "L1")}
# unsafe sheet ids -> reason words of the rejection
REJECTED = {
    "dup": "appears 2 times",
    "a/b": "letters, digits",
    "../evil": "'..'",
    "..": "'..'",
    "has space": "letters, digits",
    "<img src=x onerror=alert(1)>": "letters, digits",
    "</script><b>bold</b>": "letters, digits",
}


def save(path: Path, data: np.ndarray, affine: np.ndarray) -> Path:
    nib.save(nib.Nifti1Image(data, affine), str(path))
    return path


def with_pixdim(path: Path, data: np.ndarray, affine: np.ndarray, axis: int, value: float) -> Path:
    """A .nii.gz whose header spacing ``pixdim[axis + 1]`` is ``value`` (0 or NaN), patched
    in the bytes because nibabel refuses to write such a header."""
    plain = path.with_suffix("")  # x.nii
    save(plain, data, affine)
    raw = bytearray(plain.read_bytes())
    struct.pack_into("<f", raw, 76 + 4 * (axis + 1), value)  # NIfTI-1 pixdim[1..3]
    path.write_bytes(gzip.compress(bytes(raw)))
    plain.unlink()
    return path


def make_inputs(folder: Path) -> dict[str, Path]:
    folder.mkdir()
    image = nib.load(str(MRI))
    data = np.asarray(image.dataobj).astype(np.uint8)
    affine = image.affine
    files = {"good": MRI}
    files["not-nifti"] = folder / "not-nifti.nii.gz"
    files["not-nifti"].write_text("subject\tsegmentation\nthis is a sample sheet, not an image\n")
    files["truncated"] = folder / "truncated.nii.gz"
    files["truncated"].write_bytes(MRI.read_bytes()[: MRI.stat().st_size // 2])
    files["four-d"] = save(folder / "four-d.nii.gz", np.stack([data, data], axis=-1), affine)
    files["empty"] = save(folder / "empty.nii.gz", np.zeros_like(data), affine)
    fractional = data.astype(np.float32)
    fractional[data == 6] = 6.5
    files["fractional"] = save(folder / "fractional.nii.gz", fractional, affine)
    outside = data.copy()
    outside[data == 7] = 50
    files["outside-scheme"] = save(folder / "outside-scheme.nii.gz", outside, affine)
    files["zero-spacing"] = with_pixdim(folder / "zero-spacing.nii.gz", data, affine, 0, 0.0)
    files["nan-spacing"] = with_pixdim(folder / "nan-spacing.nii.gz", data, affine, 1, np.nan)
    files["missing"] = folder / "missing.nii.gz"
    # the field of view cuts through vertebrae 5-7 along the first voxel axis
    cut = data[:40].copy()
    files["cut-by-fov"] = save(folder / "cut-by-fov.nii.gz", cut, affine)
    noisy = data.copy()
    for corner in [(0, 51, 0), (67, 51, 66), (67, 0, 0)]:  # isolated single voxels
        assert noisy[corner] == 0
        noisy[corner] = 6
    files["noisy"] = save(folder / "noisy.nii.gz", noisy, affine)
    swapped = data.copy()
    swapped[data == 5], swapped[data == 7] = 7, 5
    files["swapped-levels"] = save(folder / "swapped-levels.nii.gz", swapped, affine)
    vertebrae = ((data > 0) & (data < 100)).astype(np.uint8)
    files["binary-as-verse"] = save(folder / "binary-as-verse.nii.gz", vertebrae, affine)
    phantom = make_spine_phantom((20, 21, 22), (2.0, 2.0, 2.0), "LPS", seed=5)
    bodies = ((phantom.labels > 0) & (phantom.labels < 100)).astype(np.uint8)
    files["binary-levels"] = save(folder / "binary-levels.nii.gz", bodies, phantom.affine)
    for subject in REJECTED:
        files[subject] = MRI
    return files


def tree(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")}


def outside_scripts(text: str) -> str:
    return re.sub(r"<script\b.*?</script>", "", text, flags=re.S | re.I)


def test_bad_inputs_one_cohort(tmp_path):
    files = make_inputs(tmp_path / "inputs")
    work = tmp_path / "work"
    rows = [(s, files[s], *SCHEMES.get(s, ("spineps", ""))) for s in [*SUCCEEDING, *FAILING]]
    rows += [("dup", MRI, "spineps", ""), ("dup", MRI, "spineps", "")]
    rows += [(s, MRI, "spineps", "") for s in REJECTED if s != "dup"]
    # input handling only: the FE stage (tests/test_fe*.py, test_workflow.py) is off here
    write_cohort(
        work,
        rows,
        config="samples: samples.tsv\nfe: {enabled: false}\n",
        header=("subject", "segmentation", "scheme", "first_level"),
    )
    before = tree(tmp_path)

    result = run_snakemake(work, "--cores", "2", limit_s=500)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]

    # nothing written outside the working dir's results/reports/logs and Snakemake's folder
    written = tree(tmp_path) - before
    allowed = ("work/results", "work/reports", "work/logs", "work/.snakemake")
    assert all(p.startswith(allowed) for p in written), sorted(
        p for p in written if not p.startswith(allowed)
    )[:10]
    results = work / "results"
    assert sorted(p.name for p in results.iterdir()) == sorted([*SUCCEEDING, *FAILING])
    assert_nothing_partial(work)

    found = manifests(work)
    for subject, (name, problem) in FAILING.items():
        mesh = found[f"results/{subject}/meshes/raw/manifest.json"]
        error = mesh.get("error") or ""
        assert mesh["status"] == "failed", (subject, mesh)
        assert "\n" not in error and f"subject {subject}:" in error and name in error, error
        assert problem in error.lower(), (subject, error)
        assert not list((results / subject / "meshes" / "raw").glob("*.ply"))
        status = results / subject / "status.json"
        if status.exists():  # the qc stage's per-subject summary carries the same reason
            assert json.loads(status.read_text())["status"] == "failed"
    for subject in SUCCEEDING:
        assert found[f"results/{subject}/meshes/raw/manifest.json"]["status"] == "ok", subject
        assert {m["status"] for k, m in found.items() if k.startswith(f"results/{subject}/")} == {"ok"}, (
            subject
        )

    # a vertebra cut by the field of view: closed, outward mesh, recorded as touching it
    cut = found["results/cut-by-fov/meshes/raw/manifest.json"]["structures"]["vertebra-6"]
    good = found["results/good/meshes/raw/manifest.json"]["structures"]["vertebra-6"]
    assert cut["touches_field_of_view"] and not good["touches_field_of_view"]
    mesh = read_ply(results / "cut-by-fov" / "meshes" / "raw" / "vertebra-6.ply")
    assert edge_counts(mesh.faces) == (0, 0, 0)
    # single-voxel noise: dropped and recorded, the mesh is the clean one
    noisy = found["results/noisy/meshes/raw/manifest.json"]["structures"]["vertebra-6"]
    assert noisy["dropped_components"] == good["dropped_components"] + 3
    assert noisy["dropped_voxels"] == good["dropped_voxels"] + 3
    noisy_mesh = read_ply(results / "noisy" / "meshes" / "raw" / "vertebra-6.ply")
    good_mesh = read_ply(results / "good" / "meshes" / "raw" / "vertebra-6.ply")
    assert len(noisy_mesh.vertices) == len(good_mesh.vertices)
    assert np.allclose(noisy_mesh.vertices.min(0), good_mesh.vertices.min(0), atol=1e-9)
    assert np.allclose(noisy_mesh.vertices.max(0), good_mesh.vertices.max(0), atol=1e-9)

    # a binary mask of three vertebrae named from first_level L1
    assert sorted(p.name for p in (results / "binary-levels" / "meshes" / "raw").glob("*.ply")) == [
        "vertebra-20.ply",
        "vertebra-21.ply",
        "vertebra-22.ply",
    ]

    # rejected sheet rows are warned about with their row and reason
    for subject, reason in REJECTED.items():
        lines = [l for l in log.splitlines() if "rejected" in l and reason in l]
        assert lines, (subject, reason)
    assert len(re.findall(r"sample sheet row \d+ rejected", log)) >= len(REJECTED) + 1

    report = work / "reports" / "cohort_qc.html"
    if HAS_REPORT_RULE:
        text = report.read_text()
        visible = outside_scripts(text)
        for subject, (name, problem) in FAILING.items():
            assert subject in text and name in text, subject
        for subject in REJECTED:
            escaped = (
                html.escape(subject),
                html.escape(subject, quote=False),
                json.dumps(subject)[1:-1].replace("<", "\\u003c").replace(">", "\\u003e"),
                json.dumps(subject)[1:-1].replace("/", "\\/"),
            )
            assert any(e in text for e in escaped), f"{subject!r} not listed (escaped) in report"
        assert "<img src=x onerror" not in visible
        assert "</script><b>bold</b>" not in text


def _abort(folder: str) -> None:
    Path(folder).parent.mkdir(parents=True, exist_ok=True)
    (Path(folder).parent / ".raw.half.tmp").mkdir()  # as a stage killed mid-write leaves it
    faulthandler.disable()  # pytest's traceback dump of the abort is noise here
    os.abort()


def _ok(folder: str) -> None:
    with atomic_folder(folder) as out:
        write_json(out / MANIFEST, {"status": "ok"})


def test_native_crash_is_recorded_not_fatal(tmp_path):
    raw = tmp_path / "results" / "s1" / "meshes" / "raw"
    status = tmp_path / "results" / "s1" / "status.json"
    code = run_isolated(_abort, str(raw), subject="s1", stage="mesh", folders=[raw], status_files=[status])
    assert code == -signal.SIGABRT
    manifest = json.loads((raw / MANIFEST).read_text())
    assert manifest["status"] == "failed"
    assert manifest["error"] == (
        "subject s1: internal error: the mesh stage process killed by signal SIGABRT"
    )
    assert json.loads(status.read_text())["error"] == manifest["error"]
    assert not list(tmp_path.rglob("*.tmp"))
    assert run_isolated(_ok, str(raw), subject="s1", stage="mesh", folders=[raw]) == 0
    assert json.loads((raw / MANIFEST).read_text()) == {"status": "ok"}


def _abort_qc(*args) -> None:
    faulthandler.disable()
    os.abort()


def test_native_crash_in_qc_still_leaves_the_files_the_report_reads(tmp_path, monkeypatch):
    import pandas as pd

    from spineflow import pipeline
    from spineflow.qc import metrics as qc

    subject = tmp_path / "results" / "s1"
    monkeypatch.setattr(pipeline, "qc_subject", _abort_qc)  # the forked child inherits it
    code = pipeline.run_qc_stage(
        "s1", *(subject / "meshes" / v for v in qc.VARIANTS), subject / "qc", subject / "status.json"
    )
    assert code == -signal.SIGABRT
    error = "subject s1: internal error: the qc stage process killed by signal SIGABRT"
    assert json.loads((subject / "qc" / MANIFEST).read_text())["error"] == error
    status = json.loads((subject / "status.json").read_text())
    assert (status["status"], status["stage"], status["error"]) == ("failed", "qc", error)
    metrics = pd.read_csv(subject / "qc" / "metrics.csv")
    assert metrics.empty and list(metrics.columns[:5]) == list(qc.ID_COLUMNS)
    view = json.loads((subject / "qc" / "view.json").read_text())
    assert view["subject"] == "s1" and view["structures"] == []
    assert not list(tmp_path.rglob("*.tmp"))
