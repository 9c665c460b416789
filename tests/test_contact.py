"""Endplate contact selection by point-to-surface distance."""

import numpy as np
import pytest

from spineflow.smoothing.contact import TOLERANCE_MM, contact_mask
from spineflow.geometry.distance import SurfaceIndex, surface_distance
from spineflow.io.ply import SurfaceMesh


def box(low, high) -> SurfaceMesh:
    """Closed outward axis-aligned box, 12 triangles."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    vertices = low + corners * (high - low)
    faces = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return SurfaceMesh(vertices, faces)


def test_distance_is_point_to_surface_not_to_vertices():
    disc = box([0, 0, 0], [10, 10, 2])
    points = np.array([[5.0, 5.0, 2.5], [5.0, 5.0, 3.7], [5.0, 5.0, 1.0], [12.0, 5.0, 1.0]])
    distance = surface_distance(points, disc)
    # the first point is 0.5 mm above the middle of a face, 7 mm from the nearest vertex
    np.testing.assert_allclose(distance, [0.5, 1.7, 1.0, 2.0], atol=1e-5)


def test_contact_mask_threshold_is_inclusive_and_unites_both_discs():
    above = box([0, 0, 10], [10, 10, 12])
    below = box([0, 0, -2], [10, 10, 0])
    vertices = np.array([[5, 5, 9.3], [5, 5, 9.2], [5, 5, 0.7], [5, 5, 0.8], [5, 5, 5.0]])
    scenes = [SurfaceIndex(above), SurfaceIndex(below)]
    selected = contact_mask(vertices, scenes, 0.75)
    assert selected.tolist() == [True, False, True, False, False]
    assert contact_mask(vertices, [above], 0.75).tolist() == [True, False, False, False, False]
    assert contact_mask(vertices, [below], 0.8).tolist() == [False, False, True, True, False]


def test_bounding_box_prefilter_selects_exactly_what_all_distances_select():
    disc = box([0, 0, 0], [10, 8, 2])
    # points all around the box, many just beyond its faces, edges and corners
    points = np.random.default_rng(3).uniform([-2, -2, -2], [12, 10, 4], size=(20000, 3))
    expected = surface_distance(points, disc) <= 0.9 + TOLERANCE_MM
    selected = contact_mask(points, [SurfaceIndex(disc)], 0.9)
    assert selected.tolist() == expected.tolist()
    outside_box = np.any((points < [0, 0, 0]) | (points > [10, 8, 2]), axis=1)
    assert (selected & outside_box).sum() > 100  # the grown box matters


def test_contact_mask_without_discs_selects_nothing():
    vertices = np.zeros((4, 3))
    assert contact_mask(vertices, [], 0.8).tolist() == [False] * 4
    with pytest.raises(ValueError):
        contact_mask(vertices, [], -1.0)


def test_shared_vertices_have_zero_distance():
    disc = box([0.25, 0.5, 1.5], [3.75, 4.5, 2.5])
    distance = surface_distance(disc.vertices, disc)
    assert distance.max() == 0.0
