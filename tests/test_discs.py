"""Adaptive disc smoothing: exact shared nodes, no penetration, valid closed discs."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import signed_volume, stored_case_mesh
from spineflow.config import default_config
from spineflow.discs.conforming import (
    DISC_CONFIG_SCHEMA,
    DiscParams,
    InterfaceRecord,
    conform_contact_faces,
    read_interface,
    smooth_disc,
    write_interface,
)
from spineflow.qc.metrics import default_contact_threshold as contact_threshold
from spineflow.geometry.distance import surface_distance
from spineflow.geometry.measures import flipped_face_mask
from spineflow.geometry.topology import merged_edge_counts, vertex_adjacency
from spineflow.qc.interface import face_geometry, interface_metrics
from spineflow.io.labels import disc_neighbours, load_label_map, vertebra_above
from spineflow.smoothing.params import resolve_vertebra_params
from spineflow.testing.phantom import make_spine_phantom
from spineflow.smoothing.kernels import taubin_smooth, uniform_laplacian
from spineflow.meshing.surfaces import structure_surfaces
from spineflow.smoothing.vertebra import smooth_vertebra

TPTBOX_MRI = Path(__file__).parent / "data" / "real" / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz"


def disc_params(preset: str) -> DiscParams:
    """The disc preset ``preset`` of the repository config."""
    return DiscParams.from_config(default_config(), preset)


def smoothed_spine(label_map, preset):
    """Raw meshes and {vertebra label: (raw, smoothed)} with the vertebra preset ``preset``."""
    meshes, _ = structure_surfaces(label_map)
    vertebrae = {}
    for name, raw in meshes.items():
        if not name.startswith("vertebra-"):
            continue
        label = int(name.split("-")[1])
        above = vertebra_above(label)
        discs = [
            meshes[f"disc-{d}"]
            for d in (100 + label, None if above is None else 100 + above)
            if d is not None and f"disc-{d}" in meshes
        ]
        params = resolve_vertebra_params(None, label, preset=preset)
        vertebrae[label] = (raw, smooth_vertebra(raw, label, discs, params, label_map.affine)[0])
    return meshes, vertebrae


@pytest.fixture(scope="module")
def tptbox():
    label_map = load_label_map(TPTBOX_MRI)
    meshes, vertebrae = smoothed_spine(label_map, "default")
    return label_map, meshes, vertebrae


def neighbours_of(disc_label, vertebrae):
    return {x: vertebrae[x] for x in disc_neighbours(disc_label) if x in vertebrae}


def stored_disc_case(name: str, disc: int, vertebrae: tuple[int, int]):
    """``tests/data/discs/{name}/case.npz`` (its README says what it is): the raw disc,
    {vertebra label: (raw, smoothed)} and the voxel -> world mm affine."""
    case = np.load(Path(__file__).parent / "data" / "discs" / name / "case.npz")
    labels = {
        v: (stored_case_mesh(case, f"vertebra{v}"), stored_case_mesh(case, f"vertebra{v}", "smoothed"))
        for v in vertebrae
    }
    return stored_case_mesh(case, f"disc{disc}"), labels, case["affine"]


def with_and_without_widening(name: str, disc: int, vertebrae: tuple[int, int]):
    """The stored case ``name`` smoothed by the default disc preset without and with the
    widening of poor fans after the quality step (``relax_needle_angle_deg`` 0 and as set):
    (raw, vertebrae, affine, params, smooth_disc's result without, with)."""
    from dataclasses import replace

    raw, neighbours, affine = stored_disc_case(name, disc, vertebrae)
    params = disc_params("default")
    without = smooth_disc(raw, disc, neighbours, replace(params, relax_needle_angle_deg=0.0), affine)
    return raw, neighbours, affine, params, without, smooth_disc(raw, disc, neighbours, params, affine)


def assert_shared_nodes_are_the_vertebrae(disc, records, vertebrae):
    """Every shared disc vertex is bit-identical to its smoothed vertebra node."""
    for record in records:
        np.testing.assert_array_equal(
            disc.vertices[record.disc_vertex],
            vertebrae[record.vertebra_label][1].vertices[record.vertebra_vertex],
        )


def assert_outside_vertebrae(points, vertebrae, limit_mm):
    """No point is more than ``limit_mm`` inside one of the smoothed ``vertebrae``."""
    from spineflow.geometry.distance import SurfaceIndex, inside_depth

    for _, smoothed in vertebrae.values():
        assert inside_depth(points, SurfaceIndex(smoothed)).max() <= limit_mm


def assert_valid_closed(mesh, raw):
    faces = mesh.faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2), "disc is not watertight and manifold"
    assert merged_edge_counts(mesh.vertices, faces) == (0, 0)
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices), "collapsed vertices"
    _, area, angle = face_geometry(mesh.vertices, faces)
    assert area.min() > 1e-6, f"near-zero face area {area.min()} mm^2"
    assert angle.min() > 0.01
    old = (faces < len(raw.vertices)).all(axis=1)  # faces on vertices appended to the disc
    assert not flipped_face_mask(raw.vertices, mesh.vertices, faces[old]).any()


