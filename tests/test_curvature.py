import numpy as np
import open3d as o3d

from spineflow.qc.curvature import mean_curvature, vertex_normals


def _sphere(radius, resolution=60):
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def test_sphere_mean_curvature_is_one_over_radius():
    for radius in (5.0, 20.0):
        vertices, faces = _sphere(radius)
        curvature = mean_curvature(vertices, faces)
        assert np.all(np.isfinite(curvature))
        assert np.allclose(curvature, 1.0 / radius, rtol=0.02)


def test_inward_faces_flip_the_sign():
    vertices, faces = _sphere(10.0)
    assert np.allclose(mean_curvature(vertices, faces[:, ::-1]), -0.1, rtol=0.02)


def test_cylinder_mean_curvature_is_half_over_radius():
    radius, height = 8.0, 40.0
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=120, split=40)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    curvature = mean_curvature(vertices, faces)
    # the lateral wall away from the caps' rims
    wall = (np.abs(vertices[:, 2]) < height / 2 - 4) & (
        np.abs(np.linalg.norm(vertices[:, :2], axis=1) - radius) < 1e-6
    )
    assert wall.sum() > 1000
    assert np.allclose(curvature[wall], 0.5 / radius, rtol=0.03)


def test_plane_is_flat_and_normals_point_out():
    vertices, faces = _sphere(10.0)
    normals = vertex_normals(vertices, faces)
    assert np.all(np.einsum("ij,ij->i", normals, vertices) > 0)
    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
    plane = np.column_stack([grid, np.zeros(len(grid))])
    index = np.arange(100).reshape(10, 10)
    quads = np.stack([index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]], -1).reshape(-1, 4)
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    curvature = mean_curvature(plane, triangles)
    assert np.nanmax(np.abs(curvature)) < 1e-9


def test_ring_neighbourhood_and_vertex_normals_match_plain_formulas():
    from spineflow.qc.curvature import ring_neighbourhood

    vertices, faces = _sphere(10.0, resolution=12)
    n = len(vertices)
    one_ring = [set() for _ in range(n)]
    for face in faces:
        for a in face:
            one_ring[a].update(int(b) for b in face if b != a)
    neighbour, counts = ring_neighbourhood(faces, n, rings=2)
    start = np.r_[0, np.cumsum(counts)]
    for v in range(n):
        two_ring = set().union(*(one_ring[w] for w in one_ring[v]), one_ring[v]) - {v}
        assert sorted(neighbour[start[v] : start[v + 1]].tolist()) == sorted(two_ring)
    assert np.array_equal(
        mean_curvature(vertices, faces),
        mean_curvature(
            vertices, faces, neighbourhood=(neighbour, counts), normals=vertex_normals(vertices, faces)
        ),
    )
    summed = np.zeros((n, 3))
    per_face = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    np.add.at(summed, faces.ravel(), np.repeat(per_face, 3, axis=0))  # face by face
    expected = summed / np.linalg.norm(summed, axis=1, keepdims=True)
    assert np.array_equal(vertex_normals(vertices, faces), expected)
    assert np.array_equal(vertex_normals(vertices, faces, per_face), expected)
