"""FE element size: surfaces remeshed to fe.element_size_mm, conforming across contacts;
segment models cut from the stack; a lumbar segment of the demo data solved by CalculiX."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spineflow.fe.assembly import assemble, closed_and_oriented
from spineflow.fe.quality import min_dihedral_deg
from spineflow.fe.remesh import (
    SurfaceComplex,
    open_edge_points_mm,
    border_edges,
    sub_complex,
    RemeshSettings,
    crossing_centres_mm,
    finer_than_target,
    non_manifold_edges,
    patch_element_sizes_mm,
    open_structures,
    remesh_assembly,
    remesh_complex,
    rim_rings,
    surface_complex,
    target_sizes_mm,
    wall_thickness_mm,
)
from spineflow.fe.segments import segment_meshes, segment_name
from spineflow.fe.stage import build_model, fe_settings, fe_subject
from spineflow.fe.tetra import (
    boundary_faces,
    optimise_structures,
    optimise_tets,
    signed_volumes,
    tetrahedralise_structure,
)
from spineflow.geometry.distance import SurfaceIndex, surface_distance
from spineflow.pipeline import mesh_subject, read_meshes, smooth_subject
from spineflow.smoothing.relaxation import smallest_angles
from spineflow.testing.phantom import make_spine_phantom


def _edge_lengths(vertices, faces):
    corners = vertices[faces]
    return np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=2).ravel()


def _corner_keys(corners):
    """Each triangle of ``corners`` (k, 3, 3), mm, as the sorted tuple of its corners."""
    return [tuple(sorted(map(tuple, triangle.tolist()))) for triangle in corners]


def _assembly_triangles(assembly):
    """The set of :func:`_corner_keys` of every structure's triangles in ``assembly``."""
    return {
        key
        for surface in assembly.structures.values()
        for key in _corner_keys(assembly.points[surface.nodes[surface.faces]])
    }


@pytest.fixture(scope="module")
def lumbar(tmp_path_factory):
    """Smoothed L3-L5 of a 1 x 1 x 2 mm phantom."""
    tmp = tmp_path_factory.mktemp("remesh")
    phantom = make_spine_phantom(levels=(22, 23, 24), spacing_mm=(1.0, 1.0, 2.0), orientation="LAS", seed=7)
    phantom.save(tmp / "src", truth=False)
    mesh_subject("p", tmp / "src" / "labels.nii.gz", tmp / "raw")
    manifest = smooth_subject("p", tmp / "raw", tmp / "smoothed", tmp / "conv", tmp / "ifaces")
    assert manifest["status"] == "ok", manifest
    return tmp, read_meshes(tmp / "smoothed")


def test_surface_complex_stores_each_contact_once_and_rebuilds_every_surface(lumbar):
    _, surfaces = lumbar
    assembly = assemble(surfaces)
    complex_ = surface_complex(assembly)
    total = sum(len(s.faces) for s in assembly.structures.values())
    contact = sum(
        int((complex_.refs == ref).sum())
        for ref, patch in enumerate(complex_.patches, start=1)
        if len(patch) == 2
    )
    assert contact > 0 and len(complex_.triangles) == total - contact
    for surface in assembly.structures.values():
        rebuilt = complex_.structure_faces(surface.label)
        original = surface.nodes[surface.faces]

        def rotated(faces):  # each triangle from its smallest node, orientation kept
            start = np.argmin(faces, axis=1)
            return np.stack([faces[np.arange(len(faces)), (start + k) % 3] for k in range(3)], 1)

        assert sorted(map(tuple, rotated(rebuilt).tolist())) == sorted(map(tuple, rotated(original).tolist()))


