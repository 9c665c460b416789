"""The quality step: tangential relaxation keeps the surface, rims and the shared interface."""

import dataclasses

import numpy as np
import pytest

from conftest import CT, MRI, TOTALSEG, TOTALSEG_DISCS, signed_volume
from spineflow.config import default_config
from spineflow.discs.conforming import DiscParams, smooth_disc
from spineflow.geometry.distance import SurfaceIndex, surface_distance
from spineflow.io.labels import disc_neighbours, load_label_map, vertebra_above
from spineflow.meshing.surfaces import mask_surface, structure_surfaces
from spineflow.smoothing.params import resolve_vertebra_params
from spineflow.smoothing.relaxation import RelaxParams, border_lines, relax_surface, smallest_angles
from spineflow.smoothing.vertebra import smooth_vertebra
from spineflow.testing.phantom import make_spine_phantom


def config_with(vertebra: dict | None = None, disc: dict | None = None) -> dict:
    """The repository config with the default presets' values replaced."""
    config = default_config()
    config["smoothing"]["presets"]["default"].update(vertebra or {})
    config["discs"]["presets"]["default"].update(disc or {})
    return config


NO_RELAX = config_with({"relax_iterations": 0}, {"relax_iterations": 0})
# the default vertebra preset's relaxation (config/config.yaml)
DEFAULT_RELAX = RelaxParams.from_preset(resolve_vertebra_params(default_config(), 20))


def smoothed_structures(label_map, config=None):
    """{name: (raw, smoothed)} of every vertebra and disc, default presets; and the disc
    interface records {disc name: records}."""
    raw, _ = structure_surfaces(label_map)
    present = {int(n.split("-")[1]) for n in raw if n.startswith("vertebra-")}
    vertebrae, out = {}, {}
    for name, mesh in raw.items():
        if not name.startswith("vertebra-"):
            continue
        label = int(name.split("-")[1])
        above = vertebra_above(label, present)
        discs = [
            raw[f"disc-{d}"]
            for d in (100 + label, None if above is None else 100 + above)
            if d is not None and f"disc-{d}" in raw
        ]
        params = resolve_vertebra_params(config, label)
        vertebrae[label] = (mesh, smooth_vertebra(mesh, label, discs, params, label_map.affine)[0])
        out[name] = vertebrae[label]
    records = {}
    disc_params = DiscParams.from_config(config or default_config())
    for name, mesh in raw.items():
        if not name.startswith("disc-"):
            continue
        label = int(name.split("-")[1])
        nearby = {v: vertebrae[v] for v in disc_neighbours(label, present) if v in vertebrae}
        disc, records[name], _ = smooth_disc(mesh, label, nearby, disc_params, label_map.affine)
        out[name] = (mesh, disc)
    return out, records


def quality(mesh):
    angles = smallest_angles(mesh.vertices, mesh.faces)
    return float(angles.min()), float(np.percentile(angles, 1))


@pytest.fixture(scope="module")
def mri():
    return smoothed_structures(load_label_map(MRI))


@pytest.fixture(scope="module")
def phantom_iso():
    # a phantom nobody tuned on: seed 5, 1.25 mm voxels, LPS
    label_map = make_spine_phantom(
        levels=(21, 22, 23), spacing_mm=(1.25, 1.25, 1.25), orientation="LPS", seed=5
    ).label_map()
    return label_map, smoothed_structures(label_map)


def test_smallest_angles_equal_the_corner_angles():
    rng = np.random.default_rng(0)
    vertices = rng.random((40, 3))
    faces = np.array([f for f in rng.integers(0, 40, (200, 3)) if len(set(f)) == 3])
    corners = vertices[faces]
    expected = []
    for k in range(3):
        a = corners[:, (k + 1) % 3] - corners[:, k]
        b = corners[:, (k + 2) % 3] - corners[:, k]
        expected.append(
            np.degrees(
                np.arccos(
                    np.clip(
                        np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1),
                        -1,
                        1,
                    )
                )
            )
        )
    np.testing.assert_allclose(smallest_angles(vertices, faces), np.min(expected, axis=0), atol=1e-6)


@pytest.mark.parametrize("name", ["vertebra-5", "vertebra-6", "vertebra-7", "disc-105", "disc-106"])
def test_angle_targets_on_the_mri_sample(mri, name):
    structures, _ = mri
    smallest, p1 = quality(structures[name][1])
    assert smallest >= 5.0, f"{name}: smallest angle {smallest:.2f} deg"
    assert p1 >= 20.0, f"{name}: 1st percentile {p1:.2f} deg"


@pytest.mark.parametrize(
    "path, scheme, discs", [(CT, "spineps", None), (TOTALSEG, "totalsegmentator", TOTALSEG_DISCS)]
)
def test_angle_targets_on_the_ct_samples(path, scheme, discs):
    structures, _ = smoothed_structures(load_label_map(path, scheme, discs))
    for name, (_, mesh) in structures.items():
        smallest, p1 = quality(mesh)
        assert smallest >= 5.0, f"{name}: smallest angle {smallest:.2f} deg"
        assert p1 >= 20.0, f"{name}: 1st percentile {p1:.2f} deg"


def test_angle_targets_on_an_unseen_phantom(phantom_iso):
    _, (structures, _) = phantom_iso
    assert len(structures) == 5
    for name, (_, mesh) in structures.items():
        smallest, p1 = quality(mesh)
        assert smallest >= 5.0, f"{name}: smallest angle {smallest:.2f} deg"
        assert p1 >= 20.0, f"{name}: 1st percentile {p1:.2f} deg"


