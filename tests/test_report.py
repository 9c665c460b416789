"""The cohort report's HTML, CSV and embedded data on a tiny synthetic results folder."""

from __future__ import annotations

import base64
import hashlib
import html
import json
import re

import numpy as np
import pandas as pd
import pytest

from spineflow.qc import metrics as qc
from spineflow.pipeline import qc_subject
from spineflow.qc.subject import subject_mesh_folders, write_empty_qc, write_subject_qc
from spineflow.report import build_cohort_report, find_subject_files, json_for_script
from spineflow.stage import MANIFEST, write_json
from spineflow.testing.report_sample import sample_meshes, write_sample_results, write_status
from spineflow.qc.view import cluster_decimate

EVIL = "<script>alert(1)</script>"


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    write_sample_results(root / "results", failed={"bad": EVIL}, qc=True)
    html_path, csv_path = root / "reports" / "cohort_qc.html", root / "reports" / "cohort_metrics.csv"
    inputs = find_subject_files(root / "results", ["sub-01", "sub-02", EVIL, "sub-never"])
    summary = build_cohort_report(inputs, html_path, csv_path, source=str(root / "results"))
    return {
        "root": root,
        "html": html_path,
        "csv": csv_path,
        "summary": summary,
        "text": html_path.read_text(encoding="utf-8"),
    }


def _data_block(text: str) -> str:
    match = re.search(r'<script type="application/json" id="spineflow-data">(.*?)</script>', text, re.S)
    assert match
    return match.group(1)


def test_summary_matches_the_csv(cohort):
    frame, summary = pd.read_csv(cohort["csv"]), cohort["summary"]
    assert summary.rows == len(frame) == 16  # 2 subjects x (2 vertebrae x 3 + disc x 2)
    assert summary.structures == 6
    assert (summary.subjects, summary.subjects_ok, summary.subjects_failed, summary.subjects_missing) == (
        4,
        2,
        1,
        1,
    )
    for variant, counts in summary.flags_by_variant.items():
        for flag, count in counts.items():
            assert count == int(((frame["variant"] == variant) & (frame["flag"] == flag)).sum())
            assert f'id="flags-{variant}-{flag}">{count}<' in cohort["text"]
    assert f'id="summary-rows">{len(frame)}<' in cohort["text"]
    spiked = frame[
        (frame["subject"] == "sub-02")
        & (frame["structure"] == "vertebra-21")
        & (frame["variant"] == "smoothed")
    ].iloc[0]
    assert spiked["flag"] == "fail" and "max_distance_to_raw_mm=" in spiked["flag_reason"]
    assert summary.verdicts["fail"] >= 1


def test_user_strings_are_escaped(cohort):
    text = cohort["text"]
    assert EVIL not in text
    assert html.escape(EVIL) in text
    assert "&lt;b&gt;bold&lt;/b&gt;" in text and "<b>bold" not in text  # the error message
    assert text.count("<script") == 2  # the JSON data block and the viewer, nothing injected
    assert str(cohort["root"]) in text  # the results path is shown (escaped, harmless here)


def test_embedded_json_cannot_close_its_script_block():
    tricky = {"subject": "</script><script>alert(1)</script><!--", "line": "a\u2028b&c"}
    encoded = json_for_script(tricky)
    assert "<" not in encoded and ">" not in encoded and "&" not in encoded
    assert "\u2028" not in encoded
    assert json.loads(encoded) == tricky


def test_csp_allows_only_the_inline_script_and_style(cohort):
    text = cohort["text"]
    csp = html.unescape(re.search(r'http-equiv="Content-Security-Policy" content="([^"]+)"', text).group(1))
    assert csp.startswith("default-src 'none';")
    script = re.search(r"<script>(.*?)</script>", text, re.S).group(1)
    style = re.search(r"<style>(.*?)</style>", text, re.S).group(1)
    for source in (script, style):
        digest = base64.b64encode(hashlib.sha256(source.encode()).digest()).decode()
        assert f"'sha256-{digest}'" in csp
    assert "unsafe-inline" not in csp and "unsafe-eval" not in csp
    assert not re.search(r"(?:src|href)\s*=\s*[\"']?(?:https?:)?//", text, re.I)


def test_views_embed_decimated_meshes_with_curvature_and_masks(cohort):
    data = json.loads(_data_block(cohort["text"]))
    assert [v["subject"] for v in data["views"]] == ["sub-02", "sub-01"]  # flagged first
    for view in data["views"]:
        names = [s["name"] for s in view["structures"]]
        assert names == ["vertebra-20", "disc-120", "vertebra-21"]
        for structure in view["structures"]:
            for variant, mesh in structure["variants"].items():
                n = mesh["n"]
                positions = np.frombuffer(base64.b64decode(mesh["p"]), "<u2")
                faces = np.frombuffer(base64.b64decode(mesh["f"]), "<" + mesh["fi"]).reshape(-1, 3)
                curvature = np.frombuffer(base64.b64decode(mesh["h"]), "i1")
                mask = np.frombuffer(base64.b64decode(mesh["m"]), "u1")
                assert len(positions) == 3 * n and len(curvature) == len(mask) == n
                assert len(faces) > 100 and faces.max() < n
                assert np.any(curvature != 0)
                if variant == "smoothed":
                    assert 0 < mask.sum() < n  # endplate / interface vertices marked
    assert "sw-endplate" in cohort["text"] and 'value="conventional" selected' in cohort["text"]


