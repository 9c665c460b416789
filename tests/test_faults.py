"""Faults a cluster throws, at the level of one stage (issue 16): failure classes, interrupts,
header sanity, non-finite QC metrics, config bounds, odd segmentation paths, duplicate sheet
rows, umask-following permissions and the single atomic-write helper."""

from __future__ import annotations

import errno
import gzip
import json
import os
import re
import signal
import stat
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import nibabel as nib
import numpy as np
import pandas as pd
import pytest

from conftest import MRI
from spineflow.io import atomic
from spineflow.qc import metrics as qc
from spineflow.config import ConfigError, workflow_config
from spineflow.io.labels import SubjectInputError, read_nifti
from spineflow.pipeline import cohort_report, mesh_subject, qc_subject, smooth_subject
from spineflow.stage import (
    MANIFEST,
    EnvironmentFailure,
    atomic_folder,
    failure_class,
    run_isolated,
    write_json,
)

REPO = Path(__file__).resolve().parents[1]


# --- 1. failure classes ---------------------------------------------------------------------


def _write_then(folder: str, problem: str) -> None:
    """A stage that writes part of its folder, then meets ``problem``."""
    with atomic_folder(folder) as out:
        (out / "vertebra-5.ply").write_bytes(b"half")
        if problem == "enospc":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # a write() without a name
        if problem == "eio":
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(out / "vertebra-6.ply"))
        if problem == "memory":
            raise MemoryError()
        if problem == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
        write_json(out / MANIFEST, {"status": "ok"})