@pytest.mark.parametrize(
    "first, spacing, orientation, seed, count",
    [
        # 2 mm: a rescue angle of 10 deg left two discs' 1st percentiles at 17.2 deg
        (8, 2.0, "SPL", 51, 33),
        # 2.5 mm: opening disc-111's 2.5 deg triangle to 20 deg in one step was guarded off
        # (another face at the corner would drop below 15 deg); half of it is not
        (3, 2.5, "PIR", 45, 41),
    ],
)
def test_angle_targets_on_coarse_full_spines(first, spacing, orientation, seed, count):
    label_map = make_spine_phantom(
        levels=tuple(range(first, 25)), spacing_mm=(spacing,) * 3, orientation=orientation, seed=seed
    ).label_map()
    structures, records = smoothed_structures(label_map)
    assert len(structures) == count
    for name, (_, mesh) in structures.items():
        smallest, p1 = quality(mesh)
        assert smallest >= 5.0, f"{name}: smallest angle {smallest:.2f} deg"
        assert p1 >= 20.0, f"{name}: 1st percentile {p1:.2f} deg"
    for disc_name, rows in records.items():  # each disc takes its vertebrae's relaxed nodes
        raw_disc, disc = structures[disc_name]
        for record in rows:
            vertebra = structures[f"vertebra-{record.vertebra_label}"][1]
            shared = vertebra.vertices[record.vertebra_vertex]
            assert np.array_equal(disc.vertices[record.disc_vertex], shared)
            facing = np.flatnonzero(raw_disc.vertex_data["outside_label"] == record.vertebra_label)
            assert len(facing) and np.isin(facing, record.disc_vertex).all()


def test_anisotropic_phantom_improves_on_raw_marching_cubes():
    # 1 x 1 x 3.3 mm: the voxel faces themselves make 12 % of the raw triangles < 20 deg;
    # with fixed connectivity the 1st percentile stays near 15 deg (see the README)
    label_map = make_spine_phantom(levels=(20, 21), seed=4).label_map()
    structures, _ = smoothed_structures(label_map)
    for name, (raw, mesh) in structures.items():
        smallest, p1 = quality(mesh)
        raw_smallest, raw_p1 = quality(raw)
        assert p1 > raw_p1 + 2.0, f"{name}: 1st percentile {p1:.2f}, raw {raw_p1:.2f} deg"
        assert smallest >= 2.0, f"{name}: smallest angle {smallest:.2f} deg"


@pytest.mark.parametrize("seed, orientation", [(2, "PIR"), (3, "LPS")])
def test_search_separates_rim_corners_drawn_together_on_anisotropic_voxels(seed, orientation):
    # 1 x 1 x 3.3 mm: the fairing draws two rim corners along their 3.3 mm marching-cubes
    # edges to the voxel corner they share (0.16 mm apart), a needle that neither the
    # centroid nor the opening steps of the rescue open (3.6 and 4.1 deg without the
    # search); the search finds a tangent move that does, on the faired surface
    label_map = make_spine_phantom(
        levels=(20, 21, 22), spacing_mm=(1.0, 1.0, 3.3), orientation=orientation, seed=seed
    ).label_map()
    raw, _ = structure_surfaces(label_map)
    config = default_config()
    for label in (20, 21, 22):
        discs = [raw[f"disc-{d}"] for d in (100 + label - 1, 100 + label) if f"disc-{d}" in raw]
        params = resolve_vertebra_params(config, label)
        mesh, record = smooth_vertebra(raw[f"vertebra-{label}"], label, discs, params, label_map.affine)
        (relaxation,) = [p for p in record["passes"] if p["name"] == "relaxation"]
        rescue_angle = relaxation["relax_rescue_angle_deg"]
        smallest = smallest_angles(mesh.vertices, mesh.faces).min()
        assert smallest >= min(10.0, rescue_angle), f"vertebra-{label}: {smallest:.2f} deg"
        assert signed_volume(mesh.vertices, mesh.faces) > 0


def test_search_keeps_the_moves_that_cross_nothing_on_an_osteophyte_rim():
    # 0.6 x 0.6 x 3.5 mm with 2 mm rim osteophytes: the fairing takes a rim vertex 1.7 mm
    # along its 3.5 mm edge, 0.06 mm from its neighbour; the search's way out folded a face
    # over its neighbours, the undo of that took the whole group back, and vertebra-21 kept
    # a 3.05 deg triangle (0.87 deg in the ten-level spine); moves that cross are refused
    # one by one now, so the rest of the group's moves stay
    from spineflow.qc.metrics import self_intersecting_faces

    levels = (20, 21, 22)
    label_map = make_spine_phantom(
        levels=levels,
        spacing_mm=(0.6, 0.6, 3.5),
        orientation="LIA",
        seed=42,
        osteophyte_mm=2.0,
        lordosis_deg=6.0,
    ).label_map()
    raw, _ = structure_surfaces(label_map)
    discs = [raw["disc-120"], raw["disc-121"]]
    params = resolve_vertebra_params(default_config(), 21)
    mesh, _ = smooth_vertebra(raw["vertebra-21"], 21, discs, params, label_map.affine)
    smallest = smallest_angles(mesh.vertices, mesh.faces).min()
    assert smallest >= 5.0, f"vertebra-21: {smallest:.2f} deg"
    assert self_intersecting_faces(mesh.vertices, mesh.faces) == 0
    assert signed_volume(mesh.vertices, mesh.faces) > 0


def test_rescue_steps_that_fold_go_back_at_once_on_thick_slices():
    # 0.5 x 0.5 x 4 mm: next to the disc-121 patch the rescue widened a needle by folding it
    # over its neighbours; the crossing undo after the rescue took the whole group back to the
    # faired surface (4.93 deg, 2.46 deg in the six-level spine); refused step by step, the
    # rest of the rescue stays
    from spineflow.qc.metrics import self_intersecting_faces

    label_map = make_spine_phantom(
        levels=(21, 22, 23), spacing_mm=(0.5, 0.5, 4.0), orientation="SAR", seed=8
    ).label_map()
    raw, _ = structure_surfaces(label_map)
    params = resolve_vertebra_params(default_config(), 22)
    mesh, _ = smooth_vertebra(
        raw["vertebra-22"], 22, [raw["disc-121"], raw["disc-122"]], params, label_map.affine
    )
    smallest = smallest_angles(mesh.vertices, mesh.faces).min()
    assert smallest >= 5.0, f"vertebra-22: {smallest:.2f} deg"
    assert self_intersecting_faces(mesh.vertices, mesh.faces) == 0


