"""Smoothing filters: masked passes, kind-aware averaging, bounded edge fairing."""

import numpy as np
import pytest
import scipy.sparse as sp

from conftest import MRI, tilted_plane_grid

from spineflow.io.labels import LabelMap, load_label_map
from scipy.optimize import lsq_linear

from spineflow.geometry.topology import vertex_adjacency
from spineflow.smoothing.kernels import (
    FairingProblem,
    SolverStop,
    bounded_edge_fairing,
    fairing_system,
    hc_laplace_smooth,
    kind_averaging,
    laplace_smooth,
    taubin_smooth,
    uniform_laplacian,
    volume_gradient,
)
from spineflow.meshing.surfaces import structure_surfaces
from spineflow.smoothing.vertebra import edge_directions

# the fairing settings these tests use (the default preset's data weight; a solver stop of
# 500 iterations and 1e-3 of a voxel)
DATA_WEIGHT = 0.003
STOP = SolverStop(max_iterations=500, tolerance=1e-3)


def grid_mesh(n: int = 8, noise: float = 0.0, seed: int = 0):
    """An n x n vertex planar grid z = 0 (+ noise), two triangles per cell, and its faces."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    vertices[:, 2] += np.random.default_rng(seed).uniform(-noise, noise, n * n)
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return vertices, faces


def test_masked_passes_leave_unselected_vertices_bit_identical():
    vertices, faces = grid_mesh(noise=0.3)
    average = uniform_laplacian(vertex_adjacency(faces, len(vertices)))
    movable = np.zeros(len(vertices), dtype=bool)
    movable[::3] = True
    for smoothed in (
        laplace_smooth(vertices, average, 0.2, 80, movable),
        taubin_smooth(vertices, average, 0.5, -0.53, 30, movable),
    ):
        assert np.array_equal(smoothed[~movable], vertices[~movable])
        assert np.abs(smoothed[movable] - vertices[movable]).max() > 1e-3


def test_kind_averaging_keeps_kinds_apart_and_rims_along_themselves():
    vertices, faces = grid_mesh(6)
    kind = (vertices[:, 0] >= 3).astype(int)  # two halves meeting between x = 2 and x = 3
    adjacency = vertex_adjacency(faces, len(vertices))
    average, rim = kind_averaging(adjacency, kind)
    assert rim.tolist() == np.isin(vertices[:, 0], [2, 3]).tolist()
    coo = sp.coo_matrix(average - sp.diags(average.diagonal()))
    assert np.all(kind[coo.row] == kind[coo.col])
    on_rim_rows = rim[coo.row]
    assert np.all(rim[coo.col[on_rim_rows]])  # rim vertices average along the rim only
    # a rim vertex's neighbours along the rim lie on the same line x = const
    assert np.all(vertices[coo.row[on_rim_rows], 0] == vertices[coo.col[on_rim_rows], 0])
    np.testing.assert_allclose(np.asarray(average.sum(axis=1)).ravel(), 1.0)


def test_bounded_fairing_moves_along_directions_within_the_bound_and_pins():
    vertices, faces = grid_mesh(10, noise=0.4, seed=3)
    directions = np.tile([0.0, 0.0, 2.0], (len(vertices), 1))  # one "voxel" = 2 mm along z
    average = uniform_laplacian(vertex_adjacency(faces, len(vertices)))
    movable = np.ones(len(vertices), dtype=bool)
    movable[:10] = False
    faired, _, _ = bounded_edge_fairing(
        FairingProblem(vertices, directions, average, 0.1, DATA_WEIGHT, movable=movable), STOP
    )
    assert np.array_equal(faired[~movable], vertices[~movable])
    assert np.array_equal(faired[:, :2], vertices[:, :2])
    assert np.abs(faired[:, 2] - vertices[:, 2]).max() <= 0.2 + 1e-12
    assert np.abs(faired[:, 2] - vertices[:, 2]).max() > 0.19  # the bound is active somewhere


def test_bounded_fairing_recovers_a_tilted_plane_from_its_voxels():
    # ground truth: the plane n . x = 24.3 mm, voxelised at 1 x 1 x 2 mm, "vertebra" below it
    spacing, shape, index, normal, height = tilted_plane_grid()
    labels = np.zeros(shape, dtype=np.int16)
    labels[(height < 24.3) & np.all((index >= 3) & (index <= np.array(shape) - 4), axis=-1)] = 5
    affine = np.diag([*spacing, 1.0])
    raw = structure_surfaces(LabelMap(labels, affine, "spineps"))[0]["vertebra-5"]
    top = (np.abs(raw.vertices @ normal - 24.3) < 2.0) & np.all(
        (raw.vertices[:, :2] > 6) & (raw.vertices[:, :2] < 24), axis=1
    )
    directions = edge_directions(raw.vertex_data["edge_axis"], affine)
    # the top face is its own kind (as a disc-facing patch), the walls another
    kind = (np.abs(raw.vertices @ normal - 24.3) < 2.0).astype(int)
    average, rim = kind_averaging(vertex_adjacency(raw.faces, len(raw.vertices)), kind)
    movable = raw.vertex_data["edge_axis"] < 3
    full, _, _ = bounded_edge_fairing(
        FairingProblem(raw.vertices, directions, average, 0.5, DATA_WEIGHT, movable=movable), STOP
    )
    normals = np.zeros_like(raw.vertices)
    normals[top & ~rim] = normal  # penalise only the normal part of the Laplacian on the plane
    projected, _, _ = bounded_edge_fairing(
        FairingProblem(raw.vertices, directions, average, 0.5, DATA_WEIGHT, movable=movable, normals=normals),
        STOP,
    )
    raw_error = np.abs(raw.vertices[top] @ normal - 24.3).mean()
    full_error = np.abs(full[top] @ normal - 24.3).mean()
    projected_error = np.abs(projected[top] @ normal - 24.3).mean()
    assert raw_error > 0.2
    assert full_error < 0.4 * raw_error
    assert projected_error < 0.4 * raw_error


def _fairing_oracle(vertices, directions, average, bound, data_weight):
    """The bounded least-squares fairing written out densely, solved by scipy's lsq_linear."""
    laplacian = np.eye(len(vertices)) - average.toarray()
    # residual of vertex i along axis a: sum_j L_ij (r_j,a + t_j d_j,a)
    system = np.concatenate([laplacian * directions[:, axis] for axis in range(3)])
    target = np.concatenate([-(laplacian @ vertices[:, axis]) for axis in range(3)])
    data = np.diag(np.sqrt(data_weight) * np.linalg.norm(directions, axis=1))
    solution = lsq_linear(
        np.vstack([system, data]),
        np.concatenate([target, np.zeros(len(data))]),
        bounds=(-bound, bound),
        method="bvls",
        tol=1e-14,
    )
    return solution.x