@pytest.mark.parametrize("disc_label", [105, 106])
def test_default_shares_every_contact_vertex_exactly(tptbox, disc_label):
    label_map, meshes, vertebrae = tptbox
    raw = meshes[f"disc-{disc_label}"]
    nearby = neighbours_of(disc_label, vertebrae)
    assert len(nearby) == 2
    disc, records, info = smooth_disc(raw, disc_label, nearby, disc_params("default"), label_map.affine)
    assert [r.vertebra_label for r in records] == sorted(nearby)
    for record in records:
        smoothed_vertebra = nearby[record.vertebra_label][1]
        contact = np.flatnonzero(raw.vertex_data["outside_label"] == record.vertebra_label)
        assert len(contact) > 500
        own = record.disc_vertex[record.disc_vertex < len(raw.vertices)]
        assert np.array_equal(np.sort(own), contact)
        assert np.array_equal(
            disc.vertices[record.disc_vertex], smoothed_vertebra.vertices[record.vertebra_vertex]
        )
        assert np.array_equal(record.coordinates, disc.vertices[record.disc_vertex])
        assert len(np.unique(record.vertebra_vertex)) == len(record)
        assert np.all(disc.vertex_data["interface_vertebra"][contact] == record.vertebra_label)
    interface = disc.vertex_data["interface"] == 1
    assert interface.sum() == sum(len(r) for r in records)
    assert not np.array_equal(disc.vertices[~interface], raw.vertices[~interface])
    assert info.collapsed_vertices == 0 and info.missing == []


@pytest.mark.parametrize("disc_label", [105, 106])
def test_default_disc_stays_outside_vertebrae_and_valid(tptbox, disc_label):
    label_map, meshes, vertebrae = tptbox
    raw = meshes[f"disc-{disc_label}"]
    disc, _, _ = smooth_disc(
        raw, disc_label, neighbours_of(disc_label, vertebrae), disc_params("default"), label_map.affine
    )
    for _, smoothed_vertebra in vertebrae.values():
        signed = surface_distance(disc.vertices, smoothed_vertebra, signed=True)
        assert signed.min() > -0.05
    assert_valid_closed(disc, raw)


@pytest.fixture(
    scope="module", params=[((1.0, 1.0, 3.3), "PIR"), (1.5, "RAS")], ids=["1x1x3.3mm-PIR", "1.5mm-RAS"]
)
def phantom(request):
    spacing, orientation = request.param
    spine = make_spine_phantom(levels=(20, 21, 22), spacing_mm=spacing, orientation=orientation, seed=3)
    label_map = spine.label_map()
    meshes, vertebrae = smoothed_spine(label_map, "default")
    return spine, label_map, meshes, vertebrae


def mean_distance(mesh, truth):
    """Symmetric mean surface distance (mm) and its mesh-to-truth half."""
    to_truth = surface_distance(mesh.vertices, truth).mean()
    return 0.5 * (to_truth + surface_distance(truth.vertices, mesh).mean()), to_truth


@pytest.mark.parametrize("disc_label", [120, 121])
def test_default_on_phantom_matches_truth_and_shares_nodes(phantom, disc_label):
    spine, label_map, meshes, vertebrae = phantom
    name = f"disc-{disc_label}"
    raw = meshes[name]
    nearby = neighbours_of(disc_label, vertebrae)
    disc, records, info = smooth_disc(raw, disc_label, nearby, disc_params("default"), label_map.affine)
    for record in records:
        contact = np.flatnonzero(raw.vertex_data["outside_label"] == record.vertebra_label)
        own = record.disc_vertex[record.disc_vertex < len(raw.vertices)]
        assert np.array_equal(np.sort(own), contact) and len(contact) > 300
        assert np.array_equal(
            disc.vertices[record.disc_vertex],
            nearby[record.vertebra_label][1].vertices[record.vertebra_vertex],
        )
    for _, smoothed_vertebra in vertebrae.values():
        assert surface_distance(disc.vertices, smoothed_vertebra, signed=True).min() > -0.05
    assert_valid_closed(disc, raw)
    metrics = interface_metrics(disc, {x: v[1] for x, v in nearby.items()}, contact_threshold, raw=raw)
    assert metrics["shared_fraction"] == 1.0 and metrics["max_gap_mm"] == 0.0
    assert metrics["conforming_face_fraction"] > 0.98
    truth = spine.truth_mesh(name)
    volume_ratio = signed_volume(disc.vertices, disc.faces) / signed_volume(truth.vertices, truth.faces)
    assert abs(volume_ratio - 1.0) < 0.03
    smoothed_distance = mean_distance(disc, truth)
    raw_distance = mean_distance(raw, truth)
    assert smoothed_distance[0] <= raw_distance[0] and smoothed_distance[1] <= raw_distance[1]