def test_crossing_undo_tests_the_faces_the_fe_assembly_will_flip_in():
    # the FE assembly flips a vertebra's quad to contain the disc's triangle over its corners
    # (fe.assembly.conform_pair); the relaxation must keep those faces from crossing too
    from spineflow.smoothing.relaxation import _with_assembled_faces

    n = 4
    _, faces = _grid(n)
    quad = faces[:2]  # (a, a + n, a + n + 1) and (a, a + n + 1, a + 1) with a = 0
    a, b, c, d = 0, n, n + 1, 1
    assert {tuple(sorted(f)) for f in quad.tolist()} == {tuple(sorted(t)) for t in ((a, b, c), (a, c, d))}
    extra = np.array([[a, b, d]])  # the other diagonal's triangle, as the disc has it
    tested = _with_assembled_faces(faces, extra, n * n)
    assert len(tested) == len(faces) + 2
    added = {tuple(sorted(f)) for f in tested[len(faces) :].tolist()}
    assert added == {tuple(sorted(t)) for t in ((a, b, d), (b, c, d))}
    assert np.array_equal(tested[: len(faces)], faces)
    assert _with_assembled_faces(faces, faces[:1], n * n) is faces  # nothing to flip


def test_compiled_colouring_equals_greedy_colouring_in_order():
    # the rescue's independent groups: no two vertices of a group share a face or a guard
    # triangle, colours given greedily in the order of the vertices (as a dict-based loop)
    from spineflow.smoothing.relaxation import _incidence, _independent_groups, _Surface

    rng = np.random.default_rng(3)
    n = 12
    vertices, faces = _grid(n)
    guard_faces = np.array([[5, 6, n * n], [40, n * n + 1, n * n + 2], [77, 78, 90]])
    surface = _Surface(
        faces, *_incidence(faces, n * n), None, None, None, None, (guard_faces, np.zeros((3, 3)), None)
    )
    for _ in range(20):
        chosen = rng.permutation(n * n)[: rng.integers(1, 60)]
        partners = {int(v): set(faces[(faces == v).any(axis=1)].ravel().tolist()) for v in chosen}
        for triangle in guard_faces:
            own = [int(c) for c in triangle if c < n * n]
            for c in own:
                if c in partners:
                    partners[c].update(own)
        colour: dict[int, int] = {}
        for v in partners:
            taken = {colour[u] for u in partners[v] if u in colour and u != v}
            colour[v] = next(c for c in range(len(partners) + 1) if c not in taken)
        expected = [[v for v in partners if colour[v] == c] for c in range(max(colour.values()) + 1)]
        groups = _independent_groups(chosen, surface)
        assert [chosen[g].tolist() for g in groups] == expected


@pytest.fixture(scope="module")
def mri_faired():
    return smoothed_structures(load_label_map(MRI), NO_RELAX)[0]


def crest_distance(faired, relaxed_vertices):
    """Mean distance (mm) of the faired surface's ridge vertices (sides meeting at more
    than 60 degrees) to the relaxed surface: a cut rim leaves its crest behind."""
    from spineflow.smoothing.relaxation import motion_projectors

    _, feature = motion_projectors(faired.vertices, faired.faces, 60.0)
    ridge = feature == 1
    assert ridge.sum() > 50
    return float(surface_distance(faired.vertices[ridge], faired.with_vertices(relaxed_vertices)).mean())


def test_relaxation_stays_on_the_faired_surface_and_keeps_the_rims(mri, mri_faired):
    relaxed, _ = mri
    for name in ("vertebra-5", "vertebra-6", "vertebra-7", "disc-105"):
        before, after = mri_faired[name][1], relaxed[name][1]
        np.testing.assert_array_equal(before.faces, after.faces)
        moved = np.linalg.norm(after.vertices - before.vertices, axis=1)
        assert moved.mean() > 0.05, f"{name}: the relaxation did not run"
        if name.startswith("vertebra-"):
            # every relaxed vertex is on the faired surface (open3d measures in float32)
            assert surface_distance(after.vertices, before).max() < 1e-4
            assert crest_distance(before, after.vertices) < 0.12
        volume_change = (
            signed_volume(after.vertices, after.faces) / signed_volume(before.vertices, before.faces) - 1
        )
        assert abs(volume_change) < 0.01, f"{name}: volume changed by {volume_change:.4f}"


def test_naive_relaxation_would_cut_the_rims(mri_faired):
    """The crest check above can fail: without feature lines the rims are cut."""
    raw, before = mri_faired["vertebra-6"]
    naive, _ = relax_surface(
        before.vertices, before.faces, None, dataclasses.replace(DEFAULT_RELAX, feature_angle_deg=179.0)
    )
    kept, _ = relax_surface(before.vertices, before.faces, raw.vertex_data["outside_label"], DEFAULT_RELAX)
    assert crest_distance(before, naive) > 3 * crest_distance(before, kept)
    assert crest_distance(before, naive) > 0.2


