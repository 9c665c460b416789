"""QC metrics on shapes with known answers, and the flag rules."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from spineflow.geometry.measures import face_areas, flipped_face_mask, zero_area_mask
from spineflow.geometry.topology import topology_counts
from spineflow.qc import metrics as qc
from spineflow.io.ply import SurfaceMesh
from spineflow.testing.report_sample import write_sample_results


def icosphere(radius: float, subdivisions: int = 4, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Outward icosphere (vertices on the sphere of ``radius`` mm)."""
    t = (1 + 5**0.5) / 2
    vertices = [
        (-1, t, 0),
        (1, t, 0),
        (-1, -t, 0),
        (1, -t, 0),
        (0, -1, t),
        (0, 1, t),
        (0, -1, -t),
        (0, 1, -t),
        (t, 0, -1),
        (t, 0, 1),
        (-t, 0, -1),
        (-t, 0, 1),
    ]
    faces = [
        (0, 11, 5),
        (0, 5, 1),
        (0, 1, 7),
        (0, 7, 10),
        (0, 10, 11),
        (1, 5, 9),
        (5, 11, 4),
        (11, 10, 2),
        (10, 7, 6),
        (7, 1, 8),
        (3, 9, 4),
        (3, 4, 2),
        (3, 2, 6),
        (3, 6, 8),
        (3, 8, 9),
        (4, 9, 5),
        (2, 4, 11),
        (6, 2, 10),
        (8, 6, 7),
        (9, 8, 1),
    ]
    vertices = [np.array(v, float) / np.linalg.norm(v) for v in vertices]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = vertices[a] + vertices[b]
                vertices.append(m / np.linalg.norm(m))
                cache[key] = len(vertices) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    v = np.array(vertices) * radius + np.asarray(centre, float)
    return v, np.array(faces, dtype=np.int64)


def box(size=(2.0, 3.0, 4.0)) -> tuple[np.ndarray, np.ndarray]:
    """Outward 12-triangle box from the origin to ``size`` (mm)."""
    from test_contact import box as contact_box

    mesh = contact_box((0.0, 0.0, 0.0), size)
    return mesh.vertices, mesh.faces


def test_icosphere_is_outward_and_closed():
    v, f = icosphere(10.0)
    assert qc.signed_volume(v, f) > 0
    counts = topology_counts(f, len(v))
    assert counts == {
        "boundary_edges": 0,
        "nonmanifold_edges": 0,
        "inconsistent_edges": 0,
        "nonmanifold_vertices": 0,
        "components": 1,
        "watertight": True,
        "manifold": True,
    }


@pytest.mark.parametrize("radius", [5.0, 10.0, 25.0])
def test_sphere_mean_curvature_is_one_over_radius(radius):
    v, f = icosphere(radius)
    h = qc.mean_curvature(v, f)
    assert np.all(np.isfinite(h))
    assert abs(np.mean(h) - 1 / radius) < 0.01 / radius
    assert np.max(np.abs(h - 1 / radius)) < 0.05 / radius
    inward = qc.mean_curvature(v, f[:, ::-1])
    assert abs(np.mean(inward) + 1 / radius) < 0.01 / radius  # sign follows the orientation


def test_curvature_summary_on_endplate_and_rest():
    v, f = icosphere(10.0)
    h = qc.mean_curvature(v, f)
    top = v[:, 2] > 5.0
    summary = qc.curvature_summary(h, top)
    assert summary["endplate_vertices"] == int(top.sum())
    assert summary["endplate_abs_h_mean"] == pytest.approx(0.1, rel=0.01)
    assert summary["rest_abs_h_mean"] == pytest.approx(0.1, rel=0.01)
    assert summary["endplate_h_std"] < 0.005
    empty = qc.curvature_summary(h, np.zeros(len(v), bool))
    assert empty["endplate_vertices"] == 0 and math.isnan(empty["endplate_abs_h_mean"])


