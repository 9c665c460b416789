"""Selective vertebra smoothing on the TPTBox MRI sample (SPINEPS, discs 105/106) and on voxels
of a known plane."""

import numpy as np
import pytest
from scipy import ndimage

from conftest import tilted_plane_grid, MRI, edge_counts, signed_volume, stored_case_mesh
from spineflow.config import deep_merge, default_config
from spineflow.geometry.distance import SurfaceIndex
from spineflow.geometry.measures import face_normals, turned_face_mask
from spineflow.geometry.topology import vertex_adjacency
from spineflow.io.labels import LabelMap, load_label_map
from spineflow.smoothing.params import resolve_vertebra_params
from spineflow.smoothing.kernels import taubin_smooth, uniform_laplacian
from spineflow.meshing.surfaces import structure_surfaces
from spineflow.smoothing.vertebra import conventional_vertebra, smooth_vertebra

ADJACENT = {5: (105,), 6: (105, 106), 7: (106,)}


@pytest.fixture(scope="module")
def sample():
    label_map = load_label_map(MRI)
    meshes, _ = structure_surfaces(label_map)
    scenes = {label: SurfaceIndex(meshes[f"disc-{label}"]) for label in (105, 106)}
    return label_map, meshes, scenes


_RESULTS: dict = {}


def run(sample, label, preset="paper", section=None, discs=None):
    """smooth_vertebra on the sample, memoised (the tests only read the results)."""
    label_map, meshes, scenes = sample
    key = (label, preset, repr(section), discs is None, id(sample))
    if key not in _RESULTS:
        config = None if section is None else deep_merge(default_config(), {"smoothing": section})
        params = resolve_vertebra_params(config, label, preset)
        chosen = [scenes[d] for d in ADJACENT[label]] if discs is None else discs
        _RESULTS[key] = smooth_vertebra(meshes[f"vertebra-{label}"], label, chosen, params, label_map.affine)
    return _RESULTS[key]


@pytest.mark.parametrize("label", [5, 6, 7])
def test_endplate_pass_leaves_unselected_vertices_bit_identical(sample, label):
    raw = sample[1][f"vertebra-{label}"]
    params = resolve_vertebra_params(None, label, "paper")
    smoothed, record = run(sample, label)
    selected = smoothed.vertex_data["endplate"] == 1
    average = uniform_laplacian(vertex_adjacency(raw.faces, len(raw.vertices)))
    taubin = taubin_smooth(
        raw.vertices, average, params.taubin_lambda, params.taubin_mu, params.taubin_iterations
    )
    assert np.array_equal(smoothed.vertices[~selected], taubin[~selected])
    assert np.abs(smoothed.vertices[selected] - taubin[selected]).max() > 0.05
    assert [p["name"] for p in record["passes"]] == ["taubin", "endplate_laplace"]
    # endplate first, without the whole-vertebra pass: unselected vertices stay raw
    section = {
        "preset": "paper",
        "overrides": {},
        "presets": {"paper": {"order": "endplate_first", "taubin_iterations": 0}},
    }
    smoothed, _ = run(sample, label, section=section)
    assert np.array_equal(smoothed.vertices[~selected], raw.vertices[~selected])


@pytest.mark.parametrize("label", [5, 6, 7])
def test_selection_is_the_surface_facing_the_discs(sample, label):
    label_map, meshes, _ = sample
    raw = meshes[f"vertebra-{label}"]
    smoothed, record = run(sample, label)
    selected = smoothed.vertex_data["endplate"] == 1
    assert record["contact_vertices"] == selected.sum() > 500
    outside = raw.vertex_data["outside_label"]
    facing = np.isin(outside, ADJACENT[label])
    # within one voxel of a disc voxel (voxel-index distance at the vertex)
    disc_voxels = np.isin(label_map.labels, ADJACENT[label])
    distance = ndimage.distance_transform_edt(~disc_voxels)
    inverse = np.linalg.inv(label_map.affine)
    index = raw.vertices @ inverse[:3, :3].T + inverse[:3, 3]
    near = ndimage.map_coordinates(distance, index.T, order=1) <= 1.0
    assert (facing | near)[selected].mean() >= 0.9
    for disc in ADJACENT[label]:  # each disc's facing surface is covered
        assert selected[outside == disc].mean() >= 0.95
    # nothing on the posterior elements: world +y is anterior (RAS); no selected vertex lies
    # more than one voxel (1.5 mm) posterior of the discs' posterior-most point
    disc_back = min(meshes[f"disc-{d}"].vertices[:, 1].min() for d in ADJACENT[label])
    assert raw.vertices[:, 1].min() < disc_back - 20.0  # the arch reaches far behind the discs
    assert raw.vertices[selected, 1].min() >= disc_back - 1.5