def test_disc_takes_the_relaxed_patch_bit_identically(mri, mri_faired):
    structures, records = mri
    faired = mri_faired
    for disc_name, pairs in records.items():
        disc = structures[disc_name][1]
        for record in pairs:
            vertebra = structures[f"vertebra-{record.vertebra_label}"][1]
            assert len(record) > 500
            np.testing.assert_array_equal(
                disc.vertices[record.disc_vertex], vertebra.vertices[record.vertebra_vertex]
            )
            # the shared nodes are the relaxed ones, not the faired ones
            faired_vertebra = faired[f"vertebra-{record.vertebra_label}"][1]
            moved = np.linalg.norm(
                vertebra.vertices[record.vertebra_vertex] - faired_vertebra.vertices[record.vertebra_vertex],
                axis=1,
            )
            assert moved.max() > 0.1
            # every disc vertex facing this vertebra is shared (100 %)
            raw_disc = structures[disc_name][0]
            facing = np.flatnonzero(raw_disc.vertex_data["outside_label"] == record.vertebra_label)
            assert np.isin(facing, record.disc_vertex).all()


def test_disc_relaxation_keeps_shared_nodes_and_stays_valid(mri):
    structures, records = mri
    from spineflow.geometry.measures import flipped_face_mask
    from spineflow.geometry.topology import merged_edge_counts

    for disc_name in ("disc-105", "disc-106"):
        raw, disc = structures[disc_name]
        n = len(raw.vertices)
        assert merged_edge_counts(disc.vertices, disc.faces) == (0, 0)
        old = (disc.faces < n).all(axis=1)
        assert not flipped_face_mask(raw.vertices, disc.vertices, disc.faces[old]).any()
        for record in records[disc_name]:
            vertebra = structures[f"vertebra-{record.vertebra_label}"][1]
            index = SurfaceIndex(vertebra)
            free = np.setdiff1d(np.arange(n), record.disc_vertex)
            # no free disc vertex inside the vertebra (signed distance, 0.05 mm tolerance)
            import open3d as o3d

            signed = index.scene.compute_signed_distance(
                o3d.core.Tensor(disc.vertices[free].astype(np.float32)), nsamples=3
            ).numpy()
            assert signed.min() > -0.05


def test_border_lines_slide_along_the_faired_border():
    # a flat square patch (kind 7) inside background (kind 0), bumpy lattice
    mask = np.zeros((14, 14, 6), dtype=bool)
    mask[2:12, 2:12, 2:4] = True
    outside = np.zeros(mask.shape, dtype=np.int32)
    outside[4:10, 4:10, 4] = 7  # above the top, in the middle
    mesh = mask_surface(mask, np.diag([1.0, 1.0, 1.0, 1.0]), outside_labels=outside)
    kind = mesh.vertex_data["outside_label"]
    line, neighbours = border_lines(mesh.faces, kind)
    assert line.any() and set(np.unique(kind[line]).tolist()) == {7}
    rng = np.random.default_rng(3)
    jitter = mesh.vertices.copy()
    top_z = mesh.vertices[:, 2].max()
    x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
    # the top face away from the box's edges: move points within it
    flat = np.isclose(mesh.vertices[:, 2], top_z) & (x > 2) & (x < 11) & (y > 2) & (y < 11)
    assert (line & flat).sum() == line.sum()
    jitter[flat, :2] += rng.uniform(-0.3, 0.3, (int(flat.sum()), 2))
    relaxed, info = relax_surface(
        jitter, mesh.faces, kind, dataclasses.replace(DEFAULT_RELAX, rescue_iterations=0)
    )
    assert info["relax_line_vertices"] == int(line.sum())
    on_line = line & (neighbours[:, 0] >= 0)
    # a sliding border vertex ends on one of its two faired border segments
    for i in np.flatnonzero(on_line)[:40]:
        p = relaxed[i]
        distances = []
        for j in neighbours[i]:
            a, b = jitter[i], jitter[j]
            t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
            distances.append(np.linalg.norm(a + t * (b - a) - p))
        assert min(distances) < 1e-9
    # the top stays flat and its triangles get better
    assert np.abs(relaxed[flat, 2] - top_z).max() < 1e-4
    top = np.all(flat[mesh.faces], axis=1)
    assert top.sum() > 50
    assert smallest_angles(relaxed, mesh.faces[top]).min() > smallest_angles(jitter, mesh.faces[top]).min()


def test_fixed_vertices_stay_bit_identical_and_nothing_turns_over(mri):
    structures, _ = mri
    raw, vertebra = structures["vertebra-5"]
    fixed = np.zeros(len(raw.vertices), dtype=bool)
    fixed[::7] = True
    relaxed, info = relax_surface(
        vertebra.vertices,
        raw.faces,
        raw.vertex_data["outside_label"],
        DEFAULT_RELAX,
        fixed=fixed,
        raw_vertices=raw.vertices,
    )
    np.testing.assert_array_equal(relaxed[fixed], vertebra.vertices[fixed])
    from spineflow.geometry.measures import face_normals

    before = (
        np.einsum(
            "ij,ij->i", face_normals(vertebra.vertices, raw.faces), face_normals(raw.vertices, raw.faces)
        )
        <= 0
    )
    after = (
        np.einsum("ij,ij->i", face_normals(relaxed, raw.faces), face_normals(raw.vertices, raw.faces)) <= 0
    )
    assert not (after & ~before).any()


def test_paper_presets_have_no_quality_step():
    assert DiscParams.from_config(default_config(), "paper").relax_iterations == 0
    params = resolve_vertebra_params(None, 20, "paper")
    assert params.relax_iterations is None
    config = default_config()
    config["smoothing"]["presets"]["paper"]["relax_iterations"] = 3
    with pytest.raises(ValueError, match="relax_iterations"):
        resolve_vertebra_params(config, 20, "paper")
    with pytest.raises(ValueError, match="180"):
        resolve_vertebra_params(config_with({"relax_feature_angle_deg": 200.0}), 20)
    with pytest.raises(ValueError, match="relaxation step"):
        DiscParams.from_config(config_with(disc={"relax_step": 0.0}))


