"""The QC stage's shared per-mesh work gives the numbers of the plain formulas."""

from __future__ import annotations

import numpy as np

from spineflow.geometry.topology import topology_counts
from spineflow.qc import metrics as qc
from spineflow.io.ply import SurfaceMesh
from spineflow.testing.report_sample import sample_meshes
from spineflow.qc.view import cluster_decimate

from test_qc import icosphere


def _fans_oracle(faces: np.ndarray, n: int) -> np.ndarray:
    """Fans per vertex by a loop: incident faces joined across edges of exactly two faces."""
    edge_faces: dict[tuple[int, int], list[int]] = {}
    for f, face in enumerate(faces):
        for k in range(3):
            a, b = sorted((int(face[k]), int(face[(k + 1) % 3])))
            edge_faces.setdefault((a, b), []).append(f)
    fans = np.zeros(n, dtype=np.int64)
    for v in range(n):
        incident = [f for f, face in enumerate(faces) if v in face]
        parent = {f: f for f in incident}

        def root(f):
            while parent[f] != f:
                f = parent[f]
            return f

        for (a, b), owners in edge_faces.items():
            if v in (a, b) and len(owners) == 2:
                parent[root(owners[0])] = root(owners[1])
        fans[v] = len({root(f) for f in incident})
    return fans


def test_topology_counts_match_a_loop_over_random_faces():
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(3, 10))
        faces = np.array([rng.choice(n, 3, replace=False) for _ in range(rng.integers(1, 16))])
        counts = topology_counts(faces, n)
        assert counts["nonmanifold_vertices"] == int(np.sum(_fans_oracle(faces, n) > 1))
        keys = {}
        for face in faces:
            for k in range(3):
                a, b = int(face[k]), int(face[(k + 1) % 3])
                keys.setdefault((min(a, b), max(a, b)), []).append(a)
        assert counts["boundary_edges"] == sum(len(s) == 1 for s in keys.values())
        assert counts["nonmanifold_edges"] == sum(len(s) > 2 for s in keys.values())
        assert counts["inconsistent_edges"] == sum(len(s) == 2 and s[0] == s[1] for s in keys.values())


def test_raw_reference_gives_the_numbers_of_the_raw_mesh():
    v, f = icosphere(10.0, 3)
    raw = SurfaceMesh(v, f)
    moved = v * 1.02 + 0.01 * np.sin(v)
    plain = qc.mesh_metrics(moved, f, raw=raw)
    shared = qc.mesh_metrics(
        moved,
        f,
        raw=qc.raw_reference(raw),
        curvature=qc.mean_curvature(moved, f),
        topology=topology_counts(f, len(v)),
    )
    assert plain.keys() == shared.keys()
    assert all(plain[k] == shared[k] or (np.isnan(plain[k]) and np.isnan(shared[k])) for k in plain)


def test_structure_rows_equal_one_mesh_metrics_call_per_variant():
    meshes = sample_meshes()["vertebra-20"]
    rows = qc.structure_metrics("s", "vertebra-20", meshes)
    mask = qc.contact_mask("vertebra-20", meshes)
    for row in rows:
        mesh = meshes[row["variant"]]
        alone = qc.mesh_metrics(
            mesh.vertices,
            mesh.faces,
            meshes["raw"] if row["variant"] != "raw" else None,
            mask if mask is not None and len(mask) == len(mesh.vertices) else None,
        )
        for key, value in alone.items():
            assert row[key] == value or (np.isnan(row[key]) and np.isnan(value)), key


def test_cluster_decimate_equals_row_wise_unique():
    mesh = sample_meshes()["vertebra-20"]["smoothed"]
    for cell in (0.7, 1.5, 3.0):
        vertices, faces, cluster = cluster_decimate(mesh.vertices, mesh.faces, cell)
        cells = np.floor((mesh.vertices - mesh.vertices.min(axis=0)) / cell).astype(np.int64)
        _, expected_cluster = np.unique(cells, axis=0, return_inverse=True)
        mapped = expected_cluster.reshape(-1)[mesh.faces]
        mapped = mapped[
            (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
        ]
        _, first = np.unique(np.sort(mapped, axis=1), axis=0, return_index=True)
        mapped = mapped[np.sort(first)]
        used = np.unique(mapped)
        renumber = np.full(expected_cluster.max() + 1, -1)
        renumber[used] = np.arange(len(used))
        assert np.array_equal(faces, renumber[mapped])
        assert np.array_equal(cluster, renumber[expected_cluster.reshape(-1)])
        assert len(vertices) == len(used)


def test_triangle_quality_equals_the_per_corner_formula():
    mesh = sample_meshes()["vertebra-20"]["smoothed"]
    v, f = mesh.vertices, mesh.faces
    p = [v[f[:, k]] for k in range(3)]
    angles = []
    for k in range(3):
        a, b = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
        angles.append(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b)))
    smallest = np.degrees(np.min(angles, axis=0))
    quality = qc.triangle_quality(v, f)
    assert quality["min_angle_deg"] == float(smallest.min())
    assert quality["min_angle_p5_deg"] == float(np.percentile(smallest, 5))
