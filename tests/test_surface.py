import dataclasses

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure

from conftest import MRI, TOTALSEG, TOTALSEG_DISCS, VERSE004, VERSE014, CT, edge_counts, signed_volume
from spineflow.config import default_config
from spineflow.io.labels import LabelMap, load_label_map
from spineflow.meshing.surfaces import MeshingParams, clean_mask, fill_holes, structure_surfaces

CASES = [
    (MRI, "spineps", None),
    (TOTALSEG, "totalsegmentator", TOTALSEG_DISCS),
    (VERSE004, "verse", None),
    (VERSE014, "verse", None),
    (CT, "spineps", None),
]


@pytest.mark.parametrize("path, scheme, discs", CASES, ids=lambda c: getattr(c, "name", c))
def test_every_structure_closed_outward_and_in_place(path, scheme, discs):
    label_map = load_label_map(path, scheme, discs)
    meshes, records = structure_surfaces(label_map)
    voxel_mm3 = float(np.prod(label_map.spacing_mm))
    assert meshes, "no structure meshed"
    for name, mesh in meshes.items():
        boundary, non_manifold, twice_directed = edge_counts(mesh.faces)
        assert (boundary, non_manifold, twice_directed) == (0, 0, 0), name
        volume = signed_volume(mesh.vertices, mesh.faces)
        expected = records[name].kept_voxels * voxel_mm3
        assert volume > 0, f"{name} faces point inward"
        assert abs(volume / expected - 1) < 0.05, f"{name}: volume {volume:.0f} vs {expected:.0f}"
        # every vertex is half a voxel edge from a voxel of its label, in world mm (or at
        # a cube centre, sqrt(3)/2 voxel, where Lewiner's method resolves an ambiguity)
        label = int(name.split("-")[1])
        voxels = np.argwhere(label_map.labels == label)
        centres = voxels @ label_map.affine[:3, :3].T + label_map.affine[:3, 3]
        distance, _ = cKDTree(centres).query(mesh.vertices)
        on_edge = mesh.vertex_data["edge_axis"] < 3
        assert distance[on_edge].max() <= 0.5 * label_map.spacing_mm.max() + 1e-6, name
        assert distance.max() <= 0.5 * np.linalg.norm(label_map.spacing_mm) + 1e-6, name
        assert on_edge.mean() > 0.99, name


def test_mri_sample_structures():
    meshes, records = structure_surfaces(load_label_map(MRI))
    assert sorted(meshes) == ["disc-105", "disc-106", "vertebra-5", "vertebra-6", "vertebra-7"]
    # vertebra 5 is cut by the field of view into body and arch: both parts are kept
    assert records["vertebra-5"].touches_field_of_view
    assert records["vertebra-5"].dropped_voxels == 0
    # the disc's vertices facing vertebra 5 are bit-identical to vertebra 5's vertices facing it
    disc, vertebra = meshes["disc-105"], meshes["vertebra-5"]
    facing = disc.vertices[disc.vertex_data["outside_label"] == 5]
    other = {tuple(v) for v in vertebra.vertices[vertebra.vertex_data["outside_label"] == 105]}
    assert len(facing) > 100
    assert all(tuple(v) in other for v in facing)


def test_same_world_geometry_in_two_orientations():
    """PIR data re-stored as RAS (same world geometry) gives the same meshes in world mm."""
    image = nib.load(MRI)
    data = np.asanyarray(image.dataobj)
    target = nib.orientations.axcodes2ornt(("R", "A", "S"))
    transform = nib.orientations.ornt_transform(nib.orientations.io_orientation(image.affine), target)
    ras_affine = image.affine @ nib.orientations.inv_ornt_aff(transform, data.shape)
    assert nib.aff2axcodes(ras_affine) == ("R", "A", "S")
    first, _ = structure_surfaces(LabelMap(load_label_map(MRI).labels, image.affine, "spineps"))
    relabelled = load_label_map(MRI).labels
    second, _ = structure_surfaces(
        LabelMap(
            nib.orientations.apply_orientation(relabelled, transform).astype(np.int16), ras_affine, "spineps"
        )
    )
    for name in first:
        a, b = first[name].vertices, second[name].vertices
        hausdorff = max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())
        assert hausdorff < 0.01, name
        assert signed_volume(second[name].vertices, second[name].faces) > 0