def test_guard_and_rescue_come_from_the_config():
    # config.yaml is their only home: no dataclass defaults, every preset key reaches the step
    with pytest.raises(TypeError):
        RelaxParams()  # type: ignore[call-arg]
    changed = {"relax_guard_angle_deg": 12.5, "relax_rescue_iterations": 1, "relax_rescue_angle_deg": 7.5}
    config = config_with(changed, changed)
    for preset in (resolve_vertebra_params(config, 20), DiscParams.from_config(config)):
        relax = RelaxParams.from_preset(preset)
        assert (relax.guard_angle_deg, relax.rescue_iterations, relax.rescue_angle_deg) == (12.5, 1, 7.5)
        # the search takes the configured floor of the rescue angle, whatever a surface's is
        on_grid = relax.for_raw_surface(*_grid(4))  # raw triangles of 45 deg: rescue at the max
        assert (on_grid.rescue_angle_deg, on_grid.search_angle_deg) == (20.0, 7.5)
    assert DEFAULT_RELAX == RelaxParams(6, 0.8, 35.0, 15.0, 3, 10.0, 20.0, 10.0)
    with pytest.raises(ValueError, match="relax_guard_angle_deg"):
        resolve_vertebra_params(config_with({"relax_guard_angle_deg": 0.0}), 20)
    with pytest.raises(ValueError, match="relax_rescue_iterations"):
        resolve_vertebra_params(config_with({"relax_rescue_iterations": -1}), 20)
    with pytest.raises(ValueError, match="rescue angle"):
        DiscParams.from_config(config_with(disc={"relax_rescue_angle_deg": 180.0}))
    with pytest.raises(ValueError, match="rescue angle max"):
        DiscParams.from_config(config_with(disc={"relax_rescue_angle_max_deg": 9.0}))
    with pytest.raises(ValueError, match="rescue angle max"):
        resolve_vertebra_params(config_with({"relax_rescue_angle_max_deg": 9.0}), 20)
    missing = default_config()
    del missing["discs"]["presets"]["default"]["relax_guard_angle_deg"]
    with pytest.raises(ValueError, match="relax_guard_angle_deg"):
        DiscParams.from_config(missing)


@pytest.mark.parametrize(
    "spacing_mm, expected_deg",
    [
        ((1.0, 1.0, 1.0), 20.0),  # raw 30 deg: capped at the max
        ((1.0, 1.0, 3.3), None),  # raw 11.8 deg: the raw smallest angle itself
        ((0.5, 0.5, 4.0), 10.0),  # raw below 10 deg: the rescue angle
    ],
)
def test_rescue_angle_follows_the_raw_triangles(spacing_mm, expected_deg):
    mask = np.zeros((24, 24, 10), dtype=bool)
    mask[4:20, 6:18, 2:8] = True
    mask[8:16, 3:21, 3:7] = True
    raw = mask_surface(mask, np.diag([*spacing_mm, 1.0]))
    raw_smallest = smallest_angles(raw.vertices, raw.faces).min()
    relax = DEFAULT_RELAX.for_raw_surface(raw.vertices, raw.faces)
    expected = raw_smallest if expected_deg is None else expected_deg
    if expected_deg is None:
        assert DEFAULT_RELAX.rescue_angle_deg < raw_smallest < DEFAULT_RELAX.rescue_angle_max_deg
    assert relax.rescue_angle_deg == pytest.approx(expected, abs=1e-9)
    assert dataclasses.replace(relax, rescue_angle_deg=DEFAULT_RELAX.rescue_angle_deg) == DEFAULT_RELAX


def test_the_smoothing_records_each_surfaces_rescue_angle(mri):
    # recorded where the manifest keeps it: the vertebra's relaxation pass, the disc's record
    structures, _ = mri
    label_map = load_label_map(MRI)
    raw = {name: pair[0] for name, pair in structures.items()}
    params = resolve_vertebra_params(default_config(), 6)
    discs = [raw["disc-105"], raw["disc-106"]]
    _, record = smooth_vertebra(raw["vertebra-6"], 6, discs, params, label_map.affine)
    relaxation = next(p for p in record["passes"] if p["name"] == "relaxation")
    assert relaxation["relax_rescue_angle_deg"] == 20.0  # 1.5 mm isotropic: raw 30 deg
    nearby = {label: structures[f"vertebra-{label}"] for label in (5, 6)}
    disc_params = DiscParams.from_config(default_config())
    _, _, info = smooth_disc(raw["disc-105"], 105, nearby, disc_params, label_map.affine)
    assert info.relaxation["relax_rescue_angle_deg"] == 20.0


def test_no_face_crosses_another_after_relaxation():
    # the 1.5 mm demo phantom: freed rim corners once folded four faces of vertebra-20
    # over the endplate rim (found by the cohort QC); rescue moves that cross are undone
    from spineflow.qc.metrics import self_intersecting_faces
    from spineflow.testing.phantom import DEMO_SUBJECTS

    spec = dict(DEMO_SUBJECTS[1])
    spec.pop("subject")
    spec["levels"] = (19, 20, 21)
    structures, _ = smoothed_structures(make_spine_phantom(**spec).label_map())
    for name, (_, mesh) in structures.items():
        assert self_intersecting_faces(mesh.vertices, mesh.faces) == 0, name


def _numpy_face_state(vertices, faces, reference_normals, raw_normals):
    """The vectorised numpy face state the compiled relaxation replaced (area vectors,
    turned bits, smallest angles)."""
    from spineflow.geometry.measures import face_normals

    normals = face_normals(vertices, faces)
    length = np.linalg.norm(normals, axis=1)
    turned = (np.einsum("ij,ij->i", normals, reference_normals) <= 0.1 * length).astype(np.uint8)
    turned |= (np.einsum("ij,ij->i", normals, raw_normals) <= 0).astype(np.uint8) << 1
    return normals, turned, smallest_angles(vertices, faces, normals)