@pytest.mark.parametrize("preset", ["paper", "default"])
@pytest.mark.parametrize("label", [5, 6, 7])
def test_mesh_stays_closed_same_topology_and_vertex_order(sample, label, preset):
    raw = sample[1][f"vertebra-{label}"]
    smoothed, record = run(sample, label, preset)
    assert np.array_equal(smoothed.faces, raw.faces)
    assert edge_counts(smoothed.faces) == (0, 0, 0)
    for name in ("outside_label", "edge_axis"):
        assert np.array_equal(smoothed.vertex_data[name], raw.vertex_data[name])
    assert smoothed.vertex_data["endplate"].dtype == np.uint8
    flipped = turned_face_mask(raw.vertices, smoothed.vertices, raw.faces)
    assert record["flipped_faces"] == int(flipped.sum())
    assert record["max_displacement_mm"] > 0.1
    if preset == "default":
        assert not flipped.any()
        area = np.linalg.norm(face_normals(smoothed.vertices, smoothed.faces), axis=1) / 2
        assert area.min() > 1e-6
        volume = signed_volume(smoothed.vertices, smoothed.faces)
        assert abs(volume / signed_volume(raw.vertices, raw.faces) - 1) < 0.02
        fairing = record["passes"][0]
        assert fairing["solver_converged"] and len(fairing["solver_iterations"]) == 2
        assert abs(fairing["wall_volume_change"]) <= 0.01 * (1 + 1e-6)


@pytest.mark.parametrize("label", [5, 6, 7])
def test_default_moves_each_vertex_along_its_voxel_edge_by_at_most_half_a_voxel(sample, label):
    # the bounded fairing itself; the quality step after it slides vertices along the
    # faired surface (tests/test_relaxation.py)
    label_map, meshes, _ = sample
    raw = meshes[f"vertebra-{label}"]
    faired_only = {"presets": {"default": {"relax_iterations": 0}}}
    smoothed, _ = run(sample, label, "default", section=faired_only)
    step = (smoothed.vertices - raw.vertices) @ np.linalg.inv(label_map.affine[:3, :3]).T
    axis = raw.vertex_data["edge_axis"].astype(int)
    on_edge = axis < 3
    along = step[on_edge, axis[on_edge]]
    assert np.abs(along).max() <= 0.5 + 1e-9
    assert np.abs(along).max() > 0.4
    across = step[on_edge].copy()
    across[np.arange(len(across)), axis[on_edge]] = 0.0
    assert np.abs(across).max() < 1e-9
    assert np.array_equal(smoothed.vertices[~on_edge], raw.vertices[~on_edge])


def test_pass_orders_differ(sample):
    first, record_first = run(sample, 6)
    section = {"preset": "paper", "overrides": {6: {"order": "endplate_first"}}, "presets": {}}
    second, record_second = run(sample, 6, section=section)
    assert [p["name"] for p in record_second["passes"]] == ["endplate_laplace", "taubin"]
    assert record_first["order"] == "taubin_first" and record_second["order"] == "endplate_first"
    assert np.abs(first.vertices - second.vertices).max() > 0.05


@pytest.mark.parametrize(
    "preset, passes", [("paper", ["taubin"]), ("default", ["bounded_fairing", "relaxation"])]
)
def test_without_adjacent_disc_only_the_whole_vertebra_pass_runs(sample, preset, passes):
    smoothed, record = run(sample, 5, preset, discs=[])
    assert record["has_adjacent_disc"] is False
    assert record["contact_vertices"] == 0 and "no adjacent disc" in record["note"]
    assert [p["name"] for p in record["passes"]] == passes
    assert not smoothed.vertex_data["endplate"].any()
    with_disc, _ = run(sample, 5, preset)
    assert with_disc.vertex_data["endplate"].sum() > 500


def test_conventional_baseline_is_hc_laplace_on_every_vertex(sample):
    raw = sample[1]["vertebra-6"]
    conventional = conventional_vertebra(raw, 10)
    assert np.array_equal(conventional.faces, raw.faces)
    moved = np.linalg.norm(conventional.vertices - raw.vertices, axis=1) > 1e-6
    assert moved.mean() > 0.9
    assert signed_volume(conventional.vertices, raw.faces) < signed_volume(raw.vertices, raw.faces)
    smoothed, record = run(sample, 6, "conventional")
    assert np.array_equal(smoothed.vertices, conventional.vertices)
    assert record["passes"] == [{"name": "hc_laplace", "vertices": "all", "iterations": 10}]