def test_fragments_dropped_and_small_structures_skipped():
    labels = np.zeros((30, 30, 30), np.int16)
    labels[5:20, 5:20, 5:20] = 20
    labels[25, 25, 25] = 20  # single-voxel noise
    labels[2:4, 25:27, 2:4] = 21  # an 8-voxel "vertebra": too small to mesh
    meshes, records = structure_surfaces(LabelMap(labels, np.eye(4), "spineps"))
    assert list(meshes) == ["vertebra-20"]
    assert records["vertebra-20"].dropped_voxels == 1
    assert records["vertebra-20"].kept_voxels == 15**3
    assert "not meshed" in " ".join(records["vertebra-21"].notes)


def _slow_surface(mask, affine, offset, outside_labels):
    """The marching cubes of one padded crop as first written: skimage's degenerate-face
    pass, and the most common outside label of all 8 corners of every vertex; where level
    0.5 leaves edges not in two faces, level 0.499 snapped to the half-voxel grid."""
    padded = np.pad(mask.astype(np.float32), 1)
    vertices, faces, _, _ = measure.marching_cubes(padded, level=0.5, allow_degenerate=False)
    if edge_counts(faces)[:2] != (0, 0):
        vertices, faces, _, _ = measure.marching_cubes(padded, level=0.499, allow_degenerate=False)
        close = np.abs(2 * vertices.astype(np.float64) - np.round(2 * vertices)) < 0.01
        vertices = np.where(close, np.round(2 * vertices) / 2, vertices)
    vertices = vertices.astype(np.float64) - 1.0
    faces = faces[:, ::-1]
    fractional = np.abs(vertices - np.round(vertices)) > 0.25
    on_edge = fractional.sum(axis=1) == 1
    edge_axis = np.where(on_edge, np.argmax(fractional, axis=1), 3)
    low = np.floor(vertices + 1.0).astype(np.int64)
    corners = np.stack([low + np.array(c) * fractional for c in np.ndindex(2, 2, 2)], axis=1)
    index = tuple(np.moveaxis(corners, 2, 0))
    values = np.where(~np.pad(mask, 1)[index], np.pad(outside_labels, 1)[index], -1)
    counts = np.stack([(values == v).sum(axis=1) for v in range(int(values.max()) + 1)], axis=1)
    outside_label = np.argmax(counts, axis=1)  # ties: the smallest label
    world = (vertices + offset) @ affine[:3, :3].T + affine[:3, 3]
    if np.linalg.det(affine[:3, :3]) < 0:
        faces = faces[:, ::-1]
    return world, faces, outside_label, edge_axis