def test_compiled_relaxation_steps_equal_the_numpy_expressions_bit_for_bit():
    from spineflow.geometry._kernels import einsum_order_matches
    from spineflow.smoothing import _relax_kernels as kernels
    from spineflow.smoothing.relaxation import _angles, _incidence, _per_vertex, _unit

    from spineflow.smoothing.relaxation import TURNED_COSINE

    assert kernels.TURNED_COSINE == TURNED_COSINE
    if not einsum_order_matches():
        pytest.skip("this numpy's einsum adds in another order than the kernels")
    rng = np.random.default_rng(12)
    mesh = mask_surface(rng.random((14, 12, 10)) > 0.45, np.diag([1.0, 0.9, 1.3, 1.0]))
    vertices = mesh.vertices + rng.normal(0.0, 0.05, mesh.vertices.shape)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    n, m = len(vertices), len(faces)
    reference_normals = _unit(rng.normal(size=(m, 3)))
    raw_normals = rng.normal(size=(m, 3))
    normals, turned, sines = np.empty((m, 3)), np.empty(m, dtype=np.uint8), np.empty(m)
    kernels.face_states(vertices, faces, reference_normals, raw_normals, normals, turned, sines)
    expected = _numpy_face_state(vertices, faces, reference_normals, raw_normals)
    for got, want in zip((normals, turned, _angles(sines)), expected):
        np.testing.assert_array_equal(got, want)
    # per-vertex sums in np.bincount's order
    values = rng.normal(size=(m, 4))
    corners = faces.ravel()
    for k in range(4):
        np.testing.assert_array_equal(
            _per_vertex(faces, values, n)[:, k],
            np.bincount(corners, weights=np.repeat(values[:, k], 3), minlength=n),
        )
    # the free step: area-weighted centroid, projected move
    indptr, face_of = _incidence(faces, n)
    free_index = np.flatnonzero(rng.random(n) < 0.7)
    projectors = rng.normal(size=(n, 3, 3))
    area = np.linalg.norm(normals, axis=1)
    weight = np.bincount(corners, weights=np.repeat(area, 3), minlength=n)
    centroid = vertices[faces].mean(axis=1) * area[:, None]
    target = np.column_stack(
        [np.bincount(corners, weights=np.repeat(centroid[:, k], 3), minlength=n) for k in range(3)]
    )
    target = np.divide(target, weight[:, None], out=vertices.copy(), where=weight[:, None] > 0)
    move = np.einsum("ijk,ik->ij", projectors[free_index], 0.8 * (target[free_index] - vertices[free_index]))
    np.testing.assert_array_equal(
        kernels.free_queries(vertices, faces, normals, indptr, face_of, free_index, projectors, 0.8),
        vertices[free_index] + move,
    )


def test_closed_form_projectors_equal_those_of_numpy_eigh():
    # normal tensors of a vertebra's vertices and random ones with ridge-like and
    # corner-like spectra: same features, projectors to 1e-9, against numpy's eigh
    from spineflow.smoothing import _relax_kernels as kernels

    phantom = make_spine_phantom(levels=(22,), spacing_mm=(1.0, 1.0, 1.0), seed=4)
    surface = mask_surface(phantom.labels == 22, phantom.affine)
    normals = np.cross(
        surface.vertices[surface.faces[:, 1]] - surface.vertices[surface.faces[:, 0]],
        surface.vertices[surface.faces[:, 2]] - surface.vertices[surface.faces[:, 0]],
    )
    doubled = np.linalg.norm(normals, axis=1)
    unit = normals / doubled[:, None]
    outer = (unit[:, :, None] * unit[:, None, :]).reshape(-1, 9) * doubled[:, None]
    n = len(surface.vertices)
    corners = surface.faces.ravel()
    tensors = np.stack([np.bincount(corners, np.repeat(outer[:, k], 3), minlength=n) for k in range(9)], 1)
    weight = np.bincount(corners, np.repeat(doubled, 3), minlength=n)
    tensors = (tensors / weight[:, None]).reshape(n, 3, 3)
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(3000, 3, 3))
    directions /= np.linalg.norm(directions, axis=2)[:, :, None]
    spectrum = rng.uniform(0, 1, size=(3000, 3)) ** np.array([1.0, 2.0, 6.0])
    random = np.einsum("ik,ikj,ikl->ijl", spectrum, directions, directions)
    tensors = np.concatenate([tensors, random / np.trace(random, axis1=1, axis2=2)[:, None, None]])
    weight = np.concatenate([weight, np.ones(3000), [0.0]])
    tensors = np.concatenate([tensors, np.zeros((1, 3, 3))])
    ratio = np.tan(np.radians(35.0) / 2.0) ** 2

    values, vectors = np.linalg.eigh(tensors)
    top = np.maximum(values[:, 2], 1e-300)
    corner = values[:, 0] > ratio * top
    ridge = values[:, 1] > ratio * top
    expected_feature = np.where(corner, 2, np.where(ridge, 1, 0))
    expected = vectors[:, :, 0, None] * vectors[:, None, :, 0]
    flat = expected_feature == 0
    expected[flat] += vectors[flat][:, :, 1, None] * vectors[flat][:, None, :, 1]
    expected[corner | (weight <= 0)] = 0.0
    projectors, feature = kernels.tensor_projectors(np.ascontiguousarray(tensors), weight, ratio)
    assert {0, 1, 2} <= set(expected_feature.tolist())
    # away from the thresholds (where rounding decides) the features are the same
    margin = np.minimum(np.abs(values[:, 0] - ratio * top), np.abs(values[:, 1] - ratio * top)) > 1e-9
    np.testing.assert_array_equal(feature[margin], expected_feature[margin])
    np.testing.assert_allclose(projectors[margin], expected[margin], atol=1e-9)