def test_penetration_repair_projects_onto_the_vertebra(tptbox):
    label_map, meshes, vertebrae = tptbox
    raw = meshes["disc-105"]
    nearby = neighbours_of(105, vertebrae)
    # a vertebra 5 inflated by 1.5 mm along its normals swallows part of the disc wall
    raw5, smooth5 = nearby[5]
    normals = np.zeros_like(smooth5.vertices)
    a, b, c = (smooth5.vertices[smooth5.faces[:, k]] for k in range(3))
    for k in range(3):
        np.add.at(normals, smooth5.faces[:, k], np.cross(b - a, c - a))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    fat5 = smooth5.with_vertices(smooth5.vertices + 1.5 * normals)
    nearby = {5: (raw5, fat5), 6: nearby[6]}
    disc, records, info = smooth_disc(raw, 105, nearby, disc_params("default"), label_map.affine)
    assert info.projected_vertices > 0
    assert surface_distance(disc.vertices, fat5, signed=True).min() > -0.05
    record = records[0]
    assert np.array_equal(disc.vertices[record.disc_vertex], fat5.vertices[record.vertebra_vertex])


def test_paper_preset_reproduces_the_papers_steps(tptbox):
    label_map, meshes, vertebrae = tptbox
    raw = meshes["disc-105"]
    nearby = neighbours_of(105, vertebrae)
    params = DiscParams(**{**disc_params("paper").__dict__, "post_iterations": 0})
    disc, records, info = smooth_disc(raw, 105, nearby, params, label_map.affine)
    average = uniform_laplacian(vertex_adjacency(raw.faces, len(raw.vertices)))
    expected = taubin_smooth(raw.vertices, average, 0.5, -0.53, 30)
    centroid = expected.mean(axis=0)
    expected = centroid + 1.05 * (expected - centroid)
    interface = disc.vertex_data["interface"] == 1
    np.testing.assert_allclose(disc.vertices[~interface], expected[~interface], atol=1e-12)
    snapped = np.zeros(len(raw.vertices), dtype=bool)
    for label, (_, smoothed_vertebra) in nearby.items():
        near = surface_distance(expected, smoothed_vertebra) <= contact_threshold(label)
        snapped |= near
        record = next(r for r in records if r.vertebra_label == label)
        _, nearest = cKDTree(smoothed_vertebra.vertices).query(expected[record.disc_vertex])
        assert np.array_equal(record.vertebra_vertex, nearest)
        assert np.array_equal(
            disc.vertices[record.disc_vertex], smoothed_vertebra.vertices[record.vertebra_vertex]
        )
    assert np.array_equal(interface, snapped) and interface.sum() > 500
    # the post-pass keeps every snapped vertex exactly where it was snapped
    post, _, _ = smooth_disc(raw, 105, nearby, disc_params("paper"), label_map.affine)
    assert np.array_equal(post.vertices[interface], disc.vertices[interface])
    assert not np.allclose(post.vertices[~interface], disc.vertices[~interface])
    assert info.collapsed_vertices > 0  # the paper's many-to-one snapping, reproduced


def test_end_of_field_of_view_and_missing_vertebra(tptbox):
    label_map, meshes, vertebrae = tptbox
    raw = meshes["disc-106"]
    disc, records, info = smooth_disc(raw, 106, {6: vertebrae[6]}, disc_params("default"), label_map.affine)
    assert info.missing == [7] and info.single_neighbour
    assert any("vertebra 7" in note for note in info.notes)
    assert [r.vertebra_label for r in records] == [6]
    facing7 = raw.vertex_data["outside_label"] == 7
    assert not disc.vertex_data["interface"][facing7].any()
    assert np.all(disc.vertex_data["interface"][raw.vertex_data["outside_label"] == 6] == 1)
    assert_valid_closed(disc, raw)
    alone, records, info = smooth_disc(raw, 106, {}, disc_params("default"), label_map.affine)
    assert records == [] and info.missing == [6, 7] and not alone.vertex_data["interface"].any()
    assert_valid_closed(alone, raw)
    paper, records, info = smooth_disc(raw, 106, {6: vertebrae[6]}, disc_params("paper"), label_map.affine)
    assert info.missing == [7] and [r.vertebra_label for r in records] == [6]


