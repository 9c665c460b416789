import nibabel as nib
import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import MRI, TOTALSEG, TOTALSEG_DISCS, VERSE004, VERSE014, CT, edge_counts, signed_volume
from spineflow.labels import LabelMap, load_label_map
from spineflow.surface import structure_surfaces

CASES = [(MRI, "spineps", None), (TOTALSEG, "totalsegmentator", TOTALSEG_DISCS),
         (VERSE004, "verse", None), (VERSE014, "verse", None), (CT, "spineps", None)]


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
        centres = np.argwhere(label_map.labels == label) @ label_map.affine[:3, :3].T + label_map.affine[:3, 3]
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
    second, _ = structure_surfaces(LabelMap(nib.orientations.apply_orientation(relabelled, transform)
                                            .astype(np.int16), ras_affine, "spineps"))
    for name in first:
        a, b = first[name].vertices, second[name].vertices
        hausdorff = max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())
        assert hausdorff < 0.01, name
        assert signed_volume(second[name].vertices, second[name].faces) > 0


def test_fragments_dropped_and_small_structures_skipped():
    labels = np.zeros((30, 30, 30), np.int16)
    labels[5:20, 5:20, 5:20] = 20
    labels[25, 25, 25] = 20          # single-voxel noise
    labels[2:4, 25:27, 2:4] = 21     # an 8-voxel "vertebra": too small to mesh
    meshes, records = structure_surfaces(LabelMap(labels, np.eye(4), "spineps"))
    assert list(meshes) == ["vertebra-20"]
    assert records["vertebra-20"].dropped_voxels == 1
    assert records["vertebra-20"].kept_voxels == 15 ** 3
    assert "not meshed" in " ".join(records["vertebra-21"].notes)
