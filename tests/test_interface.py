"""Interface QC numbers on shapes with known answers: a box disc between two box vertebrae."""

import numpy as np
import pytest

from spineflow.qc.interface import INTERFACE_METRICS, interface_metrics
from spineflow.io.labels import LabelMap
from spineflow.meshing.surfaces import structure_surfaces

THRESHOLDS = {20: 0.8, 21: 0.8}


@pytest.fixture(scope="module")
def boxes():
    """Vertebra 20 above disc 120 above vertebra 21, 1 mm voxels, contact planes normal to k."""
    labels = np.zeros((16, 16, 22), dtype=np.int16)
    labels[3:13, 3:13, 2:9] = 20
    labels[4:12, 4:12, 9:13] = 120
    labels[3:13, 3:13, 13:20] = 21
    meshes, _ = structure_surfaces(LabelMap(labels, np.eye(4), "spineps"))
    return meshes["disc-120"], {20: meshes["vertebra-20"], 21: meshes["vertebra-21"]}


def _interior_contact(disc, label):
    """Contact vertices facing ``label`` that are not on the patch's rim."""
    contact = disc.vertex_data["outside_label"] == label
    rim = np.zeros(len(contact), dtype=bool)
    for face in disc.faces:
        if contact[face].any() and not contact[face].all():
            rim[face] = True
    return np.flatnonzero(contact & ~rim)


def test_raw_boxes_share_every_contact_vertex(boxes):
    disc, vertebrae = boxes
    metrics = interface_metrics(disc, vertebrae, THRESHOLDS, raw=disc)
    assert set(metrics) == set(INTERFACE_METRICS)
    assert (
        metrics["contact_vertices"] == int(np.isin(disc.vertex_data["outside_label"], [20, 21]).sum()) > 100
    )
    assert metrics["shared_fraction"] == 1.0
    assert metrics["max_gap_mm"] == 0.0
    assert metrics["penetrating_vertices"] == 0 == metrics["vertebra_penetrating_vertices"]
    assert metrics["conforming_face_fraction"] == 1.0
    assert metrics["duplicate_collapses"] == 0 and metrics["coincident_vertices"] == 0
    assert metrics["flipped_faces"] == 0 and metrics["zero_area_faces"] == 0
    assert metrics["boundary_edges"] == 0 and metrics["nonmanifold_edges"] == 0


def test_disc_pushed_into_vertebra_penetrates(boxes):
    disc, vertebrae = boxes
    vertices = disc.vertices.copy()
    facing = disc.vertex_data["outside_label"] == 20
    vertices[facing, 2] -= 0.2  # vertebra 20 lies at lower k
    metrics = interface_metrics(disc.with_vertices(vertices), vertebrae, THRESHOLDS, raw=disc)
    interior = _interior_contact(disc, 20)
    assert metrics["penetrating_vertices"] >= len(interior) > 0
    assert metrics["max_penetration_mm"] == pytest.approx(0.2, abs=1e-4)
    assert metrics["vertebra_penetrating_vertices"] > 0  # vertebra 20's contact face is now inside
    assert metrics["shared_vertices"] == int((disc.vertex_data["outside_label"] == 21).sum())


def test_one_vertex_off_by_0_3_mm(boxes):
    disc, vertebrae = boxes
    vertices = disc.vertices.copy()
    moved = _interior_contact(disc, 21)[0]
    vertices[moved, 2] -= 0.3  # away from vertebra 21, into the disc
    metrics = interface_metrics(disc.with_vertices(vertices), vertebrae, THRESHOLDS, raw=disc)
    assert metrics["shared_vertices"] == metrics["contact_vertices"] - 1
    assert metrics["shared_fraction"] < 1.0
    assert metrics["max_gap_mm"] == pytest.approx(0.3, abs=1e-4)
    assert metrics["penetrating_vertices"] == 0


def test_two_disc_vertices_on_one_vertebra_vertex(boxes):
    disc, vertebrae = boxes
    vertices = disc.vertices.copy()
    interior = _interior_contact(disc, 20)
    first = interior[0]
    neighbour = next(
        v for face in disc.faces if first in face for v in face if v != first and v in set(interior.tolist())
    )
    vertices[neighbour] = vertices[first]
    metrics = interface_metrics(disc.with_vertices(vertices), vertebrae, THRESHOLDS, raw=disc)
    assert metrics["duplicate_collapses"] == 1
    assert metrics["coincident_vertices"] == 2
    assert metrics["zero_area_faces"] >= 2 and metrics["min_face_area_mm2"] == 0.0