def test_label_must_match_params(sample):
    label_map, meshes, scenes = sample
    with pytest.raises(ValueError, match="resolved for label 6"):
        smooth_vertebra(meshes["vertebra-5"], 5, [], resolve_vertebra_params(None, 6), label_map.affine)


def test_default_flattens_the_stairs_of_a_tilted_disc_contact():
    # vertebra below the plane n . x = 24.3 mm, disc above it, voxels 1 x 1 x 2 mm
    spacing, shape, index, normal, height = tilted_plane_grid()
    inner = np.all((index >= 3) & (index <= np.array(shape) - 4), axis=-1)
    labels = np.zeros(shape, dtype=np.int16)
    labels[inner & (height < 24.3)] = 5
    labels[inner & (height >= 24.3)] = 105
    affine = np.diag([*spacing, 1.0])
    meshes, _ = structure_surfaces(LabelMap(labels, affine, "spineps"))
    raw = meshes["vertebra-5"]
    patch = (raw.vertex_data["outside_label"] == 105) & np.all(
        (raw.vertices[:, :2] > 6) & (raw.vertices[:, :2] < 24), axis=1
    )
    errors = {}
    # the fairing's vertices (the quality step then slides them within the faired surface,
    # whose facets are not exactly the plane: tests/test_relaxation.py, benchmarks/fidelity.py)
    faired_only = deep_merge(
        default_config(), {"smoothing": {"presets": {"default": {"relax_iterations": 0}}}}
    )
    for preset in ("default", "paper"):
        smoothed, record = smooth_vertebra(
            raw, 5, [meshes["disc-105"]], resolve_vertebra_params(faired_only, 5, preset), affine
        )
        assert record["contact_vertices"] >= patch.sum() > 200
        errors[preset] = np.abs(smoothed.vertices[patch] @ normal - 24.3).mean()
    raw_error = np.abs(raw.vertices[patch] @ normal - 24.3).mean()
    assert errors["default"] < 0.25 * raw_error
    # a plane is the paper's best case (the masked Laplace relaxes the patch to a membrane);
    # the default is still closer, and on concave endplates far closer (benchmarks/fidelity.py)
    assert errors["default"] < errors["paper"]


def test_raw_mesh_read_back_from_ply_smooths_identically(sample, tmp_path):
    from spineflow.io.ply import read_ply, write_ply

    label_map, meshes, scenes = sample
    write_ply(tmp_path / "vertebra-6.ply", meshes["vertebra-6"])
    again = read_ply(tmp_path / "vertebra-6.ply")
    params = resolve_vertebra_params(None, 6)
    from_file, _ = smooth_vertebra(again, 6, [scenes[105], scenes[106]], params, label_map.affine)
    in_memory, _ = run(sample, 6, "default")
    assert np.array_equal(from_file.vertices, in_memory.vertices)


def test_default_levels_the_endplate_steps_of_thick_axial_slices():
    """Axial 3 mm slices cut across the endplates: the default preset measures each endplate
    move along the patch axis in voxels (``patch_data_units: voxel``), so the stair steps
    level instead of staying terraced. Against the phantom's true surface its endplate error
    beats the paper's preset and the same fairing with the pull measured in mm (measured:
    raw 0.690, paper 0.525, mm 0.437, voxel 0.336 mm)."""
    from spineflow.testing.fidelity import score_surface
    from spineflow.testing.phantom import make_spine_phantom

    phantom = make_spine_phantom(levels=(23, 24), spacing_mm=(1.0, 1.0, 3.0), orientation="RAS", seed=3)
    label_map = phantom.label_map()
    raw, _ = structure_surfaces(label_map)
    truth = phantom.truth_mesh("vertebra-23")
    discs = [raw["disc-123"]]
    error_mm = {}
    for name, preset, section in (
        ("paper", "paper", None),
        ("mm", "default", {"presets": {"default": {"patch_data_units": "mm"}}}),
        ("voxel", "default", None),
    ):
        config = None if section is None else deep_merge(default_config(), {"smoothing": section})
        params = resolve_vertebra_params(config, 23, preset)
        mesh, record = smooth_vertebra(raw["vertebra-23"], 23, discs, params, label_map.affine)
        error_mm[name] = score_surface(mesh, truth)["endplate_mean"]
    assert record["passes"][0]["patch_data_units"] == "voxel"
    assert error_mm["voxel"] < 0.75 * error_mm["paper"], error_mm
    assert error_mm["voxel"] < 0.85 * error_mm["mm"], error_mm
    assert error_mm["voxel"] < 0.4, error_mm