def test_interface_record_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(4)
    coordinates = rng.normal(scale=80.0, size=(50, 3))
    record = InterfaceRecord(120, 20, np.arange(50) * 3, np.arange(50)[::-1].copy(), coordinates)
    path = tmp_path / "interfaces" / "disc-120_vertebra-20.csv"
    write_interface(path, record)
    back = read_interface(path)
    assert (back.disc_label, back.vertebra_label) == (120, 20)
    assert np.array_equal(back.disc_vertex, record.disc_vertex)
    assert np.array_equal(back.vertebra_vertex, record.vertebra_vertex)
    assert np.array_equal(back.coordinates, coordinates)
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_config_presets_and_thresholds():
    import jsonschema

    config = default_config()
    jsonschema.validate(config["discs"], DISC_CONFIG_SCHEMA)
    default = DiscParams.from_config(config)
    assert (default.method, default.dilation, default.max_displacement_voxels) == ("conforming", 0.0, 0.5)
    paper = DiscParams.from_config(config, "paper")
    assert (
        paper.iterations,
        paper.post_iterations,
        paper.max_displacement_voxels,
        paper.repair_rounds,
        paper.conform_faces,
    ) == (30, 10, None, 0, False)
    assert (paper.method, paper.dilation, paper.taubin_lambda, paper.taubin_mu) == ("paper", 0.05, 0.5, -0.53)
    bad = {**config["discs"], "overrides": {"dilaton": 0.1}}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, DISC_CONFIG_SCHEMA)
    with pytest.raises(ValueError):
        DiscParams(**{**default.__dict__, "method": "snap"})
    assert [contact_threshold(x) for x in (3, 5, 7, 8, 16, 17, 23, 24, 28)] == [
        0.6,
        0.6,
        0.6,
        0.7,
        0.7,
        0.8,
        0.8,
        0.8,
        0.8,
    ]
    assert [paper.threshold(x) for x in (3, 7, 8, 17, 28)] == [0.6, 0.6, 0.7, 0.8, 0.8]
    # nothing is merged with defaults of the package's own: a preset must be complete
    partial = {**config, "discs": {"preset": "paper", "presets": {"paper": {"iterations": 20}}}}
    with pytest.raises(ValueError, match="missing parameter"):
        DiscParams.from_config(partial)
    with pytest.raises(ValueError, match="unknown preset"):
        DiscParams.from_config({**config, "discs": {"preset": "nope", "presets": {}}})
    # one table: a one-label row placed first overrides that label
    custom = DiscParams.from_config(
        {
            **config,
            "contact_threshold_mm": [{"labels": [6, 6], "value": 0.9}] + config["contact_threshold_mm"],
        }
    )
    assert custom.threshold(6) == 0.9 and custom.threshold(7) == 0.6