def test_an_open_structure_is_found(lumbar):
    _, surfaces = lumbar
    complex_ = surface_complex(assemble(surfaces))
    assert open_structures(complex_) == set()
    own = np.flatnonzero(complex_.refs == complex_.patches.index((23,)) + 1)
    assert len(open_edge_points_mm(complex_, 23)) == 0
    removed = complex_.points[complex_.triangles[own[0]]]
    complex_.triangles = np.delete(complex_.triangles, own[0], axis=0)
    complex_.refs = np.delete(complex_.refs, own[0])
    assert open_structures(complex_) == {23}
    # the faulty edges are found where the triangle was: its three edges' midpoints
    expected = (removed + removed[[1, 2, 0]]) / 2
    found = open_edge_points_mm(complex_, 23)
    assert len(found) == 3 and np.allclose(np.sort(found, axis=0), np.sort(expected, axis=0))
    # a turned triangle: its three edges are used twice but in one direction
    far = own[len(own) // 2] - 1  # one of its own, not next to the removed one (shifted by the delete)
    complex_.triangles[far] = complex_.triangles[far][::-1]
    assert len(open_edge_points_mm(complex_, 23)) == 6


def test_remeshed_model_conforms_keeps_the_surface_and_has_the_element_size(lumbar):
    _, surfaces = lumbar
    # surface properties only: the MMG3D tet step (tested below) is off to save time
    fine, _, _ = build_model(surfaces, {"element_size_mm": None, "optimise_tets": False})
    mesh, assembly, report = build_model(surfaces, {"element_size_mm": 2.0, "optimise_tets": False})
    settings = RemeshSettings.from_config(fe_settings(None))
    assert all(p["shared_fraction"] == 1.0 for p in report["pairs"].values())
    assert len(report["pairs"]) == 4
    assert len(mesh.elements) < 0.5 * len(fine.elements)
    for label, name in mesh.names.items():
        faces = mesh.surfaces[name]
        assert closed_and_oriented(faces)
        lengths = _edge_lengths(mesh.nodes, faces)
        raw_lengths = _edge_lengths(surfaces[name].vertices, surfaces[name].faces)
        # half the voxel-sized input triangles or fewer; edges at most the size on average
        # (curvature and the Hausdorff bound shorten them), none far above it
        assert len(faces) < 0.6 * len(surfaces[name].faces), name
        assert lengths.mean() > raw_lengths.mean(), name
        assert 1.2 < lengths.mean() <= 2.0 and np.percentile(lengths, 99) < 2.0 * 1.6, name
        # every new surface node lies on the smoothed surface within the Hausdorff bound
        used = np.unique(faces)
        distance = surface_distance(mesh.nodes[used], SurfaceIndex(surfaces[name]))
        assert distance.max() <= settings.hausdorff_fraction * 2.0 + 0.05, (name, distance.max())
    # each contact: the disc's triangles there are the vertebra's, node for node
    for disc, vertebra in mesh.pairs:
        key = lambda f: set(map(tuple, np.sort(f, axis=1).tolist()))  # noqa: E731
        shared = key(mesh.surfaces[mesh.names[disc]]) & key(mesh.surfaces[mesh.names[vertebra]])
        assert len(shared) > 20, (disc, vertebra)
    assert assembly.records["remesh"]["triangles_after"] < assembly.records["remesh"]["triangles_before"]


def test_level_table_sizes_each_structure(lumbar):
    _, surfaces = lumbar
    table = [{"labels": [24, 24], "value": 1.2}, {"labels": [1, 28], "value": 2.5}]
    mesh, _, _ = build_model(surfaces, {"element_size_mm": table, "optimise_tets": False})
    means = {name: _edge_lengths(mesh.nodes, mesh.surfaces[name]).mean() for name in mesh.surfaces}
    assert (
        means["vertebra-24"] < 1.3 < 1.5 < min(means["vertebra-22"], means["vertebra-23"], means["disc-122"])
    )
    settings = RemeshSettings.from_config(fe_settings({"element_size_mm": table}))
    # a disc takes the level of the vertebra above it
    assert (settings.size_mm(123), settings.size_mm(124), settings.size_mm(24)) == (2.5, 1.2, 1.2)


def test_wall_thickness_of_a_slab():
    from test_contact import box

    # a closed 10 x 10 x 0.8 mm box: from either large face the far side is 0.8 mm away
    slab = box((0, 0, 0), (10, 10, 0.8))
    assert closed_and_oriented(slab.faces)
    thickness = wall_thickness_mm(slab.vertices, slab.faces)
    assert np.all(np.isfinite(thickness))
    assert np.allclose(np.sort(thickness)[:4], 0.8, atol=0.01)


def test_crossing_surfaces_are_found_per_structure():
    # two closed tetrahedra pushed through each other (one vertebra, one disc)
    tet = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]], float)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    from spineflow.fe.assembly import Assembly, StructureSurface

    def assembly_of(shift):
        points = np.concatenate([tet, tet + shift])
        structures = {
            "vertebra-20": StructureSurface("vertebra-20", 20, np.arange(4), tet, faces),
            "disc-120": StructureSurface("disc-120", 120, np.arange(4, 8), tet + shift, faces),
        }
        return Assembly(points, structures)

    # the two tetrahedra share no triangle: each is its own patch, not adjacent
    apart = surface_complex(assembly_of(np.array([5.0, 0, 0])))
    assert crossing_centres_mm(apart) == {}
    overlapping = surface_complex(assembly_of(np.array([0.5, 0.5, 0.5])))
    assert overlapping.patches == [(20,), (120,)]
    # not adjacent (no shared patch): crossings between them are not the remesher's concern
    assert crossing_centres_mm(overlapping) == {}
    # a flat triangle and a vertical one through its interior, both of one structure
    points = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [1, 1, -1], [1.5, 1.5, 1], [1, 1, 1]], float)
    crossing = np.array([[0, 1, 2], [3, 4, 5]])
    one = surface_complex(
        Assembly(points, {"vertebra-20": StructureSurface("vertebra-20", 20, np.arange(6), points, crossing)})
    )
    found = crossing_centres_mm(one)
    assert list(found) == [20] and len(found[20]) == 2