def test_box_volume_and_area_are_exact():
    v, f = box((2.0, 3.0, 4.0))
    assert qc.signed_volume(v, f) == pytest.approx(24.0, abs=1e-12)
    assert qc.surface_area(v, f) == pytest.approx(2 * (6 + 8 + 12), abs=1e-12)
    assert qc.signed_volume(v, f[:, ::-1]) == pytest.approx(-24.0, abs=1e-12)
    assert topology_counts(f)["watertight"]


def test_scaled_sphere_changes_and_distance_to_raw():
    v, f = icosphere(10.0, 3)
    raw = SurfaceMesh(v, f)
    row = qc.mesh_metrics(v * 1.05, f, raw=raw)
    assert row["volume_change_pct"] == pytest.approx(100 * (1.05**3 - 1), abs=1e-9)
    assert row["area_change_pct"] == pytest.approx(100 * (1.05**2 - 1), abs=1e-9)
    # vertices at 10.5 mm, the raw facets between 9.9 and 10 mm from the centre
    assert 0.5 - 1e-4 <= row["mean_distance_to_raw_mm"] <= 0.5 + 1e-4
    assert row["max_distance_to_raw_mm"] == pytest.approx(0.5, abs=1e-4)
    assert row["flipped_faces"] == 0 and row["self_intersecting_faces"] == 0


def test_one_flipped_face_is_detected():
    raw = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    moved = raw.copy()
    moved[3] = [2.0, 0.5, 0.0]  # vertex 3 crosses the shared edge 0-2
    assert flipped_face_mask(raw, moved, faces).sum() == 1
    assert flipped_face_mask(raw, raw, faces).sum() == 0


def test_flipped_faces_in_a_fan_against_the_planar_signed_area():
    angles = np.arange(6) * np.pi / 3
    raw = np.vstack([[0, 0, 0], np.column_stack([np.cos(angles), np.sin(angles), np.zeros(6)])])
    faces = np.array([[0, 1 + k, 1 + (k + 1) % 6] for k in range(6)])
    moved = raw.copy()
    moved[0] = [1.6, 0.3, 0.0]  # the centre dragged out across the ring

    def signed_areas(v):
        a, b, c = (v[faces[:, k], :2] for k in range(3))
        u, w = b - a, c - a
        return u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]

    expected = int(np.sum(signed_areas(moved) < 0))
    assert 0 < expected < 6
    row = qc.mesh_metrics(moved, faces, raw=SurfaceMesh(raw, faces))
    assert row["flipped_faces"] == expected
    flagged = qc.flag_rows(pd.DataFrame([{**row, "variant": "smoothed"}]))
    assert flagged.loc[0, "flag"] == "fail" and "flipped_faces=" in flagged.loc[0, "flag_reason"]


def test_inconsistent_orientation_is_counted():
    v, f = icosphere(10.0, 2)
    f = f.copy()
    f[5] = f[5, ::-1]
    counts = topology_counts(f, len(v))
    assert counts["inconsistent_edges"] == 3
    assert counts["watertight"] and not counts["manifold"]


def test_open_mesh_is_not_watertight():
    v, f = icosphere(10.0, 3)
    counts = topology_counts(f[1:], len(v))
    assert counts["boundary_edges"] == 3 and not counts["watertight"]
    cap = (v[f][:, :, 2] > 8.0).all(axis=1)
    open_cap = topology_counts(f[~cap], len(v))
    assert open_cap["boundary_edges"] > 3 and not open_cap["watertight"] and open_cap["manifold"]


def test_nonmanifold_edges_vertices_and_components():
    tetra = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    pinched = np.vstack([tetra, np.where(tetra == 3, 3, tetra + 4)])  # share vertex 3 only
    counts = topology_counts(pinched)
    assert counts["nonmanifold_vertices"] == 1 and counts["nonmanifold_edges"] == 0
    assert counts["components"] == 2 and counts["watertight"] and not counts["manifold"]
    fin = np.vstack([tetra, [[0, 1, 4]]])  # a third face on edge 0-1
    counts = topology_counts(fin)
    assert counts["nonmanifold_edges"] == 1 and not counts["watertight"]
    v1, f1 = icosphere(5.0, 2)
    v2, f2 = icosphere(5.0, 2, centre=(30, 0, 0))
    both = topology_counts(np.vstack([f1, f2 + len(v1)]))
    assert both["components"] == 2 and both["manifold"]


