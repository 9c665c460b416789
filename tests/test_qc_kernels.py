"""The compiled QC kernels give today's numbers: curvature to the bit, self-intersection counts
exactly, on the real samples, on phantoms and on meshes made to cross themselves."""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import qc_reference as reference
from spineflow.geometry.measures import face_normals, vertex_normals
from spineflow.io.labels import load_label_map
from spineflow.meshing.surfaces import structure_surfaces
from spineflow.geometry import _kernels
from spineflow.qc import metrics as qc
from spineflow.qc.curvature import mean_curvature, ring_neighbourhood
from spineflow.smoothing.kernels import hc_laplace_smooth
from spineflow.testing.phantom import make_spine_phantom
from test_qc import icosphere


def _jittered(mesh, amplitude: float, seed: int) -> np.ndarray:
    """The vertices moved by uniform noise of ``amplitude`` x the mean edge length per axis:
    folds the surface through itself in places."""
    rng = np.random.default_rng(seed)
    corners = mesh.vertices[mesh.faces]
    edge = float(np.linalg.norm(corners[:, 1] - corners[:, 0], axis=1).mean())
    return mesh.vertices + rng.uniform(-amplitude * edge, amplitude * edge, mesh.vertices.shape)


@pytest.fixture(scope="module")
def sample_meshes(real_samples):
    """Raw surfaces of every real sample and of a two-level phantom, a few per input."""
    inputs = [
        (real_samples["mri"], "spineps", None),
        (real_samples["ct"], "spineps", None),
        (real_samples["totalseg"], "totalsegmentator", real_samples["totalseg_discs"]),
        (real_samples["verse004"], "verse", None),
        (real_samples["verse014"], "verse", None),
    ]
    meshes = {}
    for path, scheme, discs in inputs:
        surfaces, _ = structure_surfaces(load_label_map(path, scheme, discs))
        for name in sorted(surfaces)[:3]:
            meshes[f"{Path(path).name}:{name}"] = surfaces[name]
    phantom = make_spine_phantom(levels=(20, 21), spacing_mm=(1.0, 1.2, 1.5), orientation="LPS", seed=4)
    surfaces, _ = structure_surfaces(phantom.label_map())
    for name in sorted(surfaces):
        meshes[f"phantom:{name}"] = surfaces[name]
    return meshes


def _variants(mesh):
    """Vertex sets sharing the mesh's faces: raw, Taubin-smoothed, and jittered (crossing)."""
    return {
        "raw": mesh.vertices,
        "smooth": hc_laplace_smooth(mesh.vertices, mesh.faces, 10),
        "jitter": _jittered(mesh, 0.45, 0),
        "light jitter": _jittered(mesh, 0.2, 2),  # most fans stay embedded, a few fold
    }


def test_curvature_is_bit_identical_to_the_numpy_reference(sample_meshes):
    compared = 0
    for name, mesh in sample_meshes.items():
        neighbourhood = ring_neighbourhood(mesh.faces, len(mesh.vertices))
        for variant, vertices in _variants(mesh).items():
            normals = vertex_normals(vertices, mesh.faces, face_normals(vertices, mesh.faces))
            new = mean_curvature(vertices, mesh.faces, neighbourhood=neighbourhood, normals=normals)
            old = reference.mean_curvature(vertices, mesh.faces, neighbourhood=neighbourhood, normals=normals)
            assert np.array_equal(new, old, equal_nan=True), f"{name} {variant}"
            compared += np.isfinite(new).sum()
    assert compared > 100_000


def test_curvature_fallback_with_numpy_einsum_is_bit_identical(sample_meshes, monkeypatch):
    monkeypatch.setattr(_kernels, "_EINSUM_ORDER", False)
    for name, mesh in list(sample_meshes.items())[:4]:
        vertices = hc_laplace_smooth(mesh.vertices, mesh.faces, 10)
        assert np.array_equal(
            mean_curvature(vertices, mesh.faces),
            reference.mean_curvature(vertices, mesh.faces),
            equal_nan=True,
        ), name