def test_local_closest_point_search_finds_the_closest_point_of_the_whole_surface():
    # vertices of a marching-cubes vertebra pushed off it by up to half a mean edge, each searched
    # from a face at it: the point found is on the surface and as close as open3d's
    # global search over every face finds (float32, so to 1e-5 mm)
    import open3d as o3d

    from spineflow.smoothing import _relax_kernels as kernels
    from spineflow.smoothing.relaxation import _incidence

    phantom = make_spine_phantom(levels=(22,), spacing_mm=(1.0, 1.0, 1.0), seed=4)
    surface = mask_surface(phantom.labels == 22, phantom.affine)
    vertices, faces = surface.vertices, surface.faces.astype(np.int64)
    n = len(vertices)
    edge = np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1).mean()
    rng = np.random.default_rng(0)
    free_index = np.arange(n, dtype=np.int64)
    query = vertices + rng.uniform(-0.5 * edge / np.sqrt(3), 0.5 * edge / np.sqrt(3), size=(n, 3))
    indptr, face_of = _incidence(faces, n)
    landed_face = face_of[indptr[:-1]].astype(np.int64)
    stamp = np.zeros(len(faces) + 1, dtype=np.int64)
    points, on_face = kernels.closest_reference_points(
        query,
        free_index,
        vertices,
        faces,
        kernels.face_spheres(vertices, faces, len(faces)),
        indptr,
        face_of,
        landed_face,
        stamp,
    )
    np.testing.assert_array_equal(landed_face, on_face)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    global_distance = scene.compute_distance(o3d.core.Tensor(query.astype(np.float32))).numpy()
    local_distance = np.linalg.norm(points - query, axis=1)
    assert np.abs(local_distance - global_distance).max() < 1e-5
    assert scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().max() < 1e-5
    # and the point found is on the face it names
    corners = vertices[faces[on_face]]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    assert np.abs(np.einsum("ij,ij->i", points - corners[:, 0], normal)).max() < 1e-9


def test_compiled_fairing_solver_steps_equal_numpy_and_scipy_bit_for_bit():
    import scipy.sparse as sp

    from spineflow.smoothing import _solver_kernels as kernels
    from spineflow.smoothing.kernels import _unsigned

    rng = np.random.default_rng(3)
    point = np.concatenate([rng.normal(size=200), [0.0, -0.0, 0.5, -0.5, np.nan, 1.0, -1.0] * 3])
    box = np.concatenate([np.abs(rng.normal(size=200)), np.repeat([0.0, 0.0, 1.0], 7)])
    expected = np.maximum(np.minimum(point, box), -box)
    got = np.array([kernels._clip(value, bound) for value, bound in zip(point, box)])
    np.testing.assert_array_equal(got.view(np.uint64), expected.view(np.uint64))
    # the sparse product and the Jacobi-scaled step matrix, as scipy computes them
    matrix = sp.random(300, 300, density=0.03, random_state=4, format="csr")
    matrix = (matrix + matrix.T + sp.diags(rng.uniform(1.0, 2.0, 300))).tocsr()
    x = rng.normal(size=300)
    product = np.empty(300)
    kernels.csr_product(_unsigned(matrix.indptr), _unsigned(matrix.indices), matrix.data, x, product)
    np.testing.assert_array_equal(product.view(np.uint64), (matrix @ x).view(np.uint64))
    scale, stepped, step = kernels.jacobi_scaled(
        _unsigned(matrix.indptr), _unsigned(matrix.indices), matrix.data
    )
    np.testing.assert_array_equal(scale, np.sqrt(matrix.diagonal()))
    unscale = sp.diags(1.0 / scale)
    scaled = (unscale @ matrix @ unscale).tocsr()
    assert step == 1.0 / float(abs(scaled).sum(axis=1).max())
    np.testing.assert_array_equal(stepped, (step * scaled).tocsr().data)


def test_compiled_crossing_search_finds_the_pairs_the_exact_test_finds():
    from spineflow.geometry.intersection import faces_intersect
    from spineflow.smoothing import _relax_kernels as kernels

    rng = np.random.default_rng(8)
    mesh = mask_surface(rng.random((8, 7, 6)) > 0.4, np.eye(4))
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    vertices = mesh.vertices + rng.normal(0.0, 0.3, mesh.vertices.shape)
    near = rng.random(len(faces)) < 0.5
    reach = 2.0 * kernels.largest_corner_distance(vertices, faces)
    centre = vertices[faces].mean(axis=1)
    first, second = np.triu_indices(len(faces), 1)
    close = np.linalg.norm(centre[first] - centre[second], axis=1) <= reach
    tested = close & (near[first] | near[second])
    first, second = first[tested], second[tested]
    crossing = faces_intersect(vertices, faces, first, second)
    expected = np.zeros(len(faces), dtype=bool)
    expected[first[crossing]] = expected[second[crossing]] = True
    assert expected.any()
    np.testing.assert_array_equal(kernels.crossing_faces(vertices, faces, near, reach), expected)


def _grid(n):
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(n * n)])
    quads = [(a, a + n, a + n + 1, a + 1) for a in (i * n + j for i in range(n - 1) for j in range(n - 1))]
    return vertices, np.array([f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))])