def test_two_intersecting_spheres_self_intersect():
    v1, f1 = icosphere(10.0, 3)
    v2, f2 = icosphere(10.0, 3, centre=(10.3, 0.17, 0.11))  # generic position: no shared points
    v, f = np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])
    crossing = qc.self_intersecting_faces(v, f)
    # faces near the intersection circle (radius ~8.6 mm, faces ~1.2 mm): dozens on each sphere
    assert 40 < crossing < 400
    assert qc.self_intersecting_faces(v1, f1) == 0
    v3, f3 = icosphere(10.0, 3, centre=(30.0, 0, 0))
    apart = qc.self_intersecting_faces(np.vstack([v1, v3]), np.vstack([f1, f3 + len(v1)]))
    assert apart == 0


def test_coplanar_faces_touching_at_a_vertex_do_not_count_but_a_fold_does():
    # two coplanar triangles sharing vertex 0 (pymeshlab flags these), and a fan folded over
    touching = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    assert qc.self_intersecting_faces(touching, np.array([[0, 1, 2], [0, 3, 4]])) == 0
    folded = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [1, 0.2, -1], [0.2, 1, 1]], float)
    assert qc.self_intersecting_faces(folded, np.array([[0, 1, 2], [0, 3, 4]])) == 2


def test_triangle_quality_and_zero_area():
    equilateral = np.array([[0, 0, 0], [1, 0, 0], [0.5, 3**0.5 / 2, 0]])
    q = qc.triangle_quality(equilateral, np.array([[0, 1, 2]]))
    assert q["min_angle_deg"] == pytest.approx(60.0) and q["max_aspect_ratio"] == pytest.approx(1.0)
    right = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    q = qc.triangle_quality(right, np.array([[0, 1, 2]]))
    assert q["min_angle_deg"] == pytest.approx(45.0)
    assert q["max_aspect_ratio"] == pytest.approx((2**0.5 / 2) / (2 - 2**0.5))
    degenerate = np.array([[0, 1, 2], [0, 1, 1]])
    assert zero_area_mask(face_areas(right, degenerate)).sum() == 1
    assert qc.triangle_quality(right, degenerate)["max_aspect_ratio"] == math.inf


def test_flag_rules():
    frame = pd.DataFrame(
        [
            {"variant": "smoothed", "volume_change_pct": -6.0, "boundary_edges": 0, "min_angle_deg": 30.0},
            {"variant": "smoothed", "volume_change_pct": 3.0, "boundary_edges": 0, "min_angle_deg": 2.0},
            {
                "variant": "conventional",
                "volume_change_pct": -20.0,
                "boundary_edges": 0,
                "min_angle_deg": 30.0,
            },
            {"variant": "raw", "volume_change_pct": float("nan"), "boundary_edges": 4, "min_angle_deg": 30.0},
            {"variant": "smoothed", "volume_change_pct": 0.5, "boundary_edges": 0, "min_angle_deg": 30.0},
        ]
    )
    flagged = qc.flag_rows(frame)
    assert flagged["flag"].tolist() == ["fail", "warn", "ok", "fail", "ok"]
    assert flagged.loc[0, "flag_reason"] == "|volume_change_pct|=6 > 5 (fail)"
    assert flagged.loc[1, "flag_reason"] == ("|volume_change_pct|=3 > 2 (warn); min_angle_deg=2 < 5 (warn)")
    assert flagged.loc[3, "flag_reason"] == "boundary_edges=4 > 0 (fail)"
    assert flagged.loc[4, "flag_reason"] == ""
    custom = qc.flag_rows(frame, {"volume_change_pct": {"warn_below": -10}})
    assert custom["flag"].tolist() == ["ok", "ok", "warn", "ok", "ok"]
    with pytest.raises(ValueError, match="unknown metric"):
        qc.flag_rows(frame, {"volume_pct": {"warn_above": 1}})
    with pytest.raises(ValueError, match="unknown keys"):
        qc.flag_rows(frame, {"volume_change_pct": {"warn_over": 1}})