def test_vertices_the_fairing_takes_to_one_voxel_centre_are_parted():
    """Two vertices on the two x-edges that end at one voxel centre, both moved the full half
    voxel, are one point twice: each goes back 0.02 of its edge; a third vertex at the end of
    its edge, alone there, and one short of it keep their steps."""
    from spineflow.smoothing.vertebra import part_coincident_edge_ends

    spacing = np.array([0.6, 0.6, 2.5])
    raw = np.array([[0.3, 0.0, 0.0], [-0.3, 0.0, 0.0], [0.0, 1.25, 5.0], [3.0, 0.0, 0.0]])
    directions = np.array([[0.6, 0, 0], [0.6, 0, 0], [0, 0, 2.5], [0.6, 0, 0]])
    step = np.array([-0.5, 0.5, 0.5, 0.3])
    assert np.allclose(raw[0] + step[0] * directions[0], raw[1] + step[1] * directions[1])
    parted, count = part_coincident_edge_ends(raw, directions, step, 0.5)
    assert count == 2
    assert np.array_equal(parted, [-0.48, 0.48, 0.5, 0.3])
    moved = raw + parted[:, None] * directions
    assert np.linalg.norm(moved[0] - moved[1]) == pytest.approx(0.04 * spacing[0])
    assert part_coincident_edge_ends(raw, directions, np.array([-0.5, 0.4, 0.5, 0.3]), 0.5)[1] == 0


def stored_vertebra_case(name: str, keys: tuple[str, ...]):
    """``tests/data/vertebrae/{name}/case.npz`` (its README says what it is): the raw meshes
    of ``keys`` (e.g. ``vertebra21``, ``disc120``) and the voxel -> world mm affine."""
    from pathlib import Path

    case = np.load(Path(__file__).parent / "data" / "vertebrae" / name / "case.npz")
    return [stored_case_mesh(case, key) for key in keys], case["affine"]


def test_a_needle_the_relaxation_keeps_is_widened_by_its_unshared_corners():
    """tests/data/vertebrae/ragged_needle/README.md: a voxel-sized bump of a ragged border,
    which the fairing draws to one point, leaves a 1.37 deg needle after the quality step.
    Its unshared corners move (and only they): every triangle then >= 5 deg, no face turned
    over, each moved vertex within half a voxel of raw per voxel axis and not more than
    NEEDLE_DISC_DEPTH_MM into a raw disc; the rest bit-identical."""
    from dataclasses import replace

    from spineflow.geometry.distance import inside_depth, surface_distance
    from spineflow.geometry.measures import smallest_angles
    from spineflow.io.labels import DISC_LABELS
    from spineflow.smoothing.vertebra import NEEDLE_DISC_DEPTH_MM

    (raw, *discs), affine = stored_vertebra_case("ragged_needle", ("vertebra21", "disc120", "disc121"))
    params = resolve_vertebra_params(None, 21, "default")
    assert params.relax_needle_angle_deg == 5.0
    kept, _ = smooth_vertebra(raw, 21, discs, replace(params, relax_needle_angle_deg=0.0), affine)
    assert smallest_angles(kept.vertices, raw.faces).min() < 2.0  # what the test is for
    widened, record = smooth_vertebra(raw, 21, discs, params, affine)
    relaxation = next(p for p in record["passes"] if p["name"] == "relaxation")
    moved = np.flatnonzero((widened.vertices != kept.vertices).any(axis=1))
    assert 1 <= len(moved) == relaxation["widened_vertices"] <= 6
    assert smallest_angles(widened.vertices, raw.faces).min() > 5.0
    assert record["flipped_faces"] == 0
    assert not np.isin(raw.vertex_data["outside_label"][moved], sorted(DISC_LABELS)).any()
    # each moved vertex is on the faired surface, or within half a voxel of raw per axis
    faired, _ = smooth_vertebra(raw, 21, discs, replace(params, relax_iterations=0), affine)
    on_faired = surface_distance(widened.vertices[moved], SurfaceIndex(faired)) < 1e-4
    offset = (widened.vertices[moved] - raw.vertices[moved]) @ np.linalg.inv(affine[:3, :3]).T
    in_box = np.abs(offset).max(axis=1) <= params.bound_voxels + 1e-9
    assert (on_faired | in_box).all()
    for disc in discs:
        assert inside_depth(widened.vertices[moved], SurfaceIndex(disc)).max() <= NEEDLE_DISC_DEPTH_MM