def test_contact_vertex_without_partner_goes_onto_the_vertebra_surface(tptbox):
    label_map, meshes, vertebrae = tptbox
    raw = meshes["disc-105"]
    contact = np.flatnonzero(raw.vertex_data["outside_label"] == 6)
    lonely = contact[len(contact) // 2]
    vertices = raw.vertices.copy()
    vertices[lonely] += 1e-9  # no longer bit-identical to its vertebra vertex
    raw = raw.with_vertices(vertices)
    nearby = neighbours_of(105, vertebrae)
    disc, records, info = smooth_disc(raw, 105, nearby, disc_params("default"), label_map.affine)
    assert info.unmatched_contact_vertices == {5: 0, 6: 1}
    assert info.surface_pinned_vertices == 1
    assert lonely not in records[1].disc_vertex and len(records[1]) == len(contact) - 1
    gap = surface_distance(disc.vertices[[lonely]], nearby[6][1])
    assert gap[0] < 1e-4


def test_conform_contact_faces_restores_the_vertebra_triangulation(tptbox):
    label_map, meshes, vertebrae = tptbox
    raw = meshes["disc-106"]
    nearby = neighbours_of(106, vertebrae)
    disc, records, _ = smooth_disc(raw, 106, nearby, disc_params("default"), label_map.affine)
    partner = np.full(len(disc.vertices), -1, dtype=np.int64)
    for record in records:
        partner[record.disc_vertex] = record.vertebra_vertex
    interface = disc.vertex_data["interface"] == 1
    patch = np.flatnonzero(
        interface[disc.faces].all(axis=1)
        & (disc.vertex_data["interface_vertebra"][disc.faces] == 7).all(axis=1)
    )
    # flip the diagonal of one interior quad of the contact patch
    faces = disc.faces.copy()
    first = patch[len(patch) // 2]
    a, b, c = faces[first]
    second = next(
        f
        for f in patch
        if f != first
        and {int(b), int(a)} <= set(faces[f].tolist())
        and list(faces[f]).index(a) == (list(faces[f]).index(b) + 1) % 3
    )
    d = next(v for v in faces[second] if v not in (a, b))
    faces[first], faces[second] = [a, d, c], [d, b, c]
    flipped = type(disc)(disc.vertices, faces, disc.vertex_data)
    before = interface_metrics(flipped, {7: nearby[7][1]}, contact_threshold)
    fixed, _, patches, appended = conform_contact_faces(flipped, 106, 7, nearby[7][1], partner)
    after = interface_metrics(fixed, {7: nearby[7][1]}, contact_threshold)
    assert patches >= 1 and appended == 0
    assert after["conforming_face_fraction"] > before["conforming_face_fraction"]
    key = np.array([len(disc.vertices) ** 2, len(disc.vertices), 1])
    assert set((np.sort(fixed.faces, axis=1) @ key).tolist()) == set(
        (np.sort(disc.faces, axis=1) @ key).tolist()
    )


def test_default_disc_on_paper_smoothed_vertebrae():
    label_map = load_label_map(TPTBOX_MRI)
    meshes, vertebrae = smoothed_spine(label_map, "paper")
    for disc_label in (105, 106):
        raw = meshes[f"disc-{disc_label}"]
        nearby = neighbours_of(disc_label, vertebrae)
        disc, records, _ = smooth_disc(raw, disc_label, nearby, disc_params("default"), label_map.affine)
        metrics = interface_metrics(disc, {x: v[1] for x, v in nearby.items()}, contact_threshold, raw=raw)
        assert metrics["shared_fraction"] == 1.0 and metrics["penetrating_vertices"] == 0
        assert metrics["duplicate_collapses"] == 0 and metrics["zero_area_faces"] == 0
        assert_valid_closed(disc, raw)


def test_interface_csv_rows_are_the_repr_of_each_value(tmp_path):
    """write_interface's one-format rows == the former row-by-row ``str`` / ``repr`` text."""
    rng = np.random.default_rng(5)
    coordinates = rng.normal(scale=80.0, size=(40, 3))
    coordinates[:4] = [
        [0.1, -0.0, 1e16],
        [1e-5, 5e-324, -123.5],
        [2.0, 1e22, 0.0001],
        [np.nextafter(1.0, 2.0), -1e-300, 7.0],
    ]
    record = InterfaceRecord(123, 23, np.arange(40) * 7, np.arange(40)[::-1] + 10**9, coordinates)
    path = tmp_path / "disc-123_vertebra-23.csv"
    write_interface(path, record)
    rows = ["disc_label,vertebra_label,disc_vertex,vertebra_vertex,x,y,z"]
    for d, v, xyz in zip(record.disc_vertex, record.vertebra_vertex, coordinates):
        rows.append(
            ",".join(str(int(k)) for k in (123, 23, d, v)) + "," + ",".join(repr(float(c)) for c in xyz)
        )
    assert path.read_text(encoding="ascii") == "\n".join(rows) + "\n"
    assert np.array_equal(read_interface(path).coordinates, coordinates)
    empty = InterfaceRecord(123, 23, np.zeros(0, np.int64), np.zeros(0, np.int64))
    write_interface(path, empty)
    assert path.read_text(encoding="ascii") == rows[0] + "\n"


def test_closed_and_oriented_agrees_with_edge_counts(tptbox):
    from spineflow.geometry.topology import closed_and_oriented

    def by_counts(faces):  # the definition: every edge twice, every directed edge once
        directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        _, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
        _, directed_counts = np.unique(directed, axis=0, return_counts=True)
        return bool(np.all(counts == 2) and np.all(directed_counts == 1))

    faces = tptbox[1]["disc-105"].faces
    flipped = faces.copy()
    flipped[7] = flipped[7, ::-1]
    degenerate = faces.copy()
    degenerate[3, 1] = degenerate[3, 0]
    doubled = np.concatenate([faces, faces[:1, ::-1], faces[:1]])
    for case, expected in (
        (faces, True),
        (faces[1:], False),
        (flipped, False),
        (degenerate, False),
        (doubled, False),
    ):
        assert closed_and_oriented(case) == by_counts(case) == expected


def test_bounded_taubin_equals_clamped_single_taubin_steps(tptbox):
    """Taubin on the movable rows only == one full taubin_smooth step then the voxel clamp."""
    from spineflow.discs.conforming import _bounded_taubin

    label_map, meshes, _ = tptbox
    raw = meshes["disc-105"]
    average = uniform_laplacian(vertex_adjacency(raw.faces, len(raw.vertices)))
    movable = np.random.default_rng(6).random(len(raw.vertices)) < 0.6
    params = disc_params("default")
    start = raw.vertices + 0.3 * ~movable[:, None]
    to_voxel = np.linalg.inv(label_map.affine[:3, :3])
    low = (raw.vertices @ to_voxel.T)[movable] - params.max_displacement_voxels
    high = low + 2 * params.max_displacement_voxels
    expected = start.copy()
    for _ in range(params.iterations):
        expected = taubin_smooth(expected, average, params.taubin_lambda, params.taubin_mu, 1, movable)
        expected[movable] = np.clip(expected[movable] @ to_voxel.T, low, high) @ label_map.affine[:3, :3].T
    result = _bounded_taubin(start, raw.vertices, average, params, movable, label_map.affine)
    assert np.array_equal(result, expected)
    assert np.array_equal(result[~movable], start[~movable])


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_shared_vertebra_indexes_give_the_same_disc(tptbox, preset):
    """Two discs sharing one SurfaceIndex per vertebra == each disc building its own; an
    index of another mesh is not used."""
    from spineflow.geometry.distance import SurfaceIndex

    label_map, meshes, vertebrae = tptbox
    indexes = {label: SurfaceIndex(smooth) for label, (_, smooth) in vertebrae.items()}
    stale = {label: SurfaceIndex(raw) for label, (raw, _) in vertebrae.items()}
    for disc_label in (105, 106):
        nearby = neighbours_of(disc_label, vertebrae)
        alone = smooth_disc(
            meshes[f"disc-{disc_label}"], disc_label, nearby, disc_params(preset), label_map.affine
        )
        for given in (indexes, stale):
            shared = smooth_disc(
                meshes[f"disc-{disc_label}"], disc_label, nearby, disc_params(preset), label_map.affine, given
            )
            assert np.array_equal(shared[0].vertices, alone[0].vertices)
            assert np.array_equal(shared[0].faces, alone[0].faces)
            assert shared[2] == alone[2]
            for a, b in zip(shared[1], alone[1]):
                assert np.array_equal(a.vertebra_vertex, b.vertebra_vertex)
    assert "scene" in vars(indexes[6]) and "scene" not in vars(stale[6])


def test_unfold_steps_come_from_the_config_and_undo_a_fold():
    from spineflow.discs.conforming import _unfold
    from spineflow.io.ply import SurfaceMesh
    from spineflow.smoothing.kernels import uniform_laplacian

    config = default_config()
    assert DiscParams.from_config(config).unfold_steps == 20
    config["discs"]["presets"]["default"]["unfold_steps"] = 4
    assert DiscParams.from_config(config).unfold_steps == 4
    config["discs"]["presets"]["default"]["unfold_steps"] = -1
    with pytest.raises(ValueError, match="rounds must be >= 0"):
        DiscParams.from_config(config)
    # a 5 x 5 grid (1 mm) whose middle vertex is pushed 1.6 mm across its neighbours
    x, y = np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(25)], axis=1)
    index = np.arange(25).reshape(5, 5)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    raw = SurfaceMesh(vertices, faces)
    folded = vertices.copy()
    folded[12, 0] += 1.6
    free = np.zeros(25, dtype=bool)
    free[12] = True
    average = uniform_laplacian(vertex_adjacency(faces, 25))
    kept, moved, bad = _unfold(folded.copy(), raw, average, free, 0)
    assert (moved, bad) == (0, 2) and np.array_equal(kept, folded)  # two faces turned over
    fixed, moved, bad = _unfold(folded.copy(), raw, average, free, 20)
    assert (moved, bad) == (1, 0)
    assert 0 < fixed[12, 0] - 2.0 < 1.0  # pulled back toward raw, no further than needed


