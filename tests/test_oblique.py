"""An oblique acquisition (voxel axes rotated against the world axes, as most spine MRI is
planned) gives the anatomy of the same label map in an axis-aligned frame, rotated: meshing,
vertebra smoothing and disc smoothing are equivariant under a rotation of the affine."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spineflow.discs.conforming import smooth_disc
from spineflow.io.labels import LabelMap, load_label_map
from test_discs import TPTBOX_MRI, disc_params, neighbours_of, smoothed_spine

ROTATION = Rotation.from_euler("xyz", [20.0, -15.0, 10.0], degrees=True).as_matrix()


@pytest.fixture(scope="module")
def straight_and_oblique():
    label_map = load_label_map(TPTBOX_MRI)
    turn = np.eye(4)
    turn[:3, :3] = ROTATION
    oblique = LabelMap(label_map.labels, turn @ label_map.affine, label_map.scheme)
    assert not np.allclose(np.abs(oblique.affine[:3, :3]) > 1e-6, np.eye(3, dtype=bool))  # oblique
    return [(m, *smoothed_spine(m, "default")) for m in (label_map, oblique)]


def _turned(vertices: np.ndarray) -> np.ndarray:
    return vertices @ ROTATION.T


def test_raw_meshes_are_the_rotated_straight_ones(straight_and_oblique):
    (_, straight, _), (_, oblique, _) = straight_and_oblique
    assert sorted(straight) == sorted(oblique)
    for name, mesh in straight.items():
        np.testing.assert_array_equal(oblique[name].faces, mesh.faces, err_msg=name)
        assert np.abs(oblique[name].vertices - _turned(mesh.vertices)).max() < 1e-9, name
        np.testing.assert_array_equal(oblique[name].vertex_data["edge_axis"], mesh.vertex_data["edge_axis"])


def test_smoothed_vertebrae_and_discs_are_the_rotated_straight_ones(straight_and_oblique):
    """The smoothing takes discrete decisions (a relaxation move kept or refused) on floats
    that the rotation perturbs at 1e-15 mm, so a few vertices may end elsewhere (here 53 of
    vertebra-6's 7,950, up to 0.44 mm, and up to 3 % of the discs next to it, up to 0.03 mm);
    every contact selection and the rest must agree."""
    (straight_map, straight_raw, straight), (oblique_map, oblique_raw, oblique) = straight_and_oblique
    assert sorted(straight) == sorted(oblique)
    for label, (_, mesh) in straight.items():
        turned = oblique[label][1]
        np.testing.assert_array_equal(turned.vertex_data["endplate"], mesh.vertex_data["endplate"])
        _assert_mostly_rotated(turned.vertices, mesh.vertices, f"vertebra-{label}", 0.99)
    params = disc_params("default")
    for name in ("disc-105", "disc-106"):
        label = int(name.split("-")[1])
        disc, _, _ = smooth_disc(
            straight_raw[name], label, neighbours_of(label, straight), params, straight_map.affine
        )
        turned, _, _ = smooth_disc(
            oblique_raw[name], label, neighbours_of(label, oblique), params, oblique_map.affine
        )
        np.testing.assert_array_equal(turned.faces, disc.faces, err_msg=name)
        _assert_mostly_rotated(turned.vertices, disc.vertices, name, 0.95)


def _assert_mostly_rotated(oblique_mm: np.ndarray, straight_mm: np.ndarray, name: str, within: float) -> None:
    assert oblique_mm.shape == straight_mm.shape, name
    gap_mm = np.linalg.norm(oblique_mm - _turned(straight_mm), axis=1)
    assert np.mean(gap_mm < 1e-5) >= within, f"{name}: {np.mean(gap_mm >= 1e-5):.2%} of vertices moved"
    assert np.median(gap_mm) < 1e-9, name