def test_segments_are_cut_from_the_stack_node_for_node(lumbar):
    _, surfaces = lumbar
    mesh, _, _ = build_model(surfaces, {"element_size_mm": 2.5, "optimise_tets": False})
    segments = segment_meshes(mesh)
    assert (
        list(segments) == [segment_name(22, 23), segment_name(23, 24)] == ["segment-L3-L4", "segment-L4-L5"]
    )
    for name, segment in segments.items():
        upper, disc, lower = {"segment-L3-L4": (22, 122, 23), "segment-L4-L5": (23, 123, 24)}[name]
        assert set(segment.names) == {upper, disc, lower}
        assert sorted(segment.pairs) == sorted([(disc, upper), (disc, lower)])
        for label in (upper, disc, lower):
            mine, theirs = segment.elements[segment.labels == label], mesh.elements[mesh.labels == label]
            np.testing.assert_array_equal(segment.nodes[mine], mesh.nodes[theirs])
            np.testing.assert_array_equal(
                segment.nodes[segment.surfaces[mesh.names[label]]],
                mesh.nodes[mesh.surfaces[mesh.names[label]]],
            )
        assert len(np.unique(segment.elements)) == len(segment.nodes)


def test_a_lumbar_segment_of_the_demo_data_solves_with_the_direct_solver(tmp_path):
    """The demo cohort's synthetic lumbar subject at the default element size: the FE stage
    writes segment-L4-L5 and CalculiX's default (direct, SPOOLES) solver solves it in
    equilibrium with a stiffness between the series-of-discs bounds."""
    from spineflow.fe.writers import load_case
    from spineflow.testing.phantom import DEMO_SUBJECTS
    from test_fe import MATERIALS, _solve_and_check

    spec = next(s for s in DEMO_SUBJECTS if s["subject"] == "synthetic-lumbar-pir")
    phantom = make_spine_phantom(**{k: v for k, v in spec.items() if k != "subject"})
    phantom.save(tmp_path / "src", truth=False)
    mesh_subject("demo", tmp_path / "src" / "labels.nii.gz", tmp_path / "raw")
    assert (
        smooth_subject(
            "demo", tmp_path / "raw", tmp_path / "smoothed", tmp_path / "conv", tmp_path / "ifaces"
        )["status"]
        == "ok"
    )
    manifest = fe_subject("demo", tmp_path / "smoothed", tmp_path / "fe", {"materials": MATERIALS})
    assert manifest["status"] == "ok", manifest
    assert set(manifest["segments"]) == {"segment-L1-L2", "segment-L2-L3", "segment-L3-L4", "segment-L4-L5"}
    deck = tmp_path / "fe" / "segment-L4-L5" / "model.inp"
    assert "*STATIC\n" in deck.read_text()  # no SOLVER= : CalculiX's default direct solver
    segment = segment_meshes(build_model(read_meshes(tmp_path / "smoothed"))[0])["segment-L4-L5"]
    assert len(segment.elements) == manifest["segments"]["segment-L4-L5"]["tets"]
    case = load_case(segment, 500.0)
    assert (segment.names[case.loaded], segment.names[case.fixed]) == ("vertebra-23", "vertebra-24")
    _solve_and_check(deck, segment, case)