def test_failed_and_missing_subjects_are_listed(cohort):
    text = cohort["text"]
    rows = re.findall(r'<tr class="failed-subject">(.*?)</tr>', text)
    assert len(rows) == 2
    assert html.escape(EVIL) in rows[0] and "failed" in rows[0] and "mesh" in rows[0]
    assert "sub-never" in rows[1] and "missing" in rows[1]


def test_writes_are_atomic_and_complete(cohort):
    leftovers = [p.name for p in cohort["html"].parent.iterdir() if p.name.startswith(".")]
    assert leftovers == []
    assert cohort["text"].rstrip().endswith("</html>")


def test_precomputed_qc_files_are_used_and_flags_recomputed(tmp_path):
    results = write_sample_results(tmp_path / "results", subjects=("sub-01",), spike_mm=0)
    csv = results / "sub-01" / "qc" / "metrics.csv"
    frame = write_subject_qc(
        subject_mesh_folders(results / "sub-01"), csv, results / "sub-01" / "qc" / "view.json", "sub-01"
    )
    assert (frame["flag"] != "fail").all()
    edited = pd.read_csv(csv)
    row = (edited["structure"] == "vertebra-20") & (edited["variant"] == "smoothed")
    edited.loc[row, "volume_change_pct"] = 50.0
    edited.to_csv(csv, index=False)
    out_csv = tmp_path / "cohort.csv"
    build_cohort_report(find_subject_files(results), tmp_path / "cohort.html", out_csv)
    cohort = pd.read_csv(out_csv)
    assert cohort.loc[row.to_numpy(), "flag"].tolist() == ["fail"]
    assert "volume_change_pct|=50 > 5 (fail)" in cohort.loc[row.to_numpy(), "flag_reason"].iloc[0]
    summary = build_cohort_report(
        find_subject_files(results),
        tmp_path / "lenient.html",
        tmp_path / "lenient.csv",
        thresholds={},
        max_3d_subjects=0,
    )
    assert summary.verdicts == {"ok": 3, "warn": 0, "fail": 0} and summary.subjects_3d == []
    assert 'class="subject-view"' not in (tmp_path / "lenient.html").read_text()


def test_a_broken_subject_does_not_block_the_report(tmp_path):
    results = write_sample_results(tmp_path / "results", subjects=("sub-01",), spike_mm=0, qc=True)
    subject = results / "sub-02"
    broken = subject / "meshes" / "raw" / "vertebra-20.ply"
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"not a ply file")
    for stage, variant in (("mesh", "raw"), ("smooth", "smoothed"), ("smooth", "conventional")):
        write_json(
            subject / "meshes" / variant / MANIFEST, {"subject": "sub-02", "stage": stage, "status": "ok"}
        )
    # the QC stage records the failure and writes empty, well-formed outputs
    status = qc_subject(
        "sub-02", *(subject / "meshes" / v for v in qc.VARIANTS), subject / "qc", subject / "status.json"
    )
    assert status["status"] == "failed" and status["stage"] == "qc"
    assert pd.read_csv(subject / "qc" / "metrics.csv").empty
    assert json.loads((subject / "qc" / "view.json").read_text())["structures"] == []
    summary = build_cohort_report(
        find_subject_files(results), tmp_path / "r.html", tmp_path / "r.csv", max_3d_subjects=1
    )
    assert summary.subjects_failed == 1 and summary.subjects_ok == 1
    assert summary.subjects_3d == ["sub-01"]
    text = (tmp_path / "r.html").read_text()
    assert re.search(
        r"sub-02</td><td class=\"fail\">failed</td><td>qc</td><td class=\"error\">"
        r"subject sub-02: qc stage: internal error \(ValueError\): [^<]*not a PLY file",
        text,
    )