def test_bounded_fairing_reaches_the_bounded_least_squares_optimum():
    vertices, faces = grid_mesh(9, noise=0.45, seed=5)
    directions = np.tile([0.0, 0.0, 1.0], (len(vertices), 1))
    directions[::4] = [0.0, 0.6, 0.8]  # not every vertex moves along the same axis
    average = uniform_laplacian(vertex_adjacency(faces, len(vertices)))
    faired, t, iterations = bounded_edge_fairing(
        FairingProblem(vertices, directions, average, 0.2, data_weight=0.003),
        SolverStop(max_iterations=20000, tolerance=1e-7),
    )
    expected = _fairing_oracle(vertices, directions, average, 0.2, 0.003)
    assert iterations <= 20000
    assert np.abs(expected).max() == pytest.approx(0.2)  # some bounds are active
    np.testing.assert_allclose(t, expected, atol=1e-4)
    np.testing.assert_array_equal(faired, vertices + t[:, None] * directions)


def test_bounded_fairing_holds_the_volume_slab():
    vertices, faces = grid_mesh(9, noise=0.45, seed=6)
    directions = np.tile([0.0, 0.0, 1.0], (len(vertices), 1))
    average = uniform_laplacian(vertex_adjacency(faces, len(vertices)))
    gradient = volume_gradient(vertices, faces, directions)
    _, free, _ = bounded_edge_fairing(FairingProblem(vertices, directions, average, 0.3, DATA_WEIGHT), STOP)
    limit = 0.25 * abs(gradient @ free)
    _, held, _ = bounded_edge_fairing(
        FairingProblem(
            vertices, directions, average, 0.3, DATA_WEIGHT, volume_gradient=gradient, volume_limit=limit
        ),
        STOP,
    )
    assert abs(gradient @ free) > limit
    assert abs(gradient @ held) == pytest.approx(limit, rel=1e-6)
    assert np.abs(held).max() <= 0.3


def _box_slab_projection(point, box, gradient, limit):
    """The compiled projection onto ``|y| <= box``, ``|gradient . y| <= limit``: (y, lambda)."""
    from spineflow.smoothing import _solver_kernels

    clipped = np.maximum(np.minimum(point, box), -box)
    return clipped, _solver_kernels.box_slab_projection(point, box, gradient, float(limit), 0.0, clipped)