@pytest.fixture(scope="module")
def totalseg_surfaces(tmp_path_factory, real_samples):
    """Smoothed vertebrae and discs of the TotalSegmentator CT sample (3 mm voxels)."""
    tmp = tmp_path_factory.mktemp("remesh_totalseg")
    mesh_subject(
        "ts", real_samples["totalseg"], tmp / "raw", "totalsegmentator", real_samples["totalseg_discs"]
    )
    manifest = smooth_subject("ts", tmp / "raw", tmp / "smoothed", tmp / "conv", tmp / "ifaces")
    assert manifest["status"] == "ok", manifest
    return read_meshes(tmp / "smoothed")


def test_rims_keep_their_input_edges_without_needles(totalseg_surfaces):
    # left to MMGS's non-manifold handling, this sample's rims (three triangles to an edge)
    # came out split into 0.09 mm pieces (median) with needle triangles beside them, 7.6 %
    # of all triangles below 10 deg; kept as required edges they stay the input's polylines
    assembly = assemble(totalseg_surfaces)
    settings = RemeshSettings.from_config(fe_settings(None))
    source = surface_complex(assembly)
    complex_ = remesh_complex(source, target_sizes_mm(assembly, settings), settings)
    rims_in = source.points[non_manifold_edges(source.triangles)]
    rims_out = complex_.points[non_manifold_edges(complex_.triangles)]
    assert len(rims_in) > 300

    def as_set(segments: np.ndarray) -> set:
        return {tuple(sorted(map(tuple, segment))) for segment in segments.tolist()}

    assert as_set(rims_out) == as_set(rims_in)  # the same segments, coordinates bit-identical
    angles = smallest_angles(complex_.points, complex_.triangles)
    assert np.percentile(angles, 1) >= 15.0 and np.mean(angles < 10.0) < 0.005, (
        np.percentile(angles, 1),
        np.mean(angles < 10.0),
    )


def test_default_model_meets_the_tet_quality_targets(lumbar):
    # issue 13's targets at the default element size: < 1 % of tets below 10 deg, < 0.1 %
    # below 5 deg, none inverted; without the MMG3D step TetGen's tets miss the 5 deg one
    _, surfaces = lumbar
    for optimise, meets in ((True, True), (False, False)):
        mesh, _, report = build_model(surfaces, {"optimise_tets": optimise})
        angles = min_dihedral_deg(mesh.nodes, mesh.elements)
        assert np.all(signed_volumes(mesh.nodes, mesh.elements) > 0)
        assert all(p["shared_fraction"] == 1.0 for p in report["pairs"].values())
        below_5, below_10 = np.mean(angles < 5.0), np.mean(angles < 10.0)
        assert ((below_5 < 0.001) and (below_10 < 0.01)) == meets, (optimise, below_5, below_10)