def test_curvature_ignores_trailing_unreferenced_vertices():
    # numpy's reduceat dropped the last neighbour of the last referenced vertex when
    # unreferenced vertices followed it; the compiled sums do not
    vertices, faces = icosphere(10.0, 3)
    alone = mean_curvature(vertices, faces)
    padded = mean_curvature(np.vstack([vertices, [[50.0, 0, 0], [60.0, 0, 0]]]), faces)
    assert np.array_equal(padded[: len(vertices)], alone)
    assert np.isnan(padded[len(vertices) :]).all()


def test_self_intersection_counts_equal_the_reference(sample_meshes):
    crossing_meshes = 0
    for name, mesh in sample_meshes.items():
        for variant, vertices in _variants(mesh).items():
            new = qc.self_intersecting_faces(vertices, mesh.faces)
            old = reference.self_intersecting_faces(vertices, mesh.faces)
            assert new == old, f"{name} {variant}: {new} != {old}"
            crossing_meshes += new > 0
    assert crossing_meshes >= len(sample_meshes)  # every jittered mesh crosses itself


def test_candidate_pairs_hold_every_exactly_crossing_pair(sample_meshes):
    """The loose compiled test keeps every pair of overlapping boxes that the exact test
    confirms (checked against all overlapping pairs, found by brute force with a KD-tree)."""
    from scipy.spatial import cKDTree

    for (name, mesh), amplitude in zip(list(sample_meshes.items())[::3], itertools.cycle((0.6, 0.35))):
        vertices = _jittered(mesh, amplitude, 1)
        corners = vertices[mesh.faces]
        low, high = corners.min(axis=1), corners.max(axis=1)
        centre, radius = 0.5 * (low + high), 0.5 * np.linalg.norm(high - low, axis=1)
        pairs = cKDTree(centre).query_pairs(2.0 * radius.max() + 1e-9, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        keep = np.all((low[i] <= high[j]) & (low[j] <= high[i]), axis=1)
        i, j = i[keep], j[keep]
        exact = reference._faces_intersect(vertices, mesh.faces, i, j)
        confirmed = {(min(a, b), max(a, b)) for a, b in zip(i[exact], j[exact])}
        found = {tuple(p) for p in _kernels.crossing_candidate_pairs(vertices, mesh.faces)}
        assert len(confirmed) > 10, name
        assert confirmed <= found, f"{name}: {len(confirmed - found)} pairs missed"
        assert len(found) < 3 * len(confirmed) + 10  # and it is a tight filter


def test_self_intersection_edge_cases_match_the_reference():
    v1, f1 = icosphere(10.0, 3)
    v2, f2 = icosphere(10.0, 3, centre=(10.3, 0.17, 0.11))
    spheres = (np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)]))
    folded = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [1, 0.2, -1], [0.2, 1, 1]], float)
    huge = np.vstack([v1, [[-100.0, -100, 0], [100, -100, 0], [0, 100, 0]]])
    cases = {
        "spheres": spheres,
        "fold": (folded, np.array([[0, 1, 2], [0, 3, 4]])),
        "one huge face through a sphere": (huge, np.vstack([f1, [[len(v1), len(v1) + 1, len(v1) + 2]]])),
        "duplicate face": (v1, np.vstack([f1, f1[:1]])),
        "nan vertex": (np.vstack([v1, [[np.nan, 0, 0]]]), np.vstack([f1, [[0, 1, len(v1)]]])),
        "empty": (v1, np.zeros((0, 3), dtype=np.int64)),
    }
    for name, (vertices, faces) in cases.items():
        assert qc.self_intersecting_faces(vertices, faces) == reference.self_intersecting_faces(
            vertices, faces
        ), name
    assert qc.self_intersecting_faces(*cases["one huge face through a sphere"]) > 20