def test_flipped_face_is_counted(boxes):
    disc, vertebrae = boxes
    vertices = disc.vertices.copy()
    moved = _interior_contact(disc, 21)[0]
    vertices[moved, 0] += 2.5  # drags the vertex over its neighbours: some faces fold over
    metrics = interface_metrics(disc.with_vertices(vertices), vertebrae, THRESHOLDS, raw=disc)
    assert metrics["flipped_faces"] > 0
    assert interface_metrics(disc.with_vertices(vertices), vertebrae, THRESHOLDS)["flipped_faces"] == -1


def test_distance_zone_without_outside_label(boxes):
    disc, vertebrae = boxes
    bare = type(disc)(disc.vertices, disc.faces)
    metrics = interface_metrics(bare, vertebrae, THRESHOLDS)
    # without the property the zone is every vertex within 0.8 mm: the contact planes
    assert (
        metrics["contact_vertices"]
        == metrics["near_vertices"]
        >= int(np.isin(disc.vertex_data["outside_label"], [20, 21]).sum())
    )


def test_exact_matches_equals_a_dictionary_of_row_bytes():
    """exact_matches == looking each row's float64 bytes (-0.0 as 0.0) up in a dict of the
    targets' rows (the last of equal rows wins), NaN rows and float32 input included."""
    from spineflow.geometry.coincidence import exact_matches

    def by_dictionary(points, targets):
        lookup = {row.tobytes(): i for i, row in enumerate(np.asarray(targets, np.float64) + 0.0)}
        return np.array(
            [lookup.get(row.tobytes(), -1) for row in np.asarray(points, np.float64) + 0.0], dtype=np.int64
        )

    rng = np.random.default_rng(7)
    for _ in range(50):
        targets = rng.integers(0, 3, (rng.integers(0, 40), 3)) * 0.5
        points = rng.integers(-1, 4, (rng.integers(0, 40), 3)) * 0.5
        if len(targets) > 3 and len(points) > 3:
            targets[1], points[0] = [-0.0, 1.0, 0.5], [0.0, 1.0, 0.5]
            targets[2] = points[1] = [np.nan, 1.0, 1.0]
        for a, b in ((points, targets), (targets, points), (points.astype(np.float32), targets)):
            assert np.array_equal(exact_matches(a, b), by_dictionary(a, b))


def test_shared_vertebra_indexes_give_the_same_numbers(boxes):
    from spineflow.geometry.distance import SurfaceIndex

    disc, vertebrae = boxes
    vertices = disc.vertices.copy()
    vertices[_interior_contact(disc, 20)[:3], 2] += 0.3  # into vertebra 20
    moved = disc.with_vertices(vertices)
    indexes = {label: SurfaceIndex(mesh) for label, mesh in vertebrae.items()}
    assert interface_metrics(moved, vertebrae, THRESHOLDS, raw=disc) == interface_metrics(
        moved, vertebrae, THRESHOLDS, raw=disc, indexes=indexes
    )


def test_signed_distance_queries_each_point_once_with_the_same_values(boxes):
    import open3d as o3d

    from spineflow.geometry.distance import SurfaceIndex, in_bounding_box, surface_distance

    disc, vertebrae = boxes
    vertebra = vertebrae[20]
    rng = np.random.default_rng(5)
    low, high = vertebra.vertices.min(axis=0), vertebra.vertices.max(axis=0)
    points = rng.uniform(low - 3.0, high + 3.0, (400, 3))
    index = SurfaceIndex(vertebra)
    scene = index.scene
    query = o3d.core.Tensor(points.astype(np.float32))
    expected = scene.compute_distance(query).numpy().astype(np.float64)
    boxed = in_bounding_box(points.astype(np.float32), vertebra)
    signed = scene.compute_signed_distance(query, nsamples=3).numpy().astype(np.float64)
    expected_signed = np.where(boxed, signed, expected)
    assert (expected_signed < 0).any() and (~boxed).any()
    assert np.array_equal(surface_distance(points, vertebra), expected)
    assert np.array_equal(surface_distance(points, vertebra, signed=True), expected_signed)
    assert np.array_equal(surface_distance(points, index, signed=True), expected_signed)