def test_disc_vertices_the_quality_step_moved_into_a_vertebra_go_back():
    # the disc's relaxation lands vertices on the disc's own surface, whose faces can dip
    # into a vertebra between outside vertices (a 0.7 mm phantom's disc-105: one vertex
    # 0.051 mm deep); such a vertex goes back, and so does nothing else
    from spineflow.discs.conforming import _undo_penetrations
    from spineflow.geometry.distance import SurfaceIndex, inside_depth
    from spineflow.geometry.measures import face_normals
    from spineflow.meshing.surfaces import mask_surface

    block = np.zeros((8, 8, 5), dtype=bool)
    block[1:7, 1:7, 1:4] = True
    vertebra = mask_surface(block, np.eye(4))
    top = vertebra.vertices[:, 2].max()
    x, y = np.meshgrid(np.linspace(2.0, 6.0, 9), np.linspace(2.0, 6.0, 9), indexing="ij")
    before = np.stack([x.ravel(), y.ravel(), np.full(x.size, top + 0.1)], axis=1)
    index = np.arange(81).reshape(9, 9)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    relaxed = before.copy()
    relaxed[40, 2] = top - 0.2  # 0.2 mm inside
    relaxed[41, :2] += 0.1  # moved along the surface, outside
    relaxed[10, 2] = top - 0.01  # inside, but within the limit
    free = np.ones(81, dtype=bool)
    free[50] = False
    relaxed[50, 2] = top - 0.3  # inside, but held: not the step's doing
    normals = face_normals(before, faces)
    indexes = {5: SurfaceIndex(vertebra)}
    out, count = _undo_penetrations(relaxed, before, faces, free, indexes, 0.025, before, normals)
    assert count == 1
    np.testing.assert_array_equal(out[40], before[40])
    changed = np.flatnonzero((out != relaxed).any(axis=1))
    assert changed.tolist() == [40]
    depth = inside_depth(out[free], indexes[5])
    assert depth.max() <= 0.025 + 1e-6
    same, none = _undo_penetrations(before, before, faces, free, indexes, 0.025, before, normals)
    assert none == 0 and same is before


def test_contact_vertex_of_an_ambiguous_cube_keeps_its_triangles_valid():
    # tests/data/discs/ambiguous_contact/README.md: a contact vertex with no bit-identical
    # vertebra vertex goes onto the vertebra surface from the middle of its shared
    # neighbours, not from the disc's smoothed position (which made a flipped 0.33 deg face)
    import json

    from spineflow.geometry.measures import face_normals
    from spineflow.io.ply import read_ply
    from spineflow.smoothing.relaxation import smallest_angles

    case = Path(__file__).parent / "data" / "discs" / "ambiguous_contact"
    raw = read_ply(case / "raw-disc-115.ply")
    vertebrae = {
        label: (
            read_ply(case / f"raw-vertebra-{label}.ply"),
            read_ply(case / f"smoothed-vertebra-{label}.ply"),
        )
        for label in (15, 16)
    }
    affine = np.asarray(json.loads((case / "affine.json").read_text())["affine"])
    disc, _, info = smooth_disc(raw, 115, vertebrae, disc_params("default"), affine)
    assert info.surface_pinned_vertices == 1 and info.unmatched_contact_vertices == {15: 0, 16: 1}
    n = len(raw.vertices)
    reference = np.concatenate([raw.vertices, disc.vertices[n:]])
    turned = np.einsum(
        "ij,ij->i", face_normals(reference, disc.faces), face_normals(disc.vertices, disc.faces)
    )
    assert (turned > 0).all()
    assert smallest_angles(disc.vertices, disc.faces).min() > 5.0
    lonely = np.flatnonzero((raw.vertex_data["outside_label"] == 16) & (disc.vertex_data["interface"] == 0))
    assert len(lonely) == 1
    assert surface_distance(disc.vertices[lonely], vertebrae[16][1])[0] < 1e-4