@pytest.mark.parametrize("mirrored", [False, True])
def test_structure_surfaces_equal_the_slow_formula(mirrored):
    """Random touching blobs, some cut by the field of view, some with fragments and
    cavities: bit-identical vertices, faces and vertex properties to the first version."""
    rng = np.random.default_rng(3)
    field = ndimage.gaussian_filter(rng.normal(size=(40, 36, 30)), 2.0)
    labels = np.zeros(field.shape, np.int16)
    for label, (low, high) in zip((20, 21, 120, 22), ((0.02, 0.06), (0.06, 0.1), (-0.02, 0.02), (0.1, 0.2))):
        labels[(field > low) & (field <= high)] = label
    labels[20, 18, 15] = 0  # a cavity in whatever is there
    affine = np.array(
        [[0.0, 0.0, 1.2, -10.0], [-0.9, 0.1, 0.0, 5.0], [0.0, -1.1, 0.05, 3.0], [0.0, 0.0, 0.0, 1.0]]
    )
    if mirrored:
        affine[0] *= -1
    meshes, records = structure_surfaces(
        LabelMap(labels, affine, "spineps"),
        dataclasses.replace(
            MeshingParams.from_config(default_config()), min_structure_voxels=1, conform_disc_contacts=False
        ),
    )
    assert any(record.touches_field_of_view for record in records.values())
    assert len(meshes) == 4
    # the label map the cleaned masks make: dropped fragments background, cavities filled
    # by the structure that encloses them (taking them from any other)
    consistent = labels.copy()
    cleaned = {}
    for label in (20, 21, 22, 120):
        region = ndimage.find_objects((labels == label).astype(np.uint8))[0]
        cleaned[label] = (region, clean_mask(labels[region] == label, 0.05, True)[0])
        consistent[region][(labels[region] == label) & ~cleaned[label][1]] = 0
    for label, (region, mask) in cleaned.items():
        consistent[region][mask] = label
    assert any(note.endswith("(filled as its cavity)") for r in records.values() for note in r.notes)
    for name, mesh in meshes.items():
        label = int(name.split("-")[1])
        region = cleaned[label][0]
        crop = tuple(slice(max(s.start - 1, 0), min(s.stop + 1, n)) for s, n in zip(region, labels.shape))
        mask = consistent[crop] == label
        world, faces, outside_label, edge_axis = _slow_surface(
            mask, affine, np.array([s.start for s in crop]), np.where(mask, 0, consistent[crop])
        )
        assert edge_counts(mesh.faces) == (0, 0, 0), name
        assert np.array_equal(mesh.vertices, world), name
        assert np.array_equal(mesh.faces, faces), name
        assert np.array_equal(mesh.vertex_data["outside_label"], outside_label), name
        assert np.array_equal(mesh.vertex_data["edge_axis"], edge_axis), name
        assert mesh.vertex_data["outside_label"].dtype == np.int32
        assert mesh.vertex_data["edge_axis"].dtype == np.uint8


def test_fill_holes_and_fragments_equal_scipy():
    rng = np.random.default_rng(5)
    for _ in range(5):
        mask = ndimage.gaussian_filter(rng.normal(size=(25, 20, 22)), 1.5) > 0.05
        assert np.array_equal(fill_holes(mask), ndimage.binary_fill_holes(mask))
        components, count = ndimage.label(mask, structure=np.ones((3, 3, 3)))
        sizes = np.bincount(components.ravel())[1:]
        keep = np.flatnonzero(sizes >= 0.05 * sizes.max()) + 1
        expected = ndimage.binary_fill_holes(np.isin(components, keep))
        cleaned, record = clean_mask(mask, 0.05, True)
        assert np.array_equal(cleaned, expected)
        assert record.kept_voxels == expected.sum()
        assert record.dropped_voxels == mask.sum() - np.isin(components, keep).sum()
        assert record.dropped_components == count - len(keep)


def test_tied_ambiguity_tests_still_give_a_manifold_surface():
    """Four voxels that meet only across face diagonals (from C5 of a 0.9 x 0.9 x 3 mm
    phantom): every ambiguity test of a 0/1 volume at level 0.5 ties, skimage resolves a
    shared face differently in its two cubes and leaves edges of four faces; the window is
    then meshed just below 0.5 and snapped back to the edge midpoints."""
    from skimage import measure as skimage_measure

    from spineflow.meshing.surfaces import TIE_FREE_LEVEL

    labels = np.zeros((5, 5, 5), np.int16)
    for index in [(2, 2, 1), (2, 2, 3), (2, 3, 2), (3, 2, 2)]:
        labels[index] = 5
    affine = np.diag([0.9, 0.9, 3.0, 1.0])
    affine[:3, 3] = [10.0, -20.0, 30.0]
    params = MeshingParams(
        min_fragment_fraction=0.0, min_structure_voxels=1, fill_cavities=False, conform_disc_contacts=False
    )
    meshes, records = structure_surfaces(LabelMap(labels, affine, "spineps"), params)
    mesh = meshes["vertebra-5"]
    assert edge_counts(mesh.faces) == (0, 0, 0)
    assert signed_volume(mesh.vertices, mesh.faces) > 0
    index = np.round(2 * (mesh.vertices - affine[:3, 3]) / np.diag(affine)[:3]) / 2
    assert np.array_equal(mesh.vertices, index @ affine[:3, :3].T + affine[:3, 3])  # exact midpoints
    assert np.all(np.sum(index != np.round(index), axis=1) == 1)  # each on one voxel edge
    _, plain_faces, _, _ = skimage_measure.marching_cubes(
        np.pad((labels == 5).astype(np.float32), 1), level=0.5, method="lewiner"
    )
    if edge_counts(plain_faces)[1]:  # the tie this guards against (skimage 0.26)
        assert any(f"level {TIE_FREE_LEVEL}" in note for note in records["vertebra-5"].notes)