def test_optimised_tets_keep_every_surface_bit_identical(lumbar):
    # one MMG3D run for a vertebra, its disc and the next vertebra, whose surfaces share
    # coordinates at the contacts: each keeps its own surface and loses slivers
    _, surfaces = lumbar
    names = ["vertebra-23", "disc-123", "vertebra-24"]
    inputs = [tetrahedralise_structure(surfaces[n].vertices, surfaces[n].faces, n) for n in names]
    outputs = optimise_structures(inputs)
    assert len(outputs) == len(names)
    key = lambda f: set(map(tuple, np.sort(f, axis=1).tolist()))  # noqa: E731
    for name, (nodes, tets), (new_nodes, new_tets) in zip(names, inputs, outputs):
        n = len(surfaces[name].vertices)
        assert np.array_equal(new_nodes[:n], nodes[:n]), name
        assert key(boundary_faces(new_tets)) == key(surfaces[name].faces), name
        assert np.all(signed_volumes(new_nodes, new_tets) > 0), name
        before, after = min_dihedral_deg(nodes, tets), min_dihedral_deg(new_nodes, new_tets)
        assert np.count_nonzero(after < 5.0) < 0.5 * np.count_nonzero(before < 5.0), (
            name,
            np.count_nonzero(before < 5.0),
            np.count_nonzero(after < 5.0),
        )
        # same volume: the surface is the same closed surface
        volume_before, volume_after = (
            signed_volumes(nodes, tets).sum(),
            signed_volumes(new_nodes, new_tets).sum(),
        )
        assert np.isclose(volume_after, volume_before, rtol=1e-9), name
    # one structure alone gets the same treatment
    alone_nodes, alone_tets = optimise_tets(*inputs[0])
    assert np.array_equal(
        alone_nodes[: len(surfaces[names[0]].vertices)], inputs[0][0][: len(surfaces[names[0]].vertices)]
    )
    assert key(boundary_faces(alone_tets)) == key(surfaces[names[0]].faces)


def test_a_failed_joint_mmg3d_run_optimises_each_structure_alone(lumbar, monkeypatch):
    from mmgpy._mmgpy import MmgMesh3D

    _, surfaces = lumbar
    names = ["vertebra-23", "disc-123"]
    inputs = [tetrahedralise_structure(surfaces[n].vertices, surfaces[n].faces, n) for n in names]
    alone = [optimise_tets(*structure) for structure in inputs]
    real_remesh, calls = MmgMesh3D.remesh, []

    def fail_first(self, *args, **kwargs):
        calls.append(len(calls))
        if len(calls) == 1:
            raise RuntimeError("Remeshing failed in MMG3D_mmg3dlib")
        return real_remesh(self, *args, **kwargs)

    monkeypatch.setattr(MmgMesh3D, "remesh", fail_first)
    outputs = optimise_structures(inputs)
    assert len(calls) == 1 + len(names)  # the joint run, then one run per structure
    for (nodes, tets), (new_nodes, new_tets) in zip(alone, outputs):
        assert np.array_equal(new_nodes, nodes) and np.array_equal(new_tets, tets)


def test_a_disc_remeshed_alone_keeps_its_borders_and_orientation(lumbar):
    # MMGS orients each manifold piece consistently: alone, the disc's contact patches
    # (stored outward of their vertebrae) were turned over (181 inconsistent edges)
    _, surfaces = lumbar
    assembly = assemble(surfaces)
    settings = RemeshSettings.from_config(fe_settings(None))
    complex_ = surface_complex(assembly)
    refs = np.array([ref for ref, patch in enumerate(complex_.patches, start=1) if 123 in patch])
    part, nodes, _ = sub_complex(complex_, refs)
    borders = border_edges(part.triangles, part.refs)
    out = remesh_complex(part, target_sizes_mm(assembly, settings)[nodes], settings)
    assert len(out.triangles) < 0.6 * len(part.triangles)  # it was remeshed
    # every border node is kept, first and with its input coordinates
    assert np.array_equal(out.points[: len(out.source)], part.points[out.source])
    assert set(np.unique(borders).tolist()) <= set(out.source.tolist())
    disc = out.structure_faces(123)
    _, local = np.unique(disc, return_inverse=True)
    assert closed_and_oriented(local.reshape(-1, 3))
    # each contact patch still faces out of its vertebra: towards the disc's inside
    for ref in refs[[len(complex_.patches[r - 1]) == 2 for r in refs]]:
        faces = out.triangles[out.refs == ref]
        normals = np.cross(
            out.points[faces[:, 1]] - out.points[faces[:, 0]],
            out.points[faces[:, 2]] - out.points[faces[:, 0]],
        )
        inward = out.points[disc].mean(axis=(0, 1)) - out.points[faces].mean(axis=1)
        assert np.mean(np.einsum("ij,ij->i", normals, inward) > 0) > 0.9, ref


