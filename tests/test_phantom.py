"""Synthetic spine phantom: label map, true surfaces, truth regions, orientations."""

import numpy as np
import open3d as o3d
import pytest

from spineflow.io.labels import CRANIOCAUDAL_ORDER, load_label_map
from spineflow.io.ply import SurfaceMesh
from spineflow.testing.phantom import (
    REGION_ENDPLATE,
    REGION_RIDGE,
    banded_field,
    build_spine,
    load_phantom_truth,
    make_spine_phantom,
    orientation_affine,
    spine_levels,
    voxelise,
    write_demo_phantoms,
)


def _volume(mesh: SurfaceMesh) -> float:
    v, f = mesh.vertices, mesh.faces
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def _distance(mesh: SurfaceMesh, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _centroids(labels: np.ndarray, affine: np.ndarray) -> dict[int, np.ndarray]:
    out = {}
    for label in np.unique(labels)[1:]:
        index = np.argwhere(labels == label).astype(float).mean(axis=0)
        out[int(label)] = affine[:3, :3] @ index + affine[:3, 3]
    return out


@pytest.fixture(scope="module")
def phantom():
    return make_spine_phantom()


def test_label_map_has_every_vertebra_and_disc(phantom):
    present = set(np.unique(phantom.labels).tolist())
    assert present == {0, 20, 21, 22, 23, 24, 120, 121, 122, 123}
    assert phantom.labels.dtype == np.int16
    assert np.allclose(np.linalg.norm(phantom.affine[:3, :3], axis=0), [1.0, 1.0, 3.3])
    # PIR: i points posterior (-y), j inferior (-z), k right (+x)
    assert phantom.affine[1, 0] == -1.0 and phantom.affine[2, 1] == -1.0 and phantom.affine[0, 2] == 3.3
    for label in present - {0}:
        assert (phantom.labels == label).sum() > 2000


def test_true_surfaces_are_closed_and_outward(phantom):
    for name in ("vertebra-21", "disc-121"):
        mesh = phantom.truth_mesh(name)
        f = mesh.faces
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert np.all(counts == 2), f"{name}: edges not in exactly two faces"
        assert _volume(mesh) > 0


def test_disc_and_vertebra_truth_coincide_at_the_contact(phantom):
    vertebra = phantom.truth_mesh("vertebra-21")
    endplate = vertebra.vertices[vertebra.vertex_data["region"] == REGION_ENDPLATE]
    above, below = (phantom.truth_mesh(n) for n in ("disc-120", "disc-121"))
    to_above, to_below = _distance(above, endplate), _distance(below, endplate)
    assert np.minimum(to_above, to_below).max() < 0.05
    # both endplates are in contact, each with a large patch
    assert (to_above < 0.05).sum() > 10000 and (to_below < 0.05).sum() > 10000
    # the disc's own contact region lies on the vertebra surface too
    disc = phantom.truth_mesh("disc-120")
    contact = disc.vertices[disc.vertex_data["region"] == REGION_ENDPLATE]
    assert (
        np.minimum(_distance(vertebra, contact), _distance(phantom.truth_mesh("vertebra-20"), contact)).max()
        < 0.05
    )


def test_top_vertebra_touches_only_the_disc_below(phantom):
    top = phantom.truth_mesh("vertebra-20")
    endplate = top.vertices[top.vertex_data["region"] == REGION_ENDPLATE]
    assert len(endplate) > 10000
    assert _distance(phantom.truth_mesh("disc-120"), endplate).max() < 0.05


def test_ridge_region_lies_on_the_rims_and_processes(phantom):
    structure = phantom.structures["vertebra-21"]
    mesh = phantom.truth_mesh("vertebra-21")
    region = mesh.vertex_data["region"]
    ridge = mesh.vertices[region == REGION_RIDGE]
    assert 0.05 < len(ridge) / len(region) < 0.4
    # the endplate rim: vertices within 1 mm of both an endplate surface and the body wall
    upper, lower = structure.endplates
    body_values = structure.parts[0].values(mesh.vertices)
    rim = (np.abs(body_values[:, 2]) < 0.5) & (
        (np.abs(upper.height(mesh.vertices)) < 0.5) | (np.abs(lower.height(mesh.vertices)) < 0.5)
    )
    assert rim.sum() > 1000
    assert np.all(region[rim] == REGION_RIDGE)


def test_voxel_volume_matches_true_volume(phantom):
    voxel = abs(np.linalg.det(phantom.affine[:3, :3]))
    for name in ("vertebra-21", "disc-121"):
        label = phantom.structures[name].label
        true_volume = _volume(phantom.truth_mesh(name))
        assert abs((phantom.labels == label).sum() * voxel / true_volume - 1.0) < 0.03


def test_endplates_are_tilted_5_to_15_degrees():
    structures = build_spine()
    for name, structure in structures.items():
        for endplate in structure.endplates:
            tilt = np.degrees(np.arccos(abs(endplate.normal[2])))
            assert 5.0 <= tilt <= 15.0, f"{name}: endplate tilt {tilt:.1f} degrees"


def test_orientations_give_the_same_world_geometry(phantom):
    # same spacing per world axis: the same voxel centres, so identical centroids
    ras, ras_affine = voxelise(phantom.structures, (3.3, 1.0, 1.0), "RAS")
    reference = _centroids(phantom.labels, phantom.affine)
    same = _centroids(ras, ras_affine)
    assert same.keys() == reference.keys()
    for label in reference:
        assert np.allclose(same[label], reference[label], atol=1e-6)
        assert (ras == label).sum() == (phantom.labels == label).sum()
    # another orientation and spacing: centroids within half a voxel
    lps, lps_affine = voxelise(phantom.structures, 1.5, "LPS")
    other = _centroids(lps, lps_affine)
    for label in reference:
        assert np.linalg.norm(other[label] - reference[label]) < 0.75


def test_orientation_affine_codes():
    affine, shape = orientation_affine("LPS", (1.0, 2.0, 0.5), np.zeros(3), np.array([10.0, 10.0, 10.0]))
    assert shape == (11, 6, 21)
    assert np.allclose(affine[:3, :3], np.diag([-1.0, -2.0, 0.5]))
    assert np.allclose(affine[:3, :3] @ np.array([10, 5, 0]) + affine[:3, 3], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        orientation_affine("PIA", 1.0, np.zeros(3), np.ones(3))


def test_spine_levels_and_level_checks():
    levels = spine_levels(3, 24)
    assert len(levels) == 22 and levels[0] == 3 and levels[-1] == 24
    assert 28 not in levels and 25 not in levels
    assert list(levels) == sorted(levels, key=CRANIOCAUDAL_ORDER.index)
    with pytest.raises(ValueError):
        build_spine((20, 22))
    with pytest.raises(ValueError):
        build_spine((21, 20))


def test_full_spine_voxelises_without_overlap():
    structures = build_spine(spine_levels(3, 24), seed=5)
    labels, _ = voxelise(structures, 2.0, "RAS")  # raises if two structures overlap
    assert len(np.unique(labels)) - 1 == 22 + 21


def test_save_and_load_round_trip(tmp_path):
    phantom = make_spine_phantom(
        levels=(23, 24), spacing_mm=1.5, orientation="RAS", seed=3, truth_step_mm=0.5
    )  # coarse truth: this test is about I/O
    phantom.save(tmp_path / "subject")
    label_map, truth = load_phantom_truth(tmp_path / "subject")
    assert np.array_equal(label_map.labels, phantom.labels)
    assert np.allclose(label_map.affine, phantom.affine)
    assert sorted(truth) == ["disc-123", "vertebra-23", "vertebra-24"]
    original = phantom.truth_mesh("vertebra-23")
    assert np.array_equal(truth["vertebra-23"].vertices, original.vertices)
    assert np.array_equal(truth["vertebra-23"].vertex_data["region"], original.vertex_data["region"])


def test_banded_field_equals_the_full_field_near_the_surface():
    structure = build_spine((21, 22), seed=1)["vertebra-21"]
    low, high = structure.bounds()
    affine = np.diag([0.5, 0.5, 0.5, 1.0])
    affine[:3, 3] = low - 2.0
    shape = tuple(np.ceil((high - low + 4.0) / 0.5).astype(int))
    banded = banded_field(structure.evaluate, affine, shape)
    index = np.argwhere(np.ones(shape, dtype=bool)).astype(float)
    full = structure.evaluate(index * 0.5 + affine[:3, 3]).reshape(shape)
    assert np.array_equal(banded < 0, full < 0)
    near = np.abs(full) < 0.5
    assert near.sum() > 10000
    assert np.allclose(banded[near], full[near], atol=1e-5)


def test_demo_phantoms_are_readable_label_maps(tmp_path):
    written = write_demo_phantoms(tmp_path, n=2)
    assert [subject for subject, _ in written] == ["synthetic-lumbar-pir", "synthetic-lumbar-ras"]
    first = load_label_map(written[0][1])
    second = load_label_map(written[1][1])
    assert first.structure_labels() == second.structure_labels() == [20, 21, 22, 23, 24, 120, 121, 122, 123]
    assert np.allclose(first.spacing_mm, [1.0, 1.0, 3.3]) and np.allclose(second.spacing_mm, 1.5)


def test_osteophytes_are_sharp_closed_and_keep_the_contact_exact():
    phantom = make_spine_phantom(
        levels=(21, 22), spacing_mm=1.0, orientation="RAS", seed=4, osteophyte_mm=3.0
    )
    plain = make_spine_phantom(levels=(21, 22), spacing_mm=1.0, orientation="RAS", seed=4)
    bounds = [s.bounds() for s in plain.structures.values()]
    lower = np.min([b[0] for b in bounds], axis=0) - 6.0
    upper = np.max([b[1] for b in bounds], axis=0) + 6.0
    spurred, _ = voxelise(phantom.structures, 1.0, "RAS", lower=lower, upper=upper)
    assert spurred.shape == plain.labels.shape
    assert (spurred == 21).sum() > (plain.labels == 21).sum()
    assert np.array_equal(spurred == 121, plain.labels == 121)
    structure = phantom.structures["vertebra-21"]
    spurs = structure.parts[5:]
    assert len(spurs) == 2
    mesh = phantom.truth_mesh("vertebra-21")
    f = mesh.faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    assert np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2)
    region = mesh.vertex_data["region"]
    # spur tips: on the spur's surface where it has thinned to nothing
    for spur in spurs:
        values = spur.values(mesh.vertices)
        tip = (np.abs(values.max(axis=1)) < 0.05) & (values[:, 1] > -0.5)
        assert tip.sum() > 50
        assert np.all(region[tip] == REGION_RIDGE)
    endplate = mesh.vertices[region == REGION_ENDPLATE]
    assert _distance(phantom.truth_mesh("disc-121"), endplate).max() < 0.05