def test_neighbours_see_the_cleaned_masks():
    """A disc voxel enclosed by its vertebra (joined to the disc only across a corner) is
    filled as the vertebra's cavity and leaves the disc; a vertebra fragment dropped beside
    the disc is background to it. Either way every disc vertex facing the vertebra has a
    bit-identical vertebra vertex (before: 6 disc vertices round the enclosed voxel faced
    vertebra-20 without one, and the disc's smoothing pinned them on its surface)."""
    from spineflow.geometry.coincidence import exact_matches

    labels = np.zeros((12, 12, 16), np.int16)
    labels[2:10, 2:10, 2:8] = 20
    labels[2:10, 2:10, 8:12] = 120
    labels[7, 7, 7] = 120  # a disc voxel in the vertebra's top layer, face-joined to the disc
    labels[6, 6, 6] = 120  # enclosed by the vertebra, corner-joined to the voxel above
    labels[1, 5, 9] = 20  # a one-voxel vertebra fragment against the disc's side
    affine = np.diag([0.8, 0.8, 3.0, 1.0])
    params = MeshingParams(
        min_fragment_fraction=0.05, min_structure_voxels=1, fill_cavities=True, conform_disc_contacts=False
    )
    meshes, records = structure_surfaces(LabelMap(labels, affine, "spineps"), params)
    assert records["vertebra-20"].dropped_voxels == 1
    assert records["vertebra-20"].filled_cavity_voxels == 1
    assert any("given to it" in note for note in records["disc-120"].notes)
    assert records["disc-120"].kept_voxels == 8 * 8 * 4 + 1
    disc, vertebra = meshes["disc-120"], meshes["vertebra-20"]
    facing = np.flatnonzero(disc.vertex_data["outside_label"] == 20)
    assert len(facing) > 60
    assert np.all(exact_matches(disc.vertices[facing], vertebra.vertices) >= 0)
    for mesh in meshes.values():
        assert edge_counts(mesh.faces) == (0, 0, 0)


@pytest.mark.parametrize("seed", [61, 62, 63])
def test_ragged_borders_leave_no_edge_vertex_without_its_partner(seed):
    """A tenth of the border voxels of a 1 mm phantom take a random face neighbour's label
    (``ragged_borders``): every disc vertex on a voxel edge facing a vertebra is also a
    vertex of that vertebra (only cube-centre vertices of ambiguous cubes may lack one)."""
    from spineflow.geometry.coincidence import exact_matches
    from spineflow.testing.phantom import make_spine_phantom, ragged_borders

    phantom = make_spine_phantom(levels=(22, 23, 24), spacing_mm=(1.0,) * 3, orientation="RAS", seed=seed)
    clean = phantom.label_map()
    noisy = ragged_borders(clean.labels, 0.1, seed)
    assert 0.0005 < np.mean(noisy != clean.labels) < 0.01
    meshes, records = structure_surfaces(LabelMap(noisy, clean.affine, "spineps"))
    assert any("given to it" in note for record in records.values() for note in record.notes)
    for disc_label in (122, 123):
        disc = meshes[f"disc-{disc_label}"]
        for vertebra_label in (disc_label - 100, disc_label - 99):
            on_edge = disc.vertex_data["edge_axis"] < 3
            facing = (disc.vertex_data["outside_label"] == vertebra_label) & on_edge
            partner = exact_matches(disc.vertices[facing], meshes[f"vertebra-{vertebra_label}"].vertices)
            assert facing.sum() > 100 and np.all(partner >= 0), (disc_label, vertebra_label)


