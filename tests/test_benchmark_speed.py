"""The speed benchmark's bookkeeping (benchmarks/speed.py), without timing anything.

Stage accounting, medians, the CSV format, the baseline comparison and the reference's
per-label split are checked on tiny inputs with known answers.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from conftest import edge_counts, signed_volume

SPEED = Path(__file__).resolve().parents[1] / "benchmarks" / "speed.py"


@pytest.fixture(scope="module")
def speed():
    spec = importlib.util.spec_from_file_location("speed_benchmark", SPEED)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _meter(speed, wall: dict[str, float]):
    meter = speed.Meter()
    for name, seconds in wall.items():
        meter.wall[name] = seconds
        meter.cpu[name] = seconds / 2
        meter.peak[name] = 100.0 + seconds
    return meter


def test_stage_rows_split_each_pipeline_stage_without_double_counting(speed):
    meter = _meter(
        speed,
        {
            "load": 0.5,
            "mesh_subject": 2.0,
            "vertebra": 3.0,
            "conventional": 1.0,
            "disc": 0.75,
            "smooth_subject": 5.25,
            "qc_subject": 4.0,
            "cohort_report": 0.5,
        },
    )
    rows = speed.spineflow_rows(meter)
    assert rows["mesh"]["wall_s"] == pytest.approx(1.5)
    assert rows["smooth_io"]["wall_s"] == pytest.approx(0.5)
    parts = ("load", "mesh", "vertebra", "conventional", "disc", "smooth_io", "qc", "report")
    assert sum(rows[p]["wall_s"] for p in parts) == pytest.approx(rows["total"]["wall_s"])
    assert rows["total"]["wall_s"] == pytest.approx(11.75)
    assert rows["mesh_smooth_snap"]["wall_s"] == pytest.approx(0.5 + 1.5 + 3.0 + 0.75 + 0.5)
    assert rows["mesh_smooth_snap"]["cpu_s"] == pytest.approx(6.25 / 2)
    assert rows["total"]["peak_rss_mb"] == pytest.approx(105.25)
    assert set(rows) == set(speed.SPINEFLOW_STAGES)


def test_meter_accumulates_repeated_scopes_and_outer_peak_covers_inner(speed):
    meter = speed.Meter()
    with meter.scope("outer"):
        for _ in range(3):
            with meter.scope("inner"):
                block = np.ones(4_000_000)  # 32 MB
                block += 1.0
        del block
    assert meter.wall["outer"] >= meter.wall["inner"] > 0
    assert meter.peak["outer"] >= meter.peak["inner"] > 30.0


def test_summary_takes_medians_of_time_and_maximum_of_memory(speed):
    runs = [
        {
            "rows": {"total": {"wall_s": w, "cpu_s": c, "peak_rss_mb": m}},
            "import_wall_s": 1.0,
            "process": {"cpu_s": 5.0, "max_rss_mb": m + 50},
        }
        for w, c, m in ((3.0, 2.0, 400.0), (1.0, 1.0, 500.0), (2.0, 9.0, 300.0))
    ]
    summary = speed.summarise(runs, ["total"])
    assert summary["total"]["wall_s"] == 2.0
    assert summary["total"]["cpu_s"] == 2.0
    assert summary["total"]["peak_rss_mb"] == 500.0
    assert summary["total"]["wall_s_runs"] == "3.000;1.000;2.000"
    assert summary["process"]["peak_rss_mb"] == 550.0


def _row(stage: str, wall: float, cpu: float | None = None, pipeline: str = "spineflow") -> dict:
    return {
        "input": "phantom-1mm",
        "pipeline": pipeline,
        "stage": stage,
        "wall_s": f"{wall}",
        "cpu_s": f"{wall if cpu is None else cpu}",
    }


def test_compare_flags_only_stages_slower_than_the_threshold_by_more_than_the_minimum(speed):
    baseline = [
        _row("mesh", 1.0),
        _row("qc", 10.0),
        _row("report", 0.02),
        _row("load", 0.5),
        _row("total", 2.0, pipeline="reference"),
    ]
    current = [
        _row("mesh", 1.6, 0.8),
        _row("qc", 14.0),
        _row("report", 0.05),
        _row("load", 0.4),
        _row("total", 2.0, pipeline="reference"),
        _row("new", 3.0),
    ]
    by_wall = {
        c["stage"]: c for c in speed.compare(current, baseline, threshold=1.5, min_seconds=0.1, clock="wall")
    }
    assert set(by_wall) == {"mesh", "qc", "report", "load", "total"}  # "new": no baseline
    assert by_wall["mesh"]["ratio"] == pytest.approx(1.6)
    assert by_wall["mesh"]["cpu_ratio"] == pytest.approx(0.8)
    assert by_wall["mesh"]["slower"]
    assert not by_wall["qc"]["slower"]  # 1.4x: within the threshold
    assert not by_wall["report"]["slower"]  # 2.5x but only 0.03 s: noise
    assert by_wall["load"]["ratio"] == pytest.approx(0.8) and not by_wall["load"]["slower"]
    assert by_wall["total"]["ratio"] == pytest.approx(1.0)
    by_cpu = {
        c["stage"]: c for c in speed.compare(current, baseline, threshold=1.5, min_seconds=0.1, clock="cpu")
    }
    assert not by_cpu["mesh"]["slower"]  # CPU time fell: wall grew from other load
    assert [s for s, c in by_cpu.items() if c["slower"]] == []


def test_compare_keeps_presets_apart(speed):
    baseline = [{**_row("vertebra", 1.0), "preset": "default"}, {**_row("vertebra", 0.1), "preset": "paper"}]
    current = [{**_row("vertebra", 1.0), "preset": "paper"}]
    (only,) = speed.compare(current, baseline)
    assert only["preset"] == "paper" and only["cpu_ratio"] == pytest.approx(10.0)
    assert only["slower"]


def test_csv_round_trip_keeps_columns_and_values(speed, tmp_path):
    rows = [
        {
            **{column: "" for column in speed.COLUMNS},
            "input": "mri",
            "pipeline": "spineflow",
            "stage": "qc",
            "wall_s": "1.2345",
            "cpu_s": "1.0000",
            "peak_rss_mb": "321.0",
            "cpu_model": "Some CPU, 2 GHz",
            "threads": "OMP_NUM_THREADS=1",
        }
    ]
    path = tmp_path / "speed.csv"
    speed.write_csv(path, rows)
    assert path.read_text().splitlines()[0] == ",".join(speed.COLUMNS)
    back = speed.read_csv(path)
    assert back == rows
    assert speed.compare(back, rows)[0]["ratio"] == 1.0


def test_compare_reads_the_recorded_baseline(speed):
    if not speed.BASELINE.is_file():
        pytest.fail(f"{speed.BASELINE} is missing")
    baseline = speed.read_csv(speed.BASELINE)
    assert baseline and set(baseline[0]) == set(speed.COLUMNS)
    stages = {(r["input"], r["pipeline"], r["stage"]) for r in baseline}
    assert ("phantom-1mm", "spineflow", "mesh_smooth_snap") in stages
    assert ("phantom-1mm", "reference", "total") in stages
    assert all(c["ratio"] == 1.0 and not c["slower"] for c in speed.compare(baseline, baseline))


@pytest.mark.parametrize("mirrored", [False, True])
def test_reference_split_gives_each_label_a_closed_outward_surface(speed, mirrored):
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkFiltersCore import vtkSurfaceNets3D

    labels = np.zeros((12, 10, 16), dtype=np.int16)
    labels[3:9, 2:8, 2:7] = 20  # a vertebra
    labels[3:9, 2:8, 7:10] = 120  # the disc below it, sharing one face
    affine = np.diag([1.5, 1.0, 2.0, 1.0])
    if mirrored:
        affine[0, 0] = -1.5
    volume = vtkImageData()
    volume.SetDimensions(*labels.shape)
    volume.GetPointData().SetScalars(numpy_to_vtk(labels.ravel(order="F"), deep=True))
    nets = vtkSurfaceNets3D()
    nets.SetInputData(volume)
    nets.SetOutputMeshTypeToTriangles()
    nets.SmoothingOff()
    nets.SetNumberOfLabels(2)
    nets.SetLabel(0, 20.0)
    nets.SetLabel(1, 120.0)
    nets.Update()
    output = nets.GetOutput()
    points = vtk_to_numpy(output.GetPoints().GetData()).astype(np.float64)
    points = points @ affine[:3, :3].T + affine[:3, 3]
    faces = vtk_to_numpy(output.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    sides = vtk_to_numpy(output.GetCellData().GetArray("BoundaryLabels"))
    meshes = speed.split_by_label(points, faces, sides, [20, 120], flip=mirrored)
    voxel = abs(np.linalg.det(affine[:3, :3]))
    for label, (vertices, label_faces) in meshes.items():
        assert edge_counts(label_faces) == (0, 0, 0)  # closed, manifold, consistently wound
        assert label_faces.max() == len(vertices) - 1  # unused points dropped
        volume_mm3 = signed_volume(vertices, label_faces)
        assert volume_mm3 > 0
        assert volume_mm3 == pytest.approx((labels == label).sum() * voxel, rel=0.35)
    shared = {tuple(p) for p in meshes[20][0]} & {tuple(p) for p in meshes[120][0]}
    assert len(shared) > 0