def test_a_fin_the_fairing_folds_flat_is_opened_and_tetgen_takes_the_vertebra():
    """tests/data/vertebrae/flat_fold/README.md: four faces of the disc-facing patch folded
    flat (coplanar, facing opposite ways), which TetGen rejects; the needle search, which also
    takes such faces and the patch's inner vertices, opens them: no fold, no crossing, no face
    turned over, and TetGen meshes the vertebra keeping its surface."""
    from dataclasses import replace

    from spineflow.fe.tetra import tetrahedralise_structure
    from spineflow.geometry.intersection import crossing_faces_mask
    from spineflow.geometry.measures import coplanar_fold_mask

    (raw, *discs), affine = stored_vertebra_case("flat_fold", ("vertebra23", "disc122", "disc123"))
    params = resolve_vertebra_params(None, 23, "default")
    folded, _ = smooth_vertebra(raw, 23, discs, replace(params, relax_needle_angle_deg=0.0), affine)
    assert coplanar_fold_mask(folded.vertices, raw.faces).sum() == 4  # what the test is for
    opened, record = smooth_vertebra(raw, 23, discs, params, affine)
    assert not coplanar_fold_mask(opened.vertices, raw.faces).any()
    assert not crossing_faces_mask(opened.vertices, raw.faces).any()
    assert record["flipped_faces"] == 0
    moved = np.flatnonzero((opened.vertices != folded.vertices).any(axis=1))
    assert 1 <= len(moved) <= 4
    nodes, tets = tetrahedralise_structure(opened.vertices, raw.faces, "vertebra-23")
    assert len(tets) > 0 and np.array_equal(nodes[: len(raw.vertices)], opened.vertices)


def test_coplanar_fold_mask_finds_faces_folded_flat_onto_a_neighbour_only():
    """Two triangles on one edge, the far corner of the second in the first's plane on the
    same side (folded flat, facing opposite ways): both marked, by the compiled pass and by
    numpy on rows; lifted 1e-6 mm off that plane, or unfolded into one flat sheet, neither."""
    from spineflow.geometry.measures import coplanar_fold_mask
    from spineflow.geometry.topology import edge_neighbour_faces

    faces = np.array([[0, 1, 2], [1, 0, 3]])
    neighbours = edge_neighbour_faces(faces)
    assert neighbours.tolist() == [[1, -1, -1], [0, -1, -1]]
    flat_fold = np.array([[0.0, 0, 0], [1, 0, 0], [0.3, 1, 0], [0.6, 0.8, 0]])
    lifted = flat_fold.copy()
    lifted[3, 2] = 1e-6
    sheet = flat_fold.copy()
    sheet[3, 1] = -0.8
    for vertices, expected in ((flat_fold, [True, True]), (lifted, [False, False]), (sheet, [False, False])):
        assert coplanar_fold_mask(vertices, faces).tolist() == expected
        assert coplanar_fold_mask(vertices, faces, np.array([0, 1]), neighbours).tolist() == expected
    assert coplanar_fold_mask(flat_fold, faces, np.array([1]), neighbours).tolist() == [True]


def test_coplanar_folds_compiled_equal_numpy_and_the_qc_counts_them():
    # tests/data/vertebrae/flat_fold: the faired vertebra without the needle search has 4
    # faces folded flat; the compiled pass and numpy over all rows mark the same faces
    from dataclasses import replace

    from spineflow.geometry.measures import coplanar_fold_mask
    from spineflow.geometry.topology import edge_neighbour_faces

    (raw, *discs), affine = stored_vertebra_case("flat_fold", ("vertebra23", "disc122", "disc123"))
    params = replace(resolve_vertebra_params(None, 23, "default"), relax_needle_angle_deg=0.0)
    folded, _ = smooth_vertebra(raw, 23, discs, params, affine)
    every = np.arange(len(raw.faces))
    compiled = coplanar_fold_mask(folded.vertices, raw.faces)
    numpy_rows = coplanar_fold_mask(folded.vertices, raw.faces, every, edge_neighbour_faces(raw.faces))
    assert compiled.sum() == 4 and np.array_equal(compiled, numpy_rows)
    # the QC counts them (its crossing count does not)
    from spineflow.qc.metrics import mesh_metrics

    row = mesh_metrics(folded.vertices, raw.faces, raw)
    assert row["folded_faces"] == 4 and row["self_intersecting_faces"] == 0