def test_box_slab_projection_satisfies_its_optimality_conditions():
    rng = np.random.default_rng(7)
    point, box, gradient = rng.normal(size=200), rng.uniform(0.1, 1.0, 200), rng.normal(size=200)
    limit = 0.1 * abs(gradient @ np.clip(point, -box, box))
    projected, multiplier = _box_slab_projection(point, box, gradient, limit)
    # y = clip(p - lambda g), g . y on the slab's near side, lambda of the matching sign
    np.testing.assert_allclose(projected, np.clip(point - multiplier * gradient, -box, box), atol=1e-15)
    value = gradient @ projected
    assert abs(value) == pytest.approx(limit, rel=1e-9)
    assert np.sign(multiplier) == np.sign(value)
    inside, none = _box_slab_projection(0.01 * point, box, gradient, 1e9)
    np.testing.assert_array_equal(inside, np.clip(0.01 * point, -box, box))
    assert none == 0.0


def test_hc_laplace_equals_pymeshlab_filter():
    import pymeshlab

    raw = structure_surfaces(load_label_map(MRI))[0]["vertebra-6"]
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=raw.vertices, face_matrix=raw.faces.astype(np.int32)))
    for _ in range(10):
        mesh_set.apply_coord_hc_laplacian_smoothing()
    expected = mesh_set.current_mesh().vertex_matrix()
    smoothed = hc_laplace_smooth(raw.vertices, raw.faces, 10)
    assert np.abs(smoothed - expected).max() < 1e-9
    assert np.abs(smoothed - raw.vertices).max() > 0.1


def test_fairing_system_is_the_least_squares_normal_equations_of_its_energy():
    # dense reference: one residual row per summed vertex and axis (the normal component
    # alone where a normal is given), sqrt(w_i) (L_i (r + t d)); H = S^T S, b = -S^T c
    vertices, faces = grid_mesh(7, noise=0.3, seed=5)
    n = len(vertices)
    rng = np.random.default_rng(6)
    directions = rng.normal(size=(n, 3))
    kind = (vertices[:, 0] >= 3).astype(int) + (vertices[:, 1] >= 4)
    average, rim = kind_averaging(vertex_adjacency(faces, n), kind)
    assert (average.toarray() != 0).sum() != ((average.toarray() + average.toarray().T) != 0).sum()
    weights = np.where(rim, 1.7, 1.0) * rng.uniform(0.5, 1.5, n)
    normals = np.zeros((n, 3))
    patch = kind == 0
    normals[patch] = rng.normal(size=(int(patch.sum()), 3))
    laplacian = np.eye(n) - average.toarray()
    for rows in (None, patch, ~patch, rim):
        blocks, constants = [], []
        for i in range(n) if rows is None else np.flatnonzero(rows):
            root = np.sqrt(weights[i])
            if patch[i]:
                blocks.append(root * laplacian[i] * (directions @ normals[i]))
                constants.append(root * normals[i] @ (laplacian[i] @ vertices))
            else:
                for axis in range(3):
                    blocks.append(root * laplacian[i] * directions[:, axis])
                    constants.append(root * laplacian[i] @ vertices[:, axis])
        system = np.array(blocks)
        hessian, rhs = fairing_system(vertices, directions, average, weights, normals, rows=rows)
        np.testing.assert_allclose(hessian.toarray(), system.T @ system, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rhs, -system.T @ np.array(constants), rtol=0, atol=1e-12)
        assert hessian.has_sorted_indices


def test_fairing_systems_of_disjoint_rows_add_up_to_the_whole():
    vertices, faces = grid_mesh(7, noise=0.3, seed=8)
    directions = np.tile([0.0, 0.0, 1.0], (len(vertices), 1))
    average = uniform_laplacian(vertex_adjacency(faces, len(vertices)))
    normals = np.zeros_like(vertices)
    patch = vertices[:, 0] < 3
    normals[patch] = [0.0, 0.6, 0.8]
    weights = np.linspace(0.5, 1.5, len(vertices))
    whole = fairing_system(vertices, directions, average, weights, normals)
    first = fairing_system(vertices, directions, average, weights, normals, rows=patch)
    second = fairing_system(vertices, directions, average, weights, normals, rows=~patch)
    np.testing.assert_allclose((first[0] + second[0]).toarray(), whole[0].toarray(), atol=1e-12)
    np.testing.assert_allclose(first[1] + second[1], whole[1], atol=1e-12)
    assert abs(first[0]).sum() > 0 and abs(second[0]).sum() > 0