def test_numba_cache_goes_to_a_writable_folder(tmp_path, monkeypatch):
    """With the package folder read-only, the cache moves to $XDG_CACHE_HOME/spineflow/numba;
    an explicit NUMBA_CACHE_DIR is kept and filled by the compiled kernels."""
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    package = Path(_kernels.__file__).resolve().parent
    monkeypatch.setattr(_kernels, "_writable", lambda folder: not str(folder).startswith(str(package)))
    _kernels._ensure_cache_dir()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "xdg" / "spineflow" / "numba")

    cache = tmp_path / "explicit"
    code = (
        "import numpy as np\nfrom spineflow.qc.curvature import mean_curvature\n"
        "print(mean_curvature(np.eye(4)[:, :3], np.array([[0, 1, 2], [1, 2, 3], [0, 3, 1]])))"
    )
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    subprocess.run([sys.executable, "-c", code], check=True, env=environment, timeout=600)
    assert list(cache.rglob("*.nbi")), "no numba index file in NUMBA_CACHE_DIR"


def _fan(link_xy: np.ndarray, heights: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A vertex at the origin with link vertices ``link_xy`` (k, 2) at ``heights`` (k,), its
    faces (0, order[i], order[i + 1]) round the cycle ``order``."""
    vertices = np.vstack([[0.0, 0.0, 0.0], np.column_stack([link_xy, heights])])
    faces = np.array([[0, 1 + order[i], 1 + order[(i + 1) % len(order)]] for i in range(len(order))])
    return vertices, faces


def test_embedded_fans_certify_only_fans_that_wind_once():
    """A vertex's fan is certified crossing-free only when it is one closed cycle winding once
    round the vertex; a doubly wound (pentagram) fan is refused, and its faces that cross are
    counted as the reference counts them."""
    vertices, faces = icosphere(10.0, 3)
    normals = _kernels._face_normals(vertices, faces.astype(np.int64))
    assert _kernels._embedded_fans(vertices, faces.astype(np.int64), normals).all()

    angles = np.radians(np.arange(5) * 72.0)
    ring = np.column_stack([np.cos(angles), np.sin(angles)])
    once = _fan(ring, np.zeros(5), np.arange(5))
    twice = _fan(ring, np.array([0.0, 0.6, -0.6, 0.3, -0.3]), np.array([0, 2, 4, 1, 3]))
    open_fan = (once[0], once[1][:4])
    verdicts = {}
    for name, (v, f) in {"once": once, "twice": twice, "open": open_fan}.items():
        f = f.astype(np.int64)
        verdicts[name] = bool(_kernels._embedded_fans(v, f, _kernels._face_normals(v, f))[0])
    assert verdicts == {"once": True, "twice": False, "open": False}
    crossing = qc.self_intersecting_faces(*twice)
    assert crossing == reference.self_intersecting_faces(*twice)
    assert crossing >= 2


def _numpy_arctan2_is_libm() -> bool:
    """Whether this numpy's ``np.arctan2`` gives the C library's ``atan2`` bits (the compiled
    kernel's). On CPUs with AVX-512 numpy uses its own SIMD arctan2, which differs from libm
    by up to 2 ulp in about 7 % of the values (measured on an AMD EPYC with AVX512_ICL)."""
    y, x = np.random.default_rng(3).standard_normal((2, 4096))
    return np.array_equal(np.arctan2(y, x), [math.atan2(a, b) for a, b in zip(y, x)])


def test_triangle_quality_kernel_equals_the_numpy_reference(sample_meshes):
    """Per face, the compiled smallest angle and aspect ratio are numpy's to the bit where
    numpy's einsum adds (x + z) + y and its arctan2 is libm's, within a few ulp elsewhere
    (AVX-512 numpy), degenerate faces included."""
    compared = 0
    exact = _kernels.einsum_order_matches() and _numpy_arctan2_is_libm()
    for name, mesh in sample_meshes.items():
        for variant, vertices in _variants(mesh).items():
            faces = np.asarray(mesh.faces, dtype=np.int64)
            if variant == "raw":  # a collapsed face and a needle
                vertices = np.vstack([vertices, [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1e-9, 0]]])
                n = len(vertices)
                faces = np.vstack([faces, [[n - 4, n - 3, n - 2], [n - 4, n - 3, n - 1]]])
            new = _kernels.face_angle_quality(vertices, faces)
            old = reference.face_angle_quality(vertices, faces)
            for got, expected in zip(new, old):
                if exact:
                    assert np.array_equal(got, expected, equal_nan=True), f"{name} {variant}"
                else:
                    np.testing.assert_allclose(got, expected, rtol=1e-15, atol=0, err_msg=f"{name} {variant}")
            compared += len(faces)
    assert compared > 200_000


def test_topology_counts_equal_the_numpy_reference(sample_meshes):
    """The compiled topology counts equal the numpy / scipy code's on every sample mesh and on
    meshes broken on purpose: holes, a duplicated and a flipped face, a pinched vertex, a
    repeated vertex in a face, an extra edge-sharing face, unreferenced vertices."""
    from spineflow.geometry.topology import topology_counts

    cases = {}
    for name, mesh in sample_meshes.items():
        f = np.asarray(mesh.faces, dtype=np.int64)
        n = len(mesh.vertices)
        cases[name] = (f, n)
        cases[f"{name} holes"] = (f[5:], n)
        cases[f"{name} flipped"] = (np.vstack([f[:1, ::-1], f[1:]]), n)
        cases[f"{name} duplicate"] = (np.vstack([f, f[:1]]), n + 3)
        cases[f"{name} fin"] = (np.vstack([f, [[f[0, 0], f[0, 1], n]]]), n + 1)
        cases[f"{name} repeated corner"] = (np.vstack([f, [[f[0, 0], f[0, 0], f[9, 2]]]]), n)
    v, f = icosphere(5.0, 2)
    twin = np.vstack([f, f + len(v)])
    pinched = np.where(twin == len(v), 0, twin)  # two spheres sharing vertex 0
    cases["pinched spheres"] = (pinched, 2 * len(v))
    seen = set()
    for name, (faces, n) in cases.items():
        new, old = topology_counts(faces, n), reference.topology_counts(faces, n)
        assert new == old, f"{name}: {new} != {old}"
        seen.add(
            tuple(sorted(k for k, value in new.items() if value and k not in ("watertight", "manifold")))
        )
    assert topology_counts(pinched, 2 * len(v))["nonmanifold_vertices"] == 1
    assert len(seen) >= 5  # the broken meshes reach every kind of count


def test_two_ring_lists_the_neighbours_in_scipys_order(sample_meshes):
    """The compiled two-ring neighbourhood is scipy's sparse-product one, entry for entry and
    in the same order (the curvature sums follow it), also with a repeated vertex in a face
    and unreferenced vertices; three rings still come from scipy."""
    from spineflow.qc.curvature import sparse_ring_neighbourhood

    cases = {
        name: (np.asarray(mesh.faces, dtype=np.int64), len(mesh.vertices))
        for name, mesh in sample_meshes.items()
    }
    faces, n = cases[next(iter(cases))]
    cases["repeated corner, unreferenced vertices"] = (
        np.vstack([faces, [[faces[0, 0], faces[0, 0], faces[7, 1]]]]),
        n + 5,
    )
    for name, (faces, n) in cases.items():
        new, old = ring_neighbourhood(faces, n), sparse_ring_neighbourhood(faces, n, 2)
        assert np.array_equal(new[0], old[0]) and np.array_equal(new[1], old[1]), name
    three = ring_neighbourhood(faces, n, rings=3)
    assert np.array_equal(three[0], sparse_ring_neighbourhood(faces, n, 3)[0])
    assert three[1].sum() > ring_neighbourhood(faces, n)[1].sum()