def test_a_fold_without_a_flipped_face_at_the_contact_border_is_unfolded():
    # tests/data/discs/folded_border/README.md: next to the contact patch the pinned nodes
    # (moved 0.57 mm by the vertebra's smoothing) and the bounded Taubin of the free ones
    # folded four faces over each other, none turned over against raw, so the unfolding
    # (flipped and zero-area faces only) left them; TetGen rejected the disc
    from spineflow.qc.metrics import self_intersecting_faces
    from spineflow.smoothing.relaxation import smallest_angles

    raw, vertebrae, affine = stored_disc_case("folded_border", 110, (10, 11))
    params = disc_params("default")
    disc, records, info = smooth_disc(raw, 110, vertebrae, params, affine)
    assert self_intersecting_faces(disc.vertices, disc.faces) == 0
    assert info.bad_faces == 0
    assert smallest_angles(disc.vertices, disc.faces).min() > 5.0
    # the shared nodes stay the vertebrae's, bit for bit
    for record in records:
        smoothed = vertebrae[record.vertebra_label][1]
        assert len(record) > 100
        shared = disc.vertices[record.disc_vertex]
        np.testing.assert_array_equal(shared, smoothed.vertices[record.vertebra_vertex])
    # the unfolding is what took the fold out: its four vertices (none moved before it also
    # tested crossings), before the relaxation
    assert info.unfolded_vertices == 4


def test_a_vertex_put_on_the_vertebra_surface_is_moved_along_it_off_a_flipped_face(monkeypatch):
    # tests/data/discs/pinned_flip/README.md: the disc's one contact vertex without a
    # vertebra partner, put on the vertebra surface and held, ended as the corner of a face
    # turned over against raw once the quality step had moved its free neighbours
    from spineflow.geometry.measures import face_normals
    from spineflow.smoothing.relaxation import smallest_angles

    raw, vertebrae, affine = stored_disc_case("pinned_flip", 119, (19, 20))
    disc, records, info = smooth_disc(raw, 119, vertebrae, disc_params("default"), affine)
    assert info.surface_pinned_vertices == 1 and info.reseated_vertices == 1
    n = len(raw.vertices)
    reference = np.concatenate([raw.vertices, disc.vertices[n:]])
    turned = np.einsum(
        "ij,ij->i", face_normals(reference, disc.faces), face_normals(disc.vertices, disc.faces)
    )
    assert (turned > 0).all() and info.bad_faces == 0
    assert smallest_angles(disc.vertices, disc.faces).min() > 5.0
    lonely = np.flatnonzero((raw.vertex_data["outside_label"] == 20) & (disc.vertex_data["interface"] == 0))
    assert len(lonely) == 1
    assert surface_distance(disc.vertices[lonely], vertebrae[20][1])[0] < 1e-4
    assert_shared_nodes_are_the_vertebrae(disc, records, vertebrae)
    # the reseating alone turns the face back; without it (and without the free vertices'
    # widening, which can turn it back too) the face stays turned over (what the test is for)
    from dataclasses import replace

    from spineflow.discs import conforming

    no_widening = replace(disc_params("default"), relax_needle_angle_deg=0.0)
    _, _, reseated_only = smooth_disc(raw, 119, vertebrae, no_widening, affine)
    assert reseated_only.bad_faces == 0 and reseated_only.reseated_vertices == 1
    monkeypatch.setattr(conforming, "reseat_surface_vertices", lambda vertices, *args: (vertices, 0))
    _, _, unreseated = smooth_disc(raw, 119, vertebrae, no_widening, affine)
    assert unreseated.bad_faces == 1