def test_a_subject_without_qc_outputs_is_listed_not_recomputed(tmp_path):
    results = write_sample_results(tmp_path / "results", subjects=("sub-01", "sub-02"), spike_mm=0)
    write_subject_qc(
        subject_mesh_folders(results / "sub-01"),
        results / "sub-01" / "qc" / "metrics.csv",
        results / "sub-01" / "qc" / "view.json",
        "sub-01",
    )
    write_status(results / "sub-03", {"subject": "sub-03", "status": "ok"})
    summary = build_cohort_report(
        find_subject_files(results, ["sub-01", "sub-02", "sub-03", "sub-04"]),
        tmp_path / "r.html",
        tmp_path / "r.csv",
    )
    # sub-02 has meshes but no QC outputs: the report reads QC outputs only
    assert not (results / "sub-02" / "qc").exists()
    assert (summary.subjects, summary.subjects_ok, summary.subjects_failed, summary.subjects_missing) == (
        4,
        1,
        2,
        1,
    )
    assert summary.rows == 8 and summary.subjects_3d == ["sub-01"]
    assert set(pd.read_csv(tmp_path / "r.csv")["subject"]) == {"sub-01"}
    rows = re.findall(r'<tr class="failed-subject">(.*?)</tr>', (tmp_path / "r.html").read_text())
    assert [re.findall(r"<td[^>]*>([^<]*)</td>", row)[:3] for row in rows] == [
        ["sub-02", "failed", "qc"],
        ["sub-03", "failed", "qc"],
        ["sub-04", "missing", ""],
    ]
    assert all("no QC outputs" in row and "metrics.csv is missing" in row for row in rows[:2])


def test_cluster_decimation_reaches_the_target_and_stays_on_the_surface():
    mesh = sample_meshes()["vertebra-20"]["raw"]
    area = qc.surface_area(mesh.vertices, mesh.faces)
    cell = (2 * area / 300) ** 0.5
    vertices, faces, cluster = cluster_decimate(mesh.vertices, mesh.faces, cell)
    assert 150 <= len(faces) <= 600
    assert cluster.min() >= 0 and cluster.max() == len(vertices) - 1
    assert np.all(np.linalg.norm(vertices[cluster] - mesh.vertices, axis=1) <= cell * 3**0.5)
    assert qc.signed_volume(vertices, faces) == pytest.approx(
        qc.signed_volume(mesh.vertices, mesh.faces), rel=0.25
    )


def test_report_on_an_empty_results_folder(tmp_path):
    summary = build_cohort_report(
        find_subject_files(tmp_path / "nothing", ["a"]), tmp_path / "e.html", tmp_path / "e.csv"
    )
    assert summary.subjects == 1 and summary.subjects_missing == 1 and summary.rows == 0
    assert list(pd.read_csv(tmp_path / "e.csv").columns[:5]) == list(qc.ID_COLUMNS)
    assert "No meshes to show." in (tmp_path / "e.html").read_text()


def test_failed_subject_with_empty_qc_files_takes_no_3d_slot(tmp_path):
    results = write_sample_results(tmp_path / "results", subjects=("sub-b",), spike_mm=0, qc=True)
    failed = results / "sub-a"
    write_empty_qc(
        failed / "qc" / "metrics.csv", failed / "qc" / "view.json", "sub-a"
    )  # what the pipeline writes for a subject whose meshing failed
    write_status(failed, {"subject": "sub-a", "status": "failed", "stage": "mesh", "error": "bad"})
    # no flags anywhere, so only the ordering (sub-a first) could give sub-a the one slot
    summary = build_cohort_report(
        find_subject_files(results), tmp_path / "r.html", tmp_path / "r.csv", thresholds={}, max_3d_subjects=1
    )
    assert summary.subjects_3d == ["sub-b"] and summary.subjects_failed == 1


def test_fe_summary_weights_edges_by_tets_and_takes_the_largest_files():
    from spineflow.report.build import fe_summary

    metrics = pd.DataFrame(
        {
            "structure": ["vertebra-20", "disc-120", "vertebra-20"],
            "variant": ["smoothed", "smoothed", "raw"],
            "fe_element_type": ["C3D4", "C3D4", None],
            "fe_tets": [300.0, 100.0, None],
            "fe_edge_mean_mm": [2.0, 1.0, None],
            "fe_edge_max_mm": [7.5, 4.0, None],
            "fe_files_mb": [12.5, 12.5, None],
            "fe_min_dihedral_deg": [3.0, 6.0, None],
            "fe_pct_below_10deg": [1.0, 0.0, None],
            "fe_pct_below_5deg": [0.4, 0.0, None],
            "fe_inverted": [0, 0, None],
            "fe_shared_fraction": [1.0, 0.998, None],
        }
    )
    fe = fe_summary(metrics)
    assert fe["tets"] == 400 and fe["edge_mean_mm"] == pytest.approx(1.75)  # (300 * 2 + 100) / 400
    assert (fe["edge_max_mm"], fe["files_mb"], fe["min_dihedral_deg"]) == (7.5, 12.5, 3.0)
    assert fe["pct_below_5deg"] == pytest.approx(0.3) and fe["shared_fraction"] == 0.998
    # a metrics file from before these columns existed: the numbers are missing, not invented
    old = fe_summary(metrics.drop(columns=["fe_edge_mean_mm", "fe_edge_max_mm", "fe_files_mb"]))
    assert (old["edge_mean_mm"], old["edge_max_mm"], old["files_mb"]) == (None, None, None)