def test_touching_structures_keep_their_own_nodes_through_the_remesher():
    # two boxes face to face (vertebrae that touch): coincident but distinct nodes on the
    # shared plane, which matching MMGS's output by position alone merged
    from skimage.measure import marching_cubes

    volume = np.zeros((14, 12, 12))
    volume[2:12, 2:10, 2:10] = 1.0
    vertices, faces, _, _ = marching_cubes(volume, 0.5)
    vertices = np.round(vertices * 2.0) / 2.0  # on a half-voxel grid: the copy coincides exactly
    width = vertices[:, 0].max() - vertices[:, 0].min()
    second = vertices + [width, 0.0, 0.0]
    points = np.concatenate([vertices, second])
    triangles = np.concatenate([faces, faces + len(vertices)]).astype(np.int64)
    refs = np.repeat([1, 2], len(faces))
    complex_ = SurfaceComplex(points, triangles, refs, [(20,), (21,)])
    settings = RemeshSettings.from_config(fe_settings({"element_size_mm": 3.0}))
    coincident = set(map(tuple, second.tolist())) & set(map(tuple, vertices.tolist()))
    assert len(coincident) > 20
    # the triangles on the shared plane kept as they are: their coincident nodes stay
    plane = vertices[:, 0].max()
    required = np.all(points[triangles][:, :, 0] == plane, axis=1)
    assert required.sum() > 20
    out = remesh_complex(complex_, np.full(len(points), 3.0), settings, required)
    first_nodes = np.unique(out.triangles[out.refs == 1])
    second_nodes = np.unique(out.triangles[out.refs == 2])
    assert len(np.intersect1d(first_nodes, second_nodes)) == 0
    assert len(np.unique(out.source)) == len(out.source)
    for ref in (1, 2):
        own = out.triangles[out.refs == ref]
        assert closed_and_oriented(np.unique(own, return_inverse=True)[1].reshape(-1, 3))


def _finer_than_target_case(lumbar):
    """The lumbar phantom's assembly, the default remesh settings, its surface complex, target
    sizes (N,), patch element sizes (m,) and the triangles finer than their target (m,)."""
    assembly = assemble(lumbar[1])
    settings = RemeshSettings.from_config(fe_settings(None))
    complex_ = surface_complex(assembly)
    sizes = target_sizes_mm(assembly, settings)
    element = patch_element_sizes_mm(complex_, settings)
    fine = finer_than_target(complex_, sizes, element, settings.keep_below_edge_ratio)
    return assembly, settings, complex_, sizes, element, fine


def test_rim_rings_keep_both_sides_of_a_rim_where_one_side_is_kept(lumbar):
    # a rim node at a kept triangle: every triangle within two rings of it, on every patch
    # at the rim, is kept too, and nothing farther; the remesher keeps them as they are
    assembly, settings, complex_, _, _, fine = _finer_than_target_case(lumbar)
    assert settings.keep_rim_rings == 2
    triangles = complex_.triangles
    rim_nodes = np.unique(border_edges(triangles, complex_.refs))
    seeds = np.intersect1d(rim_nodes, triangles[fine])
    assert len(seeds) > 0
    first, second = rim_rings(complex_, fine, 1), rim_rings(complex_, fine, 2)
    np.testing.assert_array_equal(first, np.isin(triangles, seeds).any(axis=1))
    ring_nodes = np.unique(triangles[first])
    np.testing.assert_array_equal(second, np.isin(triangles, ring_nodes).any(axis=1))
    # both sides: at every seed, triangles of at least two patches (three at a disc's rim)
    patches_at_seed = [np.unique(complex_.refs[(triangles == node).any(axis=1)]) for node in seeds]
    assert min(len(refs) for refs in patches_at_seed) >= 2
    assert max(len(refs) for refs in patches_at_seed) == 3
    assert not rim_rings(complex_, fine, 0).any()
    assert not rim_rings(complex_, np.zeros(len(triangles), dtype=bool), 2).any()
    extra = second & ~fine
    assert 0 < extra.sum() < 0.2 * len(triangles)
    out, record = remesh_assembly(assembly, settings)
    assert record["kept_at_rims"] == int(extra.sum())
    kept = _assembly_triangles(out)
    assert all(key in kept for key in _corner_keys(complex_.points[triangles[extra]]))