def _leftovers(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*"))


@pytest.mark.parametrize(
    "problem, words",
    [
        ("enospc", ["No space left on device", "while writing", "meshes/raw"]),
        ("eio", ["Input/output error", "meshes/raw/vertebra-6.ply"]),
        ("memory", ["out of memory"]),
        ("sigkill", ["killed by signal SIGKILL"]),
    ],
)
def test_environmental_failure_fails_the_job_and_records_nothing(tmp_path, problem, words):
    raw = tmp_path / "results" / "s1" / "meshes" / "raw"
    status = tmp_path / "results" / "s1" / "status.json"
    with pytest.raises(EnvironmentFailure) as caught:
        run_isolated(
            _write_then, str(raw), problem, subject="s1", stage="mesh", folders=[raw], status_files=[status]
        )
    message = str(caught.value)
    assert "\n" not in message and message.startswith("subject s1:"), message
    assert all(w in message for w in words), message
    assert ".tmp" not in message  # the output is named, not its temporary
    # nothing final-named, nothing recorded as a subject failure
    assert not raw.exists() and not status.exists()
    if problem != "sigkill":  # a killed process cannot clean up: a hidden temporary is left
        assert _leftovers(tmp_path / "results") == ["s1", "s1/meshes"]
    # a plain rerun does the subject again, and clears what the killed attempt left
    assert run_isolated(_write_then, str(raw), "none", subject="s1", stage="mesh", folders=[raw]) == 0
    assert json.loads((raw / MANIFEST).read_text()) == {"status": "ok"}
    assert _leftovers(tmp_path / "results" / "s1" / "meshes") == [
        "raw",
        "raw/manifest.json",
        "raw/vertebra-5.ply",
    ]


def _input_problem(folder: str) -> None:
    mesh_subject("s2", folder + "-missing.nii.gz", folder)


def _internal_bug(folder: str) -> None:
    manifest = {"subject": "s3", "stage": "mesh", "status": "ok"}
    from spineflow.stage import recorded_failure

    with atomic_folder(folder) as out:
        with recorded_failure(manifest, "s3", "mesh"):
            np.zeros(3) + "text"  # a bug: UFuncTypeError
        write_json(out / MANIFEST, manifest)


def test_input_and_internal_failures_are_recorded_and_the_job_succeeds(tmp_path):
    raw = tmp_path / "s2" / "raw"
    assert run_isolated(_input_problem, str(raw), subject="s2", stage="mesh", folders=[raw]) == 0
    manifest = json.loads((raw / MANIFEST).read_text())
    assert manifest["status"] == "failed" and manifest["failure_class"] == "input"
    assert manifest["error"] == f"subject s2: {raw}-missing.nii.gz: file does not exist"
    raw = tmp_path / "s3" / "raw"
    assert run_isolated(_internal_bug, str(raw), subject="s3", stage="mesh", folders=[raw]) == 0
    manifest = json.loads((raw / MANIFEST).read_text())
    assert manifest["failure_class"] == "internal"
    assert re.fullmatch(r"subject s3: mesh stage: internal error \(\w*TypeError\): .+", manifest["error"]), (
        manifest["error"]
    )


def test_failure_class_of_wrapped_errors():
    try:
        try:
            raise OSError(errno.EIO, "Input/output error")
        except OSError as error:
            raise RuntimeError("library wrapped it") from error
    except RuntimeError as wrapped:
        assert failure_class(wrapped) == "environment"
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("open3d: initialisation interrupted") from None
    except ImportError as error:
        assert failure_class(error) == "environment"
    assert failure_class(SubjectInputError("s", "f.nii", "bad")) == "input"
    assert failure_class(ValueError("a bug")) == "internal"
    assert failure_class(MemoryError()) == "environment"


INTERRUPT_SCRIPT = textwrap.dedent("""
    import os, signal, sys, threading, time
    from spineflow.stage import EnvironmentFailure, atomic_folder, recorded_failure, run_isolated
    from spineflow.stage import write_json

    def stage(folder, status):
        # as a SIGINT (Ctrl-C) inside a C extension's import shows up: as another exception
        manifest = {"status": "ok"}
        with atomic_folder(folder) as out:
            with recorded_failure(manifest, "s1", "smooth"):
                if mode == "ctrl-c-in-import":
                    threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
                    try:
                        import open3d        # noqa: F401 (fresh interpreter: ~1 s)
                        time.sleep(5)
                    except KeyboardInterrupt:
                        raise ImportError("initialisation of open3d interrupted") from None
                else:
                    print("started", flush=True)
                    time.sleep(30)
            write_json(out / "manifest.json", manifest)
            write_json(status, manifest)

    mode, folder, status = sys.argv[1:4]
    try:
        run_isolated(stage, folder, status, subject="s1", stage="smooth", folders=[folder],
                     status_files=[status])
    except EnvironmentFailure as error:
        sys.exit(f"spineflow: {error}")
    print("recorded")
""")


@pytest.mark.parametrize("mode", ["ctrl-c-in-import", "sigterm-from-scheduler"])
def test_interrupts_are_never_recorded_as_subject_failures(tmp_path, mode):
    folder, status = tmp_path / "smoothed", tmp_path / "status.json"
    command = [sys.executable, "-c", INTERRUPT_SCRIPT, mode, str(folder), str(status)]
    if mode == "ctrl-c-in-import":
        result = subprocess.run(command, capture_output=True, text=True, timeout=120)
        expected = "interrupted by SIGINT"
    else:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert process.stdout.readline().strip() == "started"
        process.send_signal(signal.SIGTERM)  # as scancel / a preemption does
        out, err = process.communicate(timeout=60)
        result = subprocess.CompletedProcess(command, process.returncode, out, err)
        expected = "interrupted by SIGTERM"
    assert result.returncode != 0, result.stdout + result.stderr
    assert expected in result.stderr and "subject s1" in result.stderr, result.stderr
    assert "recorded" not in result.stdout
    assert not folder.exists() and not status.exists()
    assert not list(tmp_path.glob(".*.tmp"))


# --- 2. output tree: never empty a finished folder before its replacement is complete --------


def test_atomic_folder_keeps_a_finished_folder_it_cannot_replace(tmp_path):
    final = tmp_path / "smoothed"
    with atomic_folder(final) as out:
        (out / "vertebra-5.ply").write_text("finished")
    subprocess.run(["mount", "--bind", str(final), str(final)], check=True)
    try:
        if subprocess.run(["mount", "-o", "remount,ro,bind", str(final)]).returncode:
            pytest.fail("cannot make a read-only bind mount (the tests run as root)")
        with pytest.raises(OSError):
            with atomic_folder(final) as out:
                (out / "vertebra-5.ply").write_text("new")
        assert (final / "vertebra-5.ply").read_text() == "finished"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["smoothed"]
    finally:
        subprocess.run(["umount", str(final)], check=True)
    # a file where the folder belongs is never moved away or deleted
    stray = tmp_path / "raw"
    stray.write_text("someone's notes")
    with pytest.raises(NotADirectoryError, match="is a file, not a folder"):
        with atomic_folder(stray):
            pass
    assert stray.read_text() == "someone's notes"
    # replacing a finished folder swaps it in complete
    with atomic_folder(final) as out:
        (out / "vertebra-6.ply").write_text("new")
    assert sorted(p.name for p in final.iterdir()) == ["vertebra-6.ply"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw", "smoothed"]


# --- 3. permissions follow the umask; one atomic-write helper --------------------------------


def _modes(root: Path) -> dict[str, set[int]]:
    modes: dict[str, set[int]] = {"files": set(), "folders": set()}
    for path in [root, *root.rglob("*")]:
        kind = "folders" if path.is_dir() else "files"
        modes[kind].add(stat.S_IMODE(path.stat().st_mode))
    return modes


@pytest.mark.parametrize("mask, file_mode, folder_mode", [(0o022, 0o644, 0o755), (0o027, 0o640, 0o750)])
def test_outputs_follow_the_umask(tmp_path, mask, file_mode, folder_mode):
    config = workflow_config({"samples": "none.tsv"}, REPO)
    previous = os.umask(mask)
    try:
        results = tmp_path / "results"
        subject = results / "mri"
        assert mesh_subject("mri", MRI, subject / "meshes" / "raw", "spineps", None, config)["status"] == "ok"
        if mask == 0o022:  # the whole chain once; the other umask on the first stage
            meshes = subject / "meshes"
            smooth_subject(
                "mri",
                meshes / "raw",
                meshes / "smoothed",
                meshes / "conventional",
                subject / "interfaces",
                config,
            )
            assert (
                qc_subject(
                    "mri",
                    meshes / "raw",
                    meshes / "smoothed",
                    meshes / "conventional",
                    subject / "qc",
                    subject / "status.json",
                    config,
                )["status"]
                == "ok"
            )
            cohort_report(
                ["mri"],
                [subject / "status.json"],
                [subject / "qc" / "metrics.csv"],
                [subject / "qc" / "view.json"],
                tmp_path / "reports" / "cohort_qc.html",
                tmp_path / "reports" / "cohort_metrics.csv",
                [],
                config,
                results,
            )
    finally:
        os.umask(previous)
    for root in (results, tmp_path / "reports") if mask == 0o022 else (results,):
        modes = _modes(root)
        assert modes == {"files": {file_mode}, "folders": {folder_mode}}, (root, modes)
    folders = ("raw", "smoothed", "conventional") if mask == 0o022 else ("raw",)
    assert all(list((results / "mri" / "meshes" / f).glob("*.ply")) for f in folders)


def test_one_atomic_write_helper():
    """No module but spineflow.io.atomic creates temporaries or renames into place."""
    offenders = []
    for path in (REPO / "src" / "spineflow").rglob("*.py"):
        if path.name == "atomic.py":
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if re.search(r"\b(mkstemp|mkdtemp|os\.replace|os\.rename|os\.chmod)\s*\(", code):
                offenders.append(f"{path.relative_to(REPO)}:{number}: {line.strip()}")
    assert not offenders, offenders


def test_atomic_writes_are_byte_exact(tmp_path):
    data = {"b": [1.5, None], "a": "é"}
    write_json(tmp_path / "x.json", data)
    assert (tmp_path / "x.json").read_bytes() == (json.dumps(data, indent=1, sort_keys=True) + "\n").encode()
    atomic.write_text(tmp_path / "y.txt", "one\r\ntwo\n")
    assert (tmp_path / "y.txt").read_bytes() == b"one\r\ntwo\n"
    with pytest.raises(RuntimeError):
        with atomic.atomic_file(tmp_path / "y.txt") as temporary:
            temporary.write_text("half")
            raise RuntimeError("killed")
    assert (tmp_path / "y.txt").read_bytes() == b"one\r\ntwo\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json", "y.txt"]


# --- 4. header sanity; non-finite QC metrics -------------------------------------------------


def _patched_sform(path: Path, scale: float) -> Path:
    """The MRI sample with its sform rows (srow_x/y/z, NIfTI-1 bytes 280-327) scaled by
    ``scale`` and pixdim left at 1.5 mm."""
    raw = bytearray(gzip.decompress(MRI.read_bytes()))
    for offset in (280, 296, 312):
        row = struct.unpack_from("<4f", raw, offset)
        struct.pack_into("<4f", raw, offset, *(v * scale for v in row[:3]), row[3])
    path.write_bytes(gzip.compress(bytes(raw)))
    return path


def test_absurd_or_inconsistent_voxel_sizes_fail_the_subject(tmp_path):
    assert nib.load(str(MRI)).header["sform_code"] > 0
    huge = _patched_sform(tmp_path / "huge.nii.gz", 1e30)
    with pytest.raises(
        SubjectInputError,
        match=r"voxel size from the affine \[1\.5e\+30.* "
        r"is outside 0\.01-50 mm",
    ):
        read_nifti(huge, "s1")
    double = _patched_sform(tmp_path / "double.nii.gz", 2.0)
    with pytest.raises(
        SubjectInputError,
        match=r"\[3\.0, 3\.0, 3\.0\] mm disagrees with the "
        r"header's pixdim \[1\.5, 1\.5, 1\.5\]",
    ):
        read_nifti(double, "s1")
    manifest = mesh_subject("s1", huge, tmp_path / "raw")
    assert manifest["status"] == "failed" and manifest["failure_class"] == "input"
    assert "huge.nii.gz" in manifest["error"] and not list((tmp_path / "raw").glob("*.ply"))
    # within the tolerance (float32 rounding, 0.5 %): accepted
    read_nifti(_patched_sform(tmp_path / "close.nii.gz", 1.005), "s1")


def test_non_finite_metric_fails_its_rule():
    frame = pd.DataFrame(
        [
            {
                "structure": "vertebra-20",
                "variant": "smoothed",
                "max_distance_to_raw_mm": np.inf,
                "volume_change_pct": 0.1,
                "interface_max_gap_mm": np.nan,
            },
            {
                "structure": "vertebra-21",
                "variant": "smoothed",
                "max_distance_to_raw_mm": 0.3,
                "volume_change_pct": np.nan,
                "interface_max_gap_mm": np.nan,
            },
            {
                "structure": "vertebra-22",
                "variant": "smoothed",
                "max_distance_to_raw_mm": 0.3,
                "volume_change_pct": 0.1,
                "interface_max_gap_mm": np.nan,
            },
            {
                "structure": "vertebra-22",
                "variant": "raw",
                "max_distance_to_raw_mm": np.nan,
                "volume_change_pct": np.nan,
                "interface_max_gap_mm": np.nan,
            },
        ]
    )
    flagged = qc.flag_rows(frame)
    assert flagged["flag"].tolist() == ["fail", "fail", "ok", "ok"]
    assert flagged["flag_reason"][0] == "max_distance_to_raw_mm=inf not finite (fail)"
    assert flagged["flag_reason"][1] == "volume_change_pct=nan not finite (fail)"


# --- 5. config: typed, bounded, finite, refused naming the key -------------------------------


@pytest.mark.parametrize(
    "change, key, words",
    [
        (
            {"qc": {"thresholds": {"volume_change_pct": {"fail_above": "five"}}}},
            "qc.thresholds.volume_change_pct.fail_above",
            "not of type 'number'",
        ),
        (
            {"qc": {"thresholds": {"max_distance_to_raw_mm": {"fail_above": float("inf")}}}},
            "qc.thresholds.max_distance_to_raw_mm.fail_above",
            "finite number, got inf",
        ),
        (
            {"qc": {"thresholds": {"volume_change_pct": {"variants": ["smooth"]}}}},
            "qc.thresholds.volume_change_pct.variants.0",
            "is not one of",
        ),
        (
            {"meshing": {"min_fragment_fraction": float("nan")}},
            "meshing.min_fragment_fraction",
            "finite number, got nan",
        ),
        ({"meshing": {"min_fragment_fraction": 1.5}}, "meshing.min_fragment_fraction", "maximum"),
        ({"meshing": {"min_structure_voxels": 0}}, "meshing.min_structure_voxels", "minimum"),
        (
            {"smoothing": {"presets": {"default": {"bound_voxels": float("nan")}}}},
            "smoothing.presets.default.bound_voxels",
            "finite number, got nan",
        ),
        (
            {"smoothing": {"presets": {"default": {"fairing_passes": 0}}}},
            "smoothing.presets.default.fairing_passes",
            "less than the minimum of 1",
        ),
        (
            {"smoothing": {"presets": {"paper": {"taubin_iterations": 10**9}}}},
            "smoothing.presets.paper.taubin_iterations",
            "greater than the maximum",
        ),
        (
            {"discs": {"presets": {"default": {"dilation": -0.5}}}},
            "discs.presets.default.dilation",
            "minimum",
        ),
        (
            {"discs": {"presets": {"paper": {"taubin_lambda": float("-inf")}}}},
            "discs.presets.paper.taubin_lambda",
            "finite number, got -inf",
        ),
        ({"qc": {"view_faces_per_structure": 2.5}}, "qc.view_faces_per_structure", "integer"),
    ],
)
def test_bad_config_values_are_refused_naming_the_key(change, key, words):
    with pytest.raises(ConfigError) as caught:
        workflow_config({"samples": "s.tsv", **change}, REPO)
    message = str(caught.value)
    assert "\n" not in message and f"config {key}: " in message and words in message, message


# --- 7. the smaller items ----------------------------------------------------------------------


def test_odd_segmentation_paths_get_precise_messages(tmp_path):
    folder = tmp_path / "a-folder.nii.gz"
    folder.mkdir()
    fifo = tmp_path / "pipe.nii.gz"
    os.mkfifo(fifo)
    loop = tmp_path / "loop.nii.gz"
    loop.symlink_to(loop)
    dangling = tmp_path / "dangling.nii.gz"
    dangling.symlink_to(tmp_path / "gone.nii.gz")
    linked_folder = tmp_path / "to-folder.nii.gz"
    linked_folder.symlink_to(folder)
    cases = {
        folder: "is a directory, not a NIfTI file",
        fifo: "is a named pipe (FIFO), not a NIfTI file",
        loop: "symbolic link loop (the link resolves to itself)",
        dangling: f"dangling symbolic link (to {tmp_path / 'gone.nii.gz'}, which does not exist)",
        linked_folder: "is a directory (through a symbolic link), not a NIfTI file",
        tmp_path / "missing.nii.gz": "file does not exist",
    }
    for path, problem in cases.items():
        with pytest.raises(SubjectInputError) as caught:
            read_nifti(path, "s1")
        assert str(caught.value) == f"subject s1: {path}: {problem}"


def test_duplicate_subject_rows_are_each_listed(tmp_path):
    from spineflow.io.samples import read_sample_sheet

    sheet = tmp_path / "samples.tsv"
    sheet.write_text(f"subject\tsegmentation\ndup\t{MRI}\nok\t{MRI}\ndup\t{MRI}\n")
    samples, rejected = read_sample_sheet(sheet)
    assert [s.subject for s in samples] == ["ok"]
    assert [(r.row, r.subject) for r in rejected] == [(2, "dup"), (4, "dup")]
    rows = [{"subject": r.subject, "row": r.row, "reason": r.reason} for r in rejected]
    html_path, csv_path = tmp_path / "report.html", tmp_path / "metrics.csv"
    cohort_report([], [], [], [], html_path, csv_path, rows)
    text = html_path.read_text()
    for row in (2, 4):
        assert f"dup (sample sheet row {row})" in text
        assert f"sample sheet row {row}: subject id 'dup' appears 2 times" in text.replace(
            "&#x27;", "'"
        ).replace("&#39;", "'")
