"""Fidelity scoring on shapes with known answers."""

import numpy as np
import open3d as o3d
import pytest

from spineflow.geometry.distance import nearest_surface_vertex, surface_distance
from spineflow.testing.fidelity import (
    centred_index,
    compare_surfaces,
    face_areas,
    mesh_volume,
    region_distances,
    score_surface,
    vertex_areas,
    weighted_percentile,
)
from spineflow.io.ply import SurfaceMesh


def _sphere(radius: float, resolution: int = 120, centre=(0.0, 0.0, 0.0)) -> SurfaceMesh:
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution)
    return SurfaceMesh(np.asarray(sphere.vertices) + np.asarray(centre), np.asarray(sphere.triangles))


def _with_regions(mesh: SurfaceMesh) -> SurfaceMesh:
    """Region 1 on the upper cap (z > 0.5 r), 2 on a band around the equator, 0 elsewhere."""
    z = mesh.vertices[:, 2] / np.abs(mesh.vertices[:, 2]).max()
    region = np.where(z > 0.5, 1, np.where(np.abs(z) < 0.1, 2, 0)).astype(np.uint8)
    return SurfaceMesh(mesh.vertices, mesh.faces, {"region": region})


def test_areas_and_volume_of_a_sphere():
    sphere = _sphere(10.0, resolution=200)
    assert face_areas(sphere).sum() == pytest.approx(4 * np.pi * 100, rel=2e-3)
    assert vertex_areas(sphere).sum() == pytest.approx(face_areas(sphere).sum(), rel=1e-12)
    assert mesh_volume(sphere) == pytest.approx(4 / 3 * np.pi * 1000, rel=2e-3)
    flipped = SurfaceMesh(sphere.vertices, sphere.faces[:, ::-1])
    assert mesh_volume(flipped) == pytest.approx(-mesh_volume(sphere))


def test_weighted_percentile():
    values = np.arange(1.0, 11.0)
    assert weighted_percentile(values, np.ones(10), 50) == 5.0
    assert weighted_percentile(values, np.ones(10), 95) == 10.0
    weights = np.zeros(10)
    weights[2] = 1.0
    assert weighted_percentile(values, weights, 95) == 3.0


def test_concentric_spheres_are_0_1_mm_apart():
    truth = _with_regions(_sphere(10.0))
    mesh = _sphere(10.1)
    scores = score_surface(mesh, truth)
    for key in ("overall_mean", "overall_p95", "endplate_mean", "endplate_p95", "rim_mean", "rim_p95"):
        assert scores[key] == pytest.approx(0.1, abs=0.005), key
    assert scores["signed_mean"] == pytest.approx(0.1, abs=0.005)
    assert scores["volume_change_pct"] == pytest.approx(100 * (1.01**3 - 1), abs=0.1)
    inner = score_surface(_sphere(9.8), truth)
    assert inner["overall_mean"] == pytest.approx(0.2, abs=0.005)
    assert inner["signed_mean"] == pytest.approx(-0.2, abs=0.005)
    assert inner["volume_change_pct"] < 0


def test_identical_surfaces_score_zero():
    truth = _with_regions(_sphere(8.0))
    scores = score_surface(SurfaceMesh(truth.vertices, truth.faces), truth)
    assert scores["overall_p95"] < 1e-5 and scores["endplate_mean"] < 1e-5
    assert abs(scores["volume_change_pct"]) < 1e-9


def test_a_region_sees_only_its_own_error():
    truth = _with_regions(_sphere(10.0))
    # push the top cap of a copy 0.3 mm outwards: the cap (region 1) sees 0.3 mm, the
    # equator band (region 2) and the lower half see nothing
    vertices = truth.vertices.copy()
    vertices[truth.vertex_data["region"] == 1] *= 10.3 / 10.0
    mesh = SurfaceMesh(vertices, truth.faces)
    comparison = compare_surfaces(mesh, truth)
    cap = comparison.distances(1)
    band = comparison.distances(2)
    assert cap.mean() > 0.27 and cap.percentile(95) == pytest.approx(0.3, abs=0.01)
    assert band.mean() < 1e-5 and band.percentile(95) < 1e-5
    assert comparison.distances(0).mean() < 0.02
    assert region_distances(mesh, truth, 1).mean() == pytest.approx(cap.mean())


def test_point_to_surface_not_vertex_to_vertex():
    # a coarse sphere's face centres lie inside the true sphere: the distance is the gap
    # to the surface, far smaller than the distance to the nearest true vertex
    truth = _sphere(10.0, resolution=20)
    scene = centred_index(truth)
    points = truth.vertices[truth.faces].mean(axis=1) * 1.001
    surface = surface_distance(points, scene)
    nearest_vertex = np.min(np.linalg.norm(points[:, None] - truth.vertices[None], axis=2), axis=1)
    assert np.all(surface < nearest_vertex - 0.1)
    distance, vertex = nearest_surface_vertex(points, scene)
    assert np.allclose(distance, surface, atol=1e-4)
    assert np.all(np.isin(vertex, truth.faces))
    signed = surface_distance(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 20.0]]), scene, signed=True)
    assert signed[0] < -9.0 and signed[1] > 9.0
