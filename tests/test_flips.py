"""Edge flips of poor triangles: vertices unchanged, regions and orientation kept."""

from __future__ import annotations

import numpy as np

from spineflow.geometry.flips import flip_poor_triangles
from spineflow.geometry.measures import signed_volume, smallest_angles
from spineflow.geometry.topology import closed_and_oriented


def _cap_quad(height_mm: float = 0.05, bend_mm: float = 0.0):
    """Two triangles on the edge 0-1: (0, 1, 2) a cap whose apex 2 lies ``height_mm`` off
    the edge, (1, 0, 3) a fair one; vertex 3 raised ``bend_mm`` out of the plane."""
    vertices = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, height_mm, 0.0], [1.0, -1.5, bend_mm]])
    return vertices, np.array([[0, 1, 2], [1, 0, 3]])


def test_a_cap_on_a_flat_quad_is_flipped_to_the_other_diagonal():
    vertices, triangles = _cap_quad()
    before = smallest_angles(vertices, triangles).min()
    flipped, flips = flip_poor_triangles(vertices, triangles, np.zeros(2, dtype=int), below_deg=10.0)
    assert flips == 1
    assert {tuple(sorted(t)) for t in flipped.tolist()} == {(0, 2, 3), (1, 2, 3)}
    assert smallest_angles(vertices, flipped).min() > before + 10.0
    # same orientation: both new normals point where the old fair triangle's did
    normals = np.cross(
        vertices[flipped[:, 1]] - vertices[flipped[:, 0]], vertices[flipped[:, 2]] - vertices[flipped[:, 0]]
    )
    old = np.cross(vertices[1] - vertices[0], vertices[3] - vertices[0]) * -1.0
    assert np.all(normals @ old > 0)


def test_a_bent_quad_and_an_edge_between_regions_stay():
    # apex 0.3 mm off the edge (16.7 deg), the fair triangle bent 45 deg up: the new
    # triangles would be 21.7 deg apart, so the surface would move; with a 30 deg limit it flips
    vertices, triangles = _cap_quad(height_mm=0.3, bend_mm=1.5)
    one_region = np.zeros(2, dtype=int)
    flipped, flips = flip_poor_triangles(vertices, triangles, one_region, below_deg=20.0, max_bend_deg=10.0)
    assert flips == 0 and np.array_equal(flipped, triangles)
    _, flips = flip_poor_triangles(vertices, triangles, one_region, below_deg=20.0, max_bend_deg=30.0)
    assert flips == 1
    vertices, triangles = _cap_quad()
    flipped, flips = flip_poor_triangles(vertices, triangles, np.array([1, 2]))
    assert flips == 0 and np.array_equal(flipped, triangles)


def test_flips_keep_a_closed_surface_closed_oriented_and_its_volume():
    # a 2 x 2 x 1 mm box whose top has a vertex 0.014 mm from the top's diagonal 0-2: the
    # triangle (2, 0, 4) is a cap on that diagonal, which lies inside the top's region
    top = [[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [2.0, 2.0, 1.0], [0.0, 2.0, 1.0], [1.0, 0.98, 1.0]]
    bottom = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 2.0, 0.0]]
    vertices = np.array(top + bottom)
    triangles = [[0, 1, 4], [1, 2, 4], [2, 0, 4], [0, 2, 3], [5, 8, 7], [5, 7, 6]]
    for i, j in ((0, 1), (1, 2), (2, 3), (3, 0)):
        triangles += [[i, i + 5, j + 5], [i, j + 5, j]]
    triangles = np.array(triangles)
    refs = np.array([1, 1, 1, 1, 2, 2] + [3] * 8)
    assert closed_and_oriented(triangles) and signed_volume(vertices, triangles) > 0
    volume = signed_volume(vertices, triangles)
    assert smallest_angles(vertices, triangles[:4]).min() < 1.0
    flipped, flips = flip_poor_triangles(vertices, triangles, refs, below_deg=10.0)
    assert flips == 1
    assert closed_and_oriented(flipped)
    assert abs(signed_volume(vertices, flipped) - volume) < 1e-12
    assert smallest_angles(vertices, flipped[:4]).min() > 20.0
    assert np.array_equal(flipped[4:], triangles[4:])  # other regions untouched