def test_triangles_finer_than_their_target_are_kept_as_they_are(lumbar):
    # thin walls and narrow gaps: the target size there is below the smoothed triangles' own
    # edges, MMGS would only refine them, and refining made the remesher's self-crossings
    assembly, settings, complex_, sizes, element, fine = _finer_than_target_case(lumbar)
    assert settings.keep_below_edge_ratio == 1.0
    corners = complex_.points[complex_.triangles]
    mean_edge = _edge_lengths(complex_.points, complex_.triangles).reshape(-1, 3).mean(axis=1)
    target = sizes[complex_.triangles].min(axis=1)
    assert 0 < fine.sum() < 0.1 * len(fine)
    assert (target[fine] < mean_edge[fine]).all() and (target[fine] < element[fine]).all()
    assert not finer_than_target(complex_, sizes, element, 0.0).any()
    # coarse triangles (edges longer than the element size) are remeshed, not kept
    assert not finer_than_target(complex_, np.full(len(sizes), 2.25), np.full(len(fine), 2.25), 10.0).any()

    def kept(ratio: float) -> tuple[int, dict]:
        out, record = remesh_assembly(assembly, dataclasses.replace(settings, keep_below_edge_ratio=ratio))
        triangles = _assembly_triangles(out)
        return sum(key in triangles for key in _corner_keys(corners[fine])), record

    count, record = kept(1.0)
    assert count == fine.sum() and record["kept_finer_than_target"] == fine.sum()
    # without the setting MMGS remeshes most of them
    count, record = kept(0.0)
    assert count < 0.5 * fine.sum() and record["kept_finer_than_target"] == 0


def test_edge_flips_widen_the_remeshed_triangles_and_keep_the_surfaces_and_contacts(lumbar):
    # MMGS leaves needles where its new nodes meet the smoothed triangles it keeps; the flips
    # after it widen them without moving a node, inside patches, and every structure stays
    # closed and oriented with its contacts shared triangle for triangle
    assembly = assemble(lumbar[1])
    settings = RemeshSettings.from_config(fe_settings(None))
    assert settings.flip_below_deg == 10.0
    flipped, record = remesh_assembly(assembly, settings)
    unflipped, record_off = remesh_assembly(assembly, dataclasses.replace(settings, flip_below_deg=0.0))
    assert record_off["quality_flips"] == 0 and record["quality_flips"] > 0
    assert np.array_equal(flipped.points, unflipped.points)  # no node moved or added

    def poor(out, below):
        angles = [smallest_angles(out.points, s.nodes[s.faces]) for s in out.structures.values()]
        return int(sum((a < below).sum() for a in angles))

    assert poor(flipped, 10.0) < poor(unflipped, 10.0)
    assert poor(flipped, 5.0) <= poor(unflipped, 5.0)
    for name, surface in flipped.structures.items():
        assert closed_and_oriented(surface.faces), name
        assert len(surface.faces) == len(unflipped.structures[name].faces), name
    complex_, before = surface_complex(flipped), surface_complex(unflipped)
    # no new crossing (this phantom's smoothed surfaces cross at a few places already, which
    # the remesher keeps as they are)
    crossings = {label: len(c) for label, c in crossing_centres_mm(complex_).items()}
    assert crossings == {label: len(c) for label, c in crossing_centres_mm(before).items()}
    # a contact triangle is one triangle of both structures: the complex stores it once and
    # each contact patch has the same number of triangles as before the flips
    assert complex_.patches == before.patches
    assert np.array_equal(np.bincount(complex_.refs), np.bincount(before.refs))