def test_metrics_table_documents_every_column():
    markdown, page = qc.metrics_markdown(), qc.metrics_html()
    for name in qc.METRIC_NAMES:
        assert f"`{name}`" in markdown and f"<code>{name}</code>" in page
    assert set(qc.default_thresholds()) <= set(qc.METRIC_NAMES)
    assert len(set(qc.METRIC_NAMES)) == len(qc.METRIC_NAMES)


def test_docs_metrics_page_is_in_sync():
    page = Path(__file__).resolve().parents[1] / "docs" / "qc-metrics.md"
    assert page.read_text() == qc.metrics_doc()
    assert yaml.safe_load(page.read_text().split("```yaml\n")[1].split("```")[0]) == {
        "qc": {"thresholds": qc.default_thresholds()}
    }


def test_subject_metrics_on_a_synthetic_subject(tmp_path):
    write_sample_results(tmp_path, subjects=("sub-01",), spike_mm=0)
    frame = qc.subject_metrics(tmp_path / "sub-01")
    assert list(frame.columns[:5]) == list(qc.ID_COLUMNS)
    assert list(frame.columns[5:]) == list(qc.METRIC_NAMES)
    assert frame[["structure", "variant"]].values.tolist() == [
        ["vertebra-20", "raw"],
        ["vertebra-20", "smoothed"],
        ["vertebra-20", "conventional"],
        ["disc-120", "raw"],
        ["disc-120", "smoothed"],
        ["vertebra-21", "raw"],
        ["vertebra-21", "smoothed"],
        ["vertebra-21", "conventional"],
    ]
    assert frame["watertight"].all() and frame["manifold"].all()
    # the smoothed vertebra's endplate mask is applied to its raw and conventional meshes too
    endplate = frame[frame["structure"] == "vertebra-20"]["endplate_vertices"]
    assert endplate.nunique() == 1 and endplate.iloc[0] > 0
    disc = frame[(frame["structure"] == "disc-120") & (frame["variant"] == "smoothed")].iloc[0]
    assert disc["interface_shared_fraction"] == 1.0 and disc["interface_max_gap_mm"] == 0.0
    raw = frame[frame["variant"] == "raw"]
    assert raw["volume_change_pct"].isna().all() and raw["flipped_faces"].isna().all()
    given = qc.subject_metrics(
        tmp_path / "sub-01",
        "renamed",
        interface={"disc-120": {"shared_fraction": 0.5}},
        compute_interface=False,
    )
    assert (given["subject"] == "renamed").all()
    disc = given[(given["structure"] == "disc-120") & (given["variant"] == "smoothed")].iloc[0]
    assert disc["interface_shared_fraction"] == 0.5 and math.isnan(disc["interface_max_gap_mm"])


def test_interface_zone_follows_the_configured_contact_table(tmp_path):
    """QC's distance-defined interface zone (near_*) uses the contact table it is given
    (the workflow config's contact_threshold_mm), not a table of its own."""
    from spineflow.qc.subject import subject_mesh_folders, subject_qc

    results = write_sample_results(tmp_path, subjects=("sub-01",), spike_mm=0)
    folders = subject_mesh_folders(results / "sub-01")
    near = {}
    for name, threshold in (("default", None), ("tiny", lambda label: 1e-9), ("wide", lambda label: 5.0)):
        frame, _ = subject_qc(folders, "sub-01", contact_threshold=threshold)
        discs = frame[(frame["kind"] == "disc") & (frame["variant"] == "smoothed")]
        near[name] = int(discs["interface_near_vertices"].sum())
    assert near["tiny"] <= near["default"] < near["wide"]