def test_widen_fans_raises_a_needle_fan_without_lowering_anything():
    """A vertex in line with two of its ring (a 0.5 deg needle) moves on its plane to a fan
    whose smallest angle is far larger, no other fan face goes below the angle asked for,
    the refused half-plane is never entered, and a fan already fine is left bit for bit."""
    from spineflow.smoothing.fan_search import widen_fans
    from spineflow.smoothing.relaxation import smallest_angles

    angles = np.radians(np.arange(6) * 60.0)
    ring = np.column_stack([np.cos(angles), np.sin(angles), np.zeros(6)])
    centre = np.array([[0.0, 0.0, 0.0]])
    vertices = np.vstack([centre, ring])
    faces = np.array([[0, 1 + k, 1 + (k + 1) % 6] for k in range(6)])
    raw = vertices.copy()
    moved_in = vertices.copy()
    moved_in[0] = [0.99, 0.0087, 0.0]  # next to ring vertex 1, almost on the edge to 2
    on_plane = lambda vertex, points: points * [1.0, 1.0, 0.0]  # noqa: E731
    before = smallest_angles(moved_in, faces)
    assert before.min() < 1.0
    widened, moved = widen_fans(moved_in, faces, np.array([0]), raw, 20.0, on_plane, count_below=True)
    after = smallest_angles(widened, faces)
    assert moved.tolist() == [0] and widened[0, 2] == 0.0
    assert after.min() > 20.0 and (after < 20.0).sum() <= (before < 20.0).sum()
    # candidates with y < 0 refused: it stays in y >= 0
    refuse = lambda points: points[:, 1] >= 0.0087  # noqa: E731
    kept, _ = widen_fans(moved_in, faces, np.array([0]), raw, 20.0, on_plane, refuse)
    assert kept[0, 1] >= 0.0087 and smallest_angles(kept, faces).min() > before.min()
    # the regular fan (all 60 deg) is left alone, the very same array returned
    same, none = widen_fans(vertices, faces, np.array([0]), raw, 20.0, on_plane)
    assert same is vertices and len(none) == 0


def test_a_needle_the_disc_surface_cannot_widen_is_widened_within_the_raw_bound():
    # tests/data/discs/rim_needle/README.md: a wall vertex in line with two shared rim nodes
    # (0.24 deg); widened off the disc's smoothed surface, within half a voxel of raw

    from spineflow.smoothing.relaxation import smallest_angles

    raw, vertebrae, affine, params, (needle, _, _), (disc, records, info) = with_and_without_widening(
        "rim_needle", 110, (10, 11)
    )
    assert smallest_angles(needle.vertices, needle.faces).min() < 1.0  # what the test is for
    assert info.widened_vertices == 1 and info.bad_faces == 0
    assert smallest_angles(disc.vertices, disc.faces).min() > 5.0
    moved = np.flatnonzero((disc.vertices != needle.vertices).any(axis=1))
    assert len(moved) == 1 and disc.vertex_data["interface"][moved[0]] == 0
    offset = (disc.vertices[moved[0]] - raw.vertices[moved[0]]) @ np.linalg.inv(affine[:3, :3]).T
    assert np.abs(offset).max() <= params.max_displacement_voxels + 1e-9
    assert_outside_vertebrae(disc.vertices[moved], vertebrae, params.penetration_tolerance / 2)
    assert_shared_nodes_are_the_vertebrae(disc, records, vertebrae)


def test_a_wall_vertex_put_on_a_vertebra_is_released_to_turn_its_flipped_fan_back():
    # tests/data/discs/released_flip/README.md: a wall vertex that went more than 0.025 mm into
    # vertebra 13 was put on its surface and held, and two of its faces stayed turned over

    from spineflow.geometry.distance import SurfaceIndex

    raw, vertebrae, _, params, (held, _, kept), (disc, records, info) = with_and_without_widening(
        "released_flip", 112, (12, 13)
    )
    assert kept.bad_faces == 2 and kept.projected_vertices == 1  # what the test is for
    assert info.bad_faces == 0 and info.widened_vertices == 1
    n = len(raw.vertices)
    assert not flipped_face_mask(raw.vertices, disc.vertices[:n], raw.faces).any()
    moved = np.flatnonzero((disc.vertices != held.vertices).any(axis=1))
    assert len(moved) == 1 and disc.vertex_data["interface"][moved[0]] == 0
    # it had been put on vertebra 13, and stays out of both vertebrae
    on_13 = SurfaceIndex(vertebrae[13][1])
    assert surface_distance(held.vertices[moved], on_13)[0] < 1e-4
    assert_outside_vertebrae(disc.vertices[moved], vertebrae, params.penetration_tolerance / 2)
    assert_shared_nodes_are_the_vertebrae(disc, records, vertebrae)


def test_faces_the_unfolding_left_crossing_and_turned_over_are_widened_back():
    # tests/data/discs/unfold_crossing/README.md: the unfolding of the bounded Taubin's
    # folds left 4 faces crossing each other, one turned over, which the quality step kept

    from spineflow.geometry.intersection import crossing_faces_mask

    raw, vertebrae, _, params, (folded, _, kept), (disc, records, info) = with_and_without_widening(
        "unfold_crossing", 123, (23, 24)
    )
    assert crossing_faces_mask(folded.vertices, folded.faces).sum() == 4  # what the test is for
    assert kept.bad_faces == 1 and kept.unfolded_vertices == 6
    assert not crossing_faces_mask(disc.vertices, disc.faces).any()
    assert info.bad_faces == 0 and info.widened_vertices >= 1
    moved = np.flatnonzero((disc.vertices != folded.vertices).any(axis=1))
    assert (disc.vertex_data["interface"][moved] == 0).all()
    assert_shared_nodes_are_the_vertebrae(disc, records, vertebrae)