@pytest.mark.parametrize("seed", [61, 62])
def test_raw_discs_take_the_vertebra_triangulation_of_their_contact(seed):
    """On a 1 mm phantom with a fifth of its border voxels relabelled, per-structure marching
    cubes leaves disc cube-centre vertices facing a vertebra without a vertebra vertex to be,
    and disc triangles on shared vertices that are no vertebra triangle. With
    ``conform_disc_contacts`` no such vertex is left, most such triangles are gone (those
    left are at the patch rim, where the vertebra's surface leaves the disc's), a second pass
    finds nothing to swap, and the discs stay closed and consistently oriented."""
    from spineflow.geometry.coincidence import exact_matches
    from spineflow.geometry.topology import closed_and_oriented
    from spineflow.meshing.contact_faces import conform_raw_contact
    from spineflow.testing.phantom import make_spine_phantom, ragged_borders

    phantom = make_spine_phantom(levels=(20, 21, 22, 23), spacing_mm=(1.0,) * 3, orientation="RAS", seed=seed)
    clean = phantom.label_map()
    label_map = LabelMap(ragged_borders(clean.labels, 0.2, seed), clean.affine, "spineps")
    params = MeshingParams.from_config(default_config())
    plain, _ = structure_surfaces(label_map, dataclasses.replace(params, conform_disc_contacts=False))
    meshes, records = structure_surfaces(label_map, params)

    def unmatched_and_foreign(found: dict, disc_label: int) -> tuple[int, int]:
        """Disc vertices facing a vertebra without its vertex; disc triangles on vertebra
        vertices that are no vertebra triangle."""
        disc, unmatched, foreign = found[f"disc-{disc_label}"], 0, 0
        for vertebra_label in (disc_label - 100, disc_label - 99):
            vertebra = found[f"vertebra-{vertebra_label}"]
            partner = exact_matches(disc.vertices, vertebra.vertices)
            unmatched += int(np.sum((disc.vertex_data["outside_label"] == vertebra_label) & (partner < 0)))
            on_vertebra = partner[disc.faces[(partner[disc.faces] >= 0).all(axis=1)]][:, ::-1]
            own = {tuple(np.roll(f, -int(np.argmin(f)))) for f in vertebra.faces.tolist()}
            foreign += sum(tuple(np.roll(f, -int(np.argmin(f)))) not in own for f in on_vertebra.tolist())
        return unmatched, foreign

    before = [unmatched_and_foreign(plain, d) for d in (120, 121, 122)]
    assert sum(u for u, _ in before) > 0 and sum(f for _, f in before) > 20
    after = [unmatched_and_foreign(meshes, d) for d in (120, 121, 122)]
    assert [u for u, _ in after] == [0, 0, 0]
    assert sum(f for _, f in after) < 0.4 * sum(f for _, f in before)
    removed = 0
    for disc_label in (120, 121, 122):
        disc, record = meshes[f"disc-{disc_label}"], records[f"disc-{disc_label}"]
        assert closed_and_oriented(disc.faces)
        assert len(disc.vertices) == (
            len(plain[f"disc-{disc_label}"].vertices)
            - record.contact_vertices_removed
            + record.contact_vertices_appended
        )
        for vertebra_label in (disc_label - 100, disc_label - 99):
            vertebra = meshes[f"vertebra-{vertebra_label}"]
            again, change = conform_raw_contact(disc, disc_label, vertebra, vertebra_label)
            assert change.regions == 0 and again is disc
        removed += record.contact_vertices_removed
    assert removed > 0
    for name in meshes:
        if name.startswith("vertebra-"):
            assert np.array_equal(meshes[name].vertices, plain[name].vertices)
            assert np.array_equal(meshes[name].faces, plain[name].faces)