def test_rescue_frees_a_held_node_under_a_needle_of_the_other_mesh():
    # a flat 6 x 6 grid, outward +z, its rim fixed; vertices p (2, 2) and r (2, 3) are a
    # two-vertex border line (kind 1 in kind 0), so both are held; p sits off its place, its
    # own triangles fine, but a guard triangle of another mesh on p (two points of that mesh
    # at x = 2.3) is a needle there: the rescue must free p and open the needle up
    n = 6
    vertices, faces = _grid(n)
    xs, ys = vertices[:, 0], vertices[:, 1]
    p, r = 2 * n + 2, 2 * n + 3
    kind = np.zeros(n * n, dtype=np.int64)
    kind[[p, r]] = 1
    line, neighbours = border_lines(faces, kind)
    assert np.flatnonzero(line).tolist() == [p, r] and (neighbours[[p, r]] == -1).all()
    vertices[p, :2] = (2.3, 2.3)
    fixed = (xs == 0) | (xs == n - 1) | (ys == 0) | (ys == n - 1)
    assert smallest_angles(vertices, faces[(faces == p).any(axis=1)]).min() > DEFAULT_RELAX.rescue_angle_deg
    guard_points = np.array([[2.3, 1.3, 0.0], [2.3, 3.3, 0.0]])
    needle = np.array([[p, n * n, n * n + 1]])
    guard = (needle, guard_points, np.array([[0.0, 0.0, 1.0]]))
    guard_angle = smallest_angles(np.concatenate([vertices, guard_points]), needle)[0]
    assert guard_angle < 1.0
    relaxed, _ = relax_surface(vertices, faces, kind, DEFAULT_RELAX, fixed=fixed, guard_triangles=guard)
    after = smallest_angles(np.concatenate([relaxed, guard_points]), needle)[0]
    assert after > 5.0  # the smallest-angle target of FE-grade triangles
    assert np.abs(relaxed[:, 2]).max() == 0.0 and (relaxed[fixed] == vertices[fixed]).all()
    # the needle's raw orientation (+z) is kept
    corners = np.concatenate([relaxed, guard_points])[needle[0]]
    assert np.cross(corners[1] - corners[0], corners[2] - corners[0])[2] > 0


def test_rescue_opens_a_flat_triangle_whose_free_corner_lies_on_the_line_of_the_other_two():
    # a disc triangle on two shared (fixed) nodes whose third, free corner lies almost on
    # their line (tests/data/relaxation/README.md): centroid steps leave it at 3.2 deg; the
    # opening step moves the corner off the line, on the surface, and no face ends worse
    from pathlib import Path

    case = np.load(Path(__file__).parent / "data" / "relaxation" / "flat_cap_disc.npz")
    vertices, faces, fixed, cap = case["vertices"], case["faces"], case["fixed"], int(case["cap"])
    before = smallest_angles(vertices, faces)
    assert before[cap] < 5.0 and fixed[faces[cap]].sum() == 2
    relaxed, _ = relax_surface(
        vertices, faces, case["kind"], DEFAULT_RELAX, fixed=fixed, raw_vertices=case["raw_vertices"]
    )
    after = smallest_angles(relaxed, faces)
    assert after[cap] > 5.0  # the smallest-angle target of FE-grade triangles
    assert after.min() > 5.0
    assert (relaxed[fixed] == vertices[fixed]).all()
    normals = np.cross(
        relaxed[faces[:, 1]] - relaxed[faces[:, 0]], relaxed[faces[:, 2]] - relaxed[faces[:, 0]]
    )
    raw = case["raw_vertices"]
    raw_normals = np.cross(raw[faces[:, 1]] - raw[faces[:, 0]], raw[faces[:, 2]] - raw[faces[:, 0]])
    assert (np.einsum("ij,ij->i", normals, raw_normals) > 0).all()


def test_relaxation_leaves_no_crossing_faces_at_a_thin_wall():
    # a 0.5 mm vertebra's thin wall (tests/data/relaxation/README.md): the relaxation steps
    # made faces of its two sides cross; their moved corners go back to the faired surface
    from pathlib import Path

    import spineflow.smoothing.relaxation as relaxation
    from spineflow.qc.metrics import self_intersecting_faces

    case = np.load(Path(__file__).parent / "data" / "relaxation" / "thin_wall_vertebra.npz")
    vertices, faces, fixed = case["vertices"], case["faces"], case["fixed"]
    params = dataclasses.replace(DEFAULT_RELAX, rescue_angle_deg=20.0, rescue_angle_max_deg=20.0)
    arguments = (vertices, faces, case["kind"], params, fixed, case["raw_vertices"])
    assert self_intersecting_faces(vertices, faces) == 0
    relaxed, _ = relax_surface(*arguments)
    assert self_intersecting_faces(relaxed, faces) == 0
    assert (relaxed[fixed] == vertices[fixed]).all()
    moved = (relaxed != vertices).any(axis=1)
    assert moved.sum() > 0.9 * (~fixed).sum()
    # without the undo the same steps cross
    undo = relaxation._undo_new_crossings
    relaxation._undo_new_crossings = lambda current, *rest, **keywords: current
    try:
        crossed, _ = relax_surface(*arguments)
    finally:
        relaxation._undo_new_crossings = undo
    assert self_intersecting_faces(crossed, faces) > 0


def test_short_closed_border_lines_are_held_and_long_ones_slide():
    # a patch of one triangle has a closed border line of 3 vertices: sliding them towards
    # their line neighbours' middles would draw them together, so they are held; the
    # 8-vertex border of a 3 x 3 patch slides
    n = 8
    _, faces = _grid(n)
    island = faces[30]
    kind = np.zeros(n * n, dtype=np.int64)
    kind[island] = 1
    line, neighbours = border_lines(faces, kind)
    assert np.flatnonzero(line).tolist() == sorted(island.tolist())
    assert (neighbours[island] == -1).all()
    kind[:] = 0
    block = [i * n + j for i in range(2, 5) for j in range(2, 5)]
    kind[block] = 1
    line, neighbours = border_lines(faces, kind)
    ring = [v for v in block if v != 3 * n + 3]
    assert np.flatnonzero(line).tolist() == ring
    assert (neighbours[ring] >= 0).all()
