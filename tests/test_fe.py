"""FE stage: conforming tetrahedral models checked by a real solver (CalculiX ccx).

The models are solved for the TPTBox MRI sample and a small phantom; the tests assert that
ccx finishes, that the reaction equals the applied load (equilibrium: a model whose disc is
not bonded would give 0), and that the axial stiffness lies between the closed-form
series-of-discs bounds. A deliberately unshared interface is caught by the project's own
check before any solver runs.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from spineflow.fe.check import InterfaceError, check_conforming, interface_report
from spineflow.fe.quality import min_dihedral_deg, quality_rows
from spineflow.fe.solver import run_ccx
from spineflow.fe.stage import axial_stiffness_estimate, build_model, fe_subject
from spineflow.fe.tetra import TetMesh, quadratic, signed_volumes
from spineflow.fe.writers import load_case, write_model_inp
from spineflow.testing.phantom import make_spine_phantom
from spineflow.pipeline import mesh_subject, read_meshes, smooth_subject

# Test models: surface nodes only (no interior Steiner points), so the direct solver is quick.
SMALL = {"tetgen_switches": "pYQ", "optimise_tets": False, "load_n": 500.0}
DISC = {"youngs_modulus_mpa": 4.2, "poisson_ratio": 0.45, "source": "test"}
MATERIALS = {"bone": {"youngs_modulus_mpa": 12000.0, "poisson_ratio": 0.3, "source": "test"}, "disc": DISC}


def _smoothed(tmp_path, subject, segmentation):
    folder = tmp_path / subject
    mesh_subject(subject, segmentation, folder / "raw")
    manifest = smooth_subject(
        subject, folder / "raw", folder / "smoothed", folder / "conv", folder / "ifaces"
    )
    assert manifest["status"] == "ok", manifest
    return folder


@pytest.fixture(scope="module")
def mri_fe(tmp_path_factory, real_samples):
    folder = _smoothed(tmp_path_factory.mktemp("fe_mri"), "mri", real_samples["mri"])
    manifest = fe_subject("mri", folder / "smoothed", folder / "fe", {**SMALL, "materials": MATERIALS})
    return folder, manifest


@pytest.fixture(scope="module")
def phantom_surfaces(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fe_phantom")
    phantom = make_spine_phantom(levels=(20, 21, 22), spacing_mm=(2.0, 2.0, 2.0), orientation="RAS", seed=4)
    phantom.save(tmp / "src", truth=False)
    folder = _smoothed(tmp, "phantom", tmp / "src" / "labels.nii.gz")
    return read_meshes(folder / "smoothed")


def _stiffness_bounds(mesh, case):
    nu = DISC["poisson_ratio"]
    estimate = axial_stiffness_estimate(mesh, case, DISC["youngs_modulus_mpa"])
    confined = (1 - nu) / ((1 + nu) * (1 - 2 * nu))
    return estimate["stiffness_n_per_mm"], confined


def _solve_and_check(deck, mesh, case):
    result = run_ccx(deck, timeout_s=300)  # no ccx: FileNotFoundError (setup installs it)
    assert result.finished, result.log[-2000:]
    applied = -case.axis * case.force_n
    # equilibrium: the support carries exactly the applied load (1e-3 relative)
    np.testing.assert_allclose(-result.reaction, applied, atol=1e-3 * case.force_n)
    assert len(result.displacements) == len(case.loaded_nodes)
    # the loaded vertebra moves as a rigid body (bone is 3000 times stiffer than disc):
    # fit u(p) = t + w x (p - c) to its nodes, read the shortening at the centroid of the
    # disc below it (the load's resultant passes through the vertebra's node centroid, so
    # it also tilts the stack; the tilt does not shorten the disc at its own centroid)
    points = mesh.nodes[case.loaded_nodes]
    centre = points.mean(0)
    r = points - centre
    rows = np.zeros((3 * len(r), 6))
    for k in range(3):
        rows[k::3, k] = 1.0
    rows[0::3, 4], rows[0::3, 5] = r[:, 2], -r[:, 1]
    rows[1::3, 3], rows[1::3, 5] = -r[:, 2], r[:, 0]
    rows[2::3, 3], rows[2::3, 4] = r[:, 1], -r[:, 0]
    t_w = np.linalg.lstsq(rows, result.displacements.ravel(), rcond=None)[0]
    top_disc = next(d for d, v in sorted(mesh.pairs) if v == case.loaded)
    from spineflow.fe.writers import interface_faces

    contact = mesh.nodes[np.unique(interface_faces(mesh, top_disc, case.loaded)[0])].mean(0)
    at_disc = t_w[:3] + np.cross(t_w[3:], contact - centre)
    shortening = float(-(at_disc @ case.axis))
    stiffness = case.force_n / shortening
    estimate, confined = _stiffness_bounds(mesh, case)
    # between the free-bulging (uniaxial stress) value E A / h per disc and the fully
    # confined (uniaxial strain) one, (1-nu)/((1+nu)(1-2nu)) = 3.79 times larger
    ratio = stiffness / estimate
    print(f"stiffness {stiffness:.1f} N/mm, series-of-discs E A / h {estimate:.1f} N/mm, ratio {ratio:.2f}")
    assert 1.0 <= ratio <= confined, (stiffness, estimate, ratio)
    return ratio


def test_mri_model_is_conforming_and_written(mri_fe):
    folder, manifest = mri_fe
    assert manifest["status"] == "ok", manifest
    fe = folder / "fe"
    text = (fe / "mesh.inp").read_text()
    for name in ("VERTEBRA_5", "VERTEBRA_6", "VERTEBRA_7", "DISC_105", "DISC_106"):
        assert f"ELSET={name}\n" in text
    for disc, vertebra in ((105, 5), (105, 6), (106, 6), (106, 7)):
        assert f"*NSET, NSET=IFACE_{disc}_{vertebra}\n" in text
        assert f"*SURFACE, NAME=ENDPLATE_{vertebra}_{disc}, TYPE=ELEMENT\n" in text
    keywords = set(re.findall(r"^\*([A-Z]+)", text, flags=re.M))
    assert keywords == {"NODE", "ELEMENT", "NSET", "SURFACE"}  # nothing else in mesh.inp
    import json

    report = json.loads((fe / "interfaces.json").read_text())
    assert report["coincident_disc_nodes"] == 0
    assert len(report["pairs"]) == 4
    assert min(p["shared_fraction"] for p in report["pairs"].values()) >= 0.999
    import meshio

    vtu = meshio.read(fe / "mesh.vtu")
    labels = vtu.cell_data["label"][0]
    assert set(np.unique(labels).tolist()) == {5, 6, 7, 105, 106}
    assert (signed_volumes(vtu.points, vtu.cells[0].data) > 0).all()  # 0 inverted tets
    # vertebrae 5 and 6 touch in the segmentation: recorded, never bonded
    assert manifest["vertebra_contacts"]


def test_mri_model_solves_in_equilibrium(mri_fe):
    folder, _ = mri_fe
    mesh, _, _ = build_model(read_meshes(folder / "smoothed"), SMALL)  # the stage's model
    case = load_case(mesh, SMALL["load_n"])
    assert (folder / "fe" / "model.inp").is_file()
    _solve_and_check(folder / "fe" / "model.inp", mesh, case)


def test_phantom_model_solves_and_unshared_interface_is_caught(phantom_surfaces, tmp_path):
    mesh, _, report = build_model(phantom_surfaces, SMALL)
    assert all(p["shared_fraction"] == 1.0 for p in report["pairs"].values())
    assert min(r["fe_inverted"] for r in quality_rows(mesh)) == 0
    case = load_case(mesh, 500.0)
    write_model_inp(tmp_path / "model.inp", mesh, case, MATERIALS)
    from spineflow.fe.writers import write_mesh_inp

    write_mesh_inp(tmp_path / "mesh.inp", mesh)
    _solve_and_check(tmp_path / "model.inp", mesh, case)

    # the same model with disc 121's nodes duplicated: an unshared interface
    broken = _unshare(mesh, 121)
    with pytest.raises(InterfaceError, match=r"disc 121 / vertebra 2[12]"):
        check_conforming(broken)
    assert interface_report(broken)["coincident_disc_nodes"] > 0


def _unshare(mesh, disc):
    """A copy of ``mesh`` whose disc ``disc`` uses its own copies of all its nodes."""
    elements = mesh.elements.copy()
    mine = mesh.labels == disc
    used = np.unique(elements[mine])
    copies = len(mesh.nodes) + np.arange(len(used))
    elements[mine] = copies[np.searchsorted(used, elements[mine])]
    nodes = np.concatenate([mesh.nodes, mesh.nodes[used]])
    return TetMesh(nodes, elements, mesh.labels, mesh.names, mesh.surfaces, mesh.pairs)


def test_c3d10_model_solves_and_numbers_fit_calculix(tmp_path):
    phantom = make_spine_phantom(levels=(20, 21), spacing_mm=(3.0, 3.0, 3.0), orientation="LPS", seed=5)
    phantom.save(tmp_path / "src", truth=False)
    folder = _smoothed(tmp_path, "coarse", tmp_path / "src" / "labels.nii.gz")
    manifest = fe_subject(
        "coarse", folder / "smoothed", folder / "fe", {**SMALL, "element": "C3D10", "materials": MATERIALS}
    )
    assert manifest["status"] == "ok", manifest
    fe = folder / "fe"
    for name in ("mesh.inp", "model.inp"):
        for line in (fe / name).read_text().splitlines():
            if not line.startswith("*"):  # ccx reads at most 20 characters per number
                assert max(len(field.strip()) for field in line.split(",")) <= 20, line
    assert "TYPE=C3D10" in (fe / "mesh.inp").read_text()
    result = run_ccx(fe / "model.inp", timeout_s=300)
    assert result.finished, result.log[-2000:]
    axis = np.asarray(manifest["model"]["axis"])
    np.testing.assert_allclose(-result.reaction, -axis * SMALL["load_n"], atol=1e-3 * SMALL["load_n"])
    assert manifest["model"]["held"] == []


def test_quadratic_elements_share_midside_nodes(phantom_surfaces):
    mesh, _, _ = build_model(phantom_surfaces, SMALL)
    quad = quadratic(mesh)
    assert quad.element_type == "C3D10" and quad.elements.shape[1] == 10
    corners = quad.nodes[quad.elements[:, :4]]
    np.testing.assert_array_equal(quad.nodes[quad.elements[:, 4]], (corners[:, 0] + corners[:, 1]) / 2)
    # one midside node per edge: the interface edges carry one node for disc and vertebra
    edges = np.unique(
        np.sort(
            np.concatenate(
                [mesh.elements[:, [a, b]] for a, b in ((0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3))]
            ),
            axis=1,
        ),
        axis=0,
    )
    assert len(quad.nodes) == len(mesh.nodes) + len(edges)
    report = check_conforming(quad)
    assert report["coincident_disc_nodes"] == 0
    # faces are made of corner nodes only: midside nodes numbered beyond the face keys'
    # 2**21 (a big C3D10 model) leave the check's answer as it is
    pad = 1 << 21
    elements = quad.elements.copy()
    elements[:, 4:] += pad
    corner_count = len(mesh.nodes)
    nodes = np.concatenate([quad.nodes[:corner_count], np.zeros((pad, 3)), quad.nodes[corner_count:]])
    big = TetMesh(nodes, elements, quad.labels, quad.names, quad.surfaces, quad.pairs)
    assert check_conforming(big) == report


def test_dihedral_angles_of_known_tets():
    regular = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    np.testing.assert_allclose(
        min_dihedral_deg(regular, np.array([[0, 1, 2, 3]])), np.degrees(np.arccos(1 / 3))
    )
    corner = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    np.testing.assert_allclose(
        min_dihedral_deg(corner, np.array([[0, 1, 2, 3]])), np.degrees(np.arccos(1 / np.sqrt(3)))
    )
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, 1e-3]], float)
    assert min_dihedral_deg(flat, np.array([[0, 1, 2, 3]]))[0] < 1.0


def test_tetgen_rejects_a_crossing_surface_and_leaves_no_file_in_the_working_folder(tmp_path, monkeypatch):
    """Two overlapping spheres as one surface: TetGen refuses it with an error naming the
    structure, and its skipped-faces dump goes to a scratch folder, not the working folder."""
    from spineflow.fe.tetra import TetGenRejected, tetrahedralise_structure
    from test_qc import icosphere

    first, first_faces = icosphere(10.0, 3)
    second, second_faces = icosphere(10.0, 3, centre=(10.3, 0.17, 0.11))
    vertices = np.vstack([first, second])
    faces = np.vstack([first_faces, second_faces + len(first)])
    monkeypatch.chdir(tmp_path)
    with pytest.raises(TetGenRejected, match="vertebra-20: TetGen failed: .*self-intersections"):
        tetrahedralise_structure(vertices, faces, "vertebra-20")
    assert list(tmp_path.iterdir()) == []
    nodes, tets = tetrahedralise_structure(first, first_faces, "vertebra-21")
    assert np.array_equal(nodes[: len(first)], first) and len(tets) > 1000
    assert list(tmp_path.iterdir()) == []


def test_a_structure_tetgen_rejects_once_remeshed_keeps_its_smoothed_triangles(phantom_surfaces, monkeypatch):
    """TetGen rejecting a remeshed disc: the model is built again with that disc's smoothed
    triangles kept as they are (every other structure still remeshed), not given up."""
    import spineflow.fe.tetra as tetra

    real = tetra.tetrahedralise_structure
    smoothed = {name: {tuple(p) for p in mesh.vertices.tolist()} for name, mesh in phantom_surfaces.items()}
    calls = []

    def rejects_remeshed_disc(vertices, faces, name, *args, **kwargs):
        calls.append(name)
        if name == "disc-121" and {tuple(p) for p in vertices.tolist()} != smoothed[name]:
            raise tetra.TetGenRejected(name, f"{name}: TetGen failed: (test) a remeshed disc")
        return real(vertices, faces, name, *args, **kwargs)

    monkeypatch.setattr(tetra, "tetrahedralise_structure", rejects_remeshed_disc)
    mesh, assembly, report = build_model(phantom_surfaces, SMALL)
    assert calls.count("disc-121") == 2
    assert assembly.records["kept_for_tetgen"] == ["disc-121"]
    assert "disc-121" in assembly.records["remesh"]["kept_structures"]
    label = next(k for k, v in mesh.names.items() if v == "disc-121")
    disc_nodes = np.unique(mesh.elements[mesh.labels == label])
    on_surface = {tuple(p) for p in mesh.nodes[np.unique(mesh.surfaces["disc-121"])].tolist()}
    assert on_surface == smoothed["disc-121"]
    assert len(disc_nodes) >= len(on_surface)
    for name in ("vertebra-20", "vertebra-22"):  # not touching disc 121: remeshed
        surface = {tuple(p) for p in mesh.nodes[np.unique(mesh.surfaces[name])].tolist()}
        assert surface != smoothed[name]
    assert all(p["shared_fraction"] == 1.0 for p in report["pairs"].values())


def test_a_rim_flip_that_folds_the_surface_flat_is_refused():
    """The flip to the diagonal w1-w2 of quad w1-u-w2-v: made where the quad is convex,
    refused where v lies inside triangle w1-u-w2 (the new faces would fold onto each other)."""
    from spineflow.fe.assembly import _flip_allowed
    from spineflow.geometry.topology import flip_edges_to_contain

    faces = np.array([[0, 1, 3], [2, 3, 1]])  # (w1, u, v), (w2, v, u)
    target = np.array([[0, 1, 2]])  # (w1, u, w2)
    for v, convex in (((-2.0, 2.0, 0.0), True), ((1.0, 1.0, 0.0), False)):
        vertices = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0], v])
        flipped, made, refused = flip_edges_to_contain(faces, target, 4, _flip_allowed(vertices))
        assert (made, refused) == ((1, 0) if convex else (0, 1))
        assert np.array_equal(flipped, [[0, 1, 2], [2, 3, 0]] if convex else faces)
        assert flip_edges_to_contain(faces, target, 4)[1] == 1  # unguarded, it flips either way


def test_a_disc_keeps_its_rim_triangles_where_the_flip_would_fold_it():
    """A disc of a 0.5 x 0.5 x 4 mm phantom whose rim has a disc-only vertex inside a
    vertebra triangle (tests/data/fe/README.md): flipping the disc's edge to contain that
    triangle folds the disc onto itself and TetGen rejected the disc; the guarded flip
    leaves those two triangles, and TetGen meshes the disc."""
    from pathlib import Path

    import spineflow.fe.assembly as assembly_module
    from spineflow.fe.assembly import StructureSurface, conform_pair
    from spineflow.fe.tetra import TetGenRejected, tetrahedralise_structure
    from spineflow.geometry._kernels import crossing_candidate_pairs
    from spineflow.geometry.coincidence import exact_matches
    from spineflow.geometry.intersection import faces_intersect

    case = np.load(Path(__file__).parent / "data" / "fe" / "folded_rim_flip.npz")
    vertebra_vertices = case["vertebra_vertices"]

    def conformed(allow_every_flip: bool):
        vertebra = StructureSurface(
            "vertebra-24",
            24,
            np.arange(len(vertebra_vertices)),
            vertebra_vertices,
            case["vertebra_faces"].astype(np.int64),
        )
        nodes = exact_matches(case["disc_vertices"], vertebra_vertices)
        disc_faces = case["disc_faces"].astype(np.int64)
        with pytest.MonkeyPatch.context() as patch:
            if allow_every_flip:
                patch.setattr(assembly_module, "_flip_allowed", lambda vertices: None)
            return conform_pair(case["disc_vertices"], disc_faces, nodes, vertebra)

    def crossings(vertices, faces):
        pairs = crossing_candidate_pairs(vertices, faces)
        return int(faces_intersect(vertices, faces, pairs[:, 0], pairs[:, 1]).sum()) if len(pairs) else 0

    vertices, faces, _, record = conformed(allow_every_flip=False)
    assert record["rim_flips_refused"] == 1 and record["rim_flips"] == 6
    assert crossings(vertices, faces) == 0
    nodes, tets = tetrahedralise_structure(vertices, faces, "disc-123")
    assert len(tets) > 10_000
    unguarded_vertices, unguarded_faces, _, unguarded = conformed(allow_every_flip=True)
    assert unguarded["rim_flips"] == 7
    assert crossings(unguarded_vertices, unguarded_faces) > 0
    with pytest.raises(TetGenRejected, match="self-intersections"):
        tetrahedralise_structure(unguarded_vertices, unguarded_faces, "disc-123")
