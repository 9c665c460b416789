"""Ground-truth fidelity benchmark: every smoothing method against the true surfaces.

Builds synthetic lumbar phantoms (:mod:`spineflow.testing.phantom`) at about 1 x 1 x 3.3 mm
(PIR) and at 1.5 mm isotropic (RAS) (``--cases sweep``: other spacings, thick axes,
orientations, spine regions and curvatures, :data:`SWEEP`), meshes them with
:func:`spineflow.meshing.surfaces.structure_surfaces`, runs each method of :data:`METHODS`
and scores every vertebra with :func:`spineflow.testing.fidelity.score_surface` (symmetric
point-to-surface distance on the endplate region, on sharp rims and ridges and
overall, plus the volume change against the truth). Writes one CSV row per case,
method and vertebra and prints a markdown table of the means over the vertebrae.

Run on demand (not part of the tests), from the repository root::

    .venv/bin/python benchmarks/fidelity.py [--out benchmarks/results/fidelity.csv]

Adding a method is one entry in :data:`METHODS`: a function
``(raw meshes, label map) -> {name: smoothed vertebra mesh}``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from spineflow.testing.fidelity import centred_index, score_surface
from spineflow.io.labels import LabelMap, parse_structure_name, structure_name
from spineflow.io.ply import SurfaceMesh
from spineflow.testing.phantom import make_spine_phantom
from spineflow.geometry.topology import vertex_adjacency
from spineflow.smoothing.kernels import hc_laplace_smooth, taubin_smooth, uniform_laplacian
from spineflow.meshing.surfaces import structure_surfaces

Meshes = dict[str, SurfaceMesh]

CASES = {
    "1x1x3.3mm PIR": {"spacing_mm": (1.0, 1.0, 3.3), "orientation": "PIR", "seed": 1},
    "1.5mm iso RAS": {"spacing_mm": (1.5, 1.5, 1.5), "orientation": "RAS", "seed": 2},
    # The sweep (``--cases sweep``): spacings, thick axes, orientations, seeds and spine
    # regions and curvatures the two cases above do not have. "levels" overrides --levels;
    # the other keys go to make_spine_phantom.
    "0.8x0.8x4mm ASL": {"spacing_mm": (0.8, 0.8, 4.0), "orientation": "ASL", "seed": 3},
    "0.5x0.5x3mm LPS": {"spacing_mm": (0.5, 0.5, 3.0), "orientation": "LPS", "seed": 4},
    "0.7x0.7x3mm RAS axial": {"spacing_mm": (0.7, 0.7, 3.0), "orientation": "RAS", "seed": 5},
    "1x3x1mm LAI coronal": {"spacing_mm": (1.0, 3.0, 1.0), "orientation": "LAI", "seed": 6},
    "1.2mm iso LIP": {"spacing_mm": (1.2, 1.2, 1.2), "orientation": "LIP", "seed": 7},
    "1x1x3.3mm PIR thoracic": {
        "spacing_mm": (1.0, 1.0, 3.3),
        "orientation": "PIR",
        "seed": 8,
        "levels": (14, 15, 16, 17, 18),
    },
    "1x1x3.3mm PIR bent": {
        "spacing_mm": (1.0, 1.0, 3.3),
        "orientation": "PIR",
        "seed": 10,
        "lordosis_deg": 7.0,
        "coronal_tilt_deg": 15.0,
    },
    "0.7x0.7x3mm RAS axial bent": {
        "spacing_mm": (0.7, 0.7, 3.0),
        "orientation": "RAS",
        "seed": 11,
        "lordosis_deg": 7.0,
        "coronal_tilt_deg": 15.0,
    },
    "0.8mm iso RPS cervical": {
        "spacing_mm": (0.8, 0.8, 0.8),
        "orientation": "RPS",
        "seed": 9,
        "levels": (3, 4, 5, 6, 7),
    },
}
SWEEP = tuple(list(CASES)[2:])

METRICS = (
    "endplate_mean",
    "endplate_p95",
    "rim_mean",
    "rim_p95",
    "overall_mean",
    "overall_p95",
    "volume_change_pct",
    "signed_mean",
)
QUALITY = ("min_angle_deg", "angle_p1_deg", "below_10_deg_pct")


def triangle_angles(mesh: SurfaceMesh) -> dict[str, float]:
    """Smallest triangle angle (deg), 1st percentile of the per-triangle smallest angle
    (deg) and the share of triangles whose smallest angle is below 10 deg (%)."""
    from spineflow.smoothing.relaxation import smallest_angles

    angles = smallest_angles(mesh.vertices, mesh.faces)
    return {
        "min_angle_deg": float(angles.min()),
        "angle_p1_deg": float(np.percentile(angles, 1)),
        "below_10_deg_pct": float(100.0 * np.mean(angles < 10.0)),
    }


def _vertebrae(raw: Meshes) -> list[str]:
    return [name for name in raw if parse_structure_name(name)[0] == "vertebra"]


def raw_method(raw: Meshes, label_map: LabelMap) -> Meshes:
    """Marching cubes as :func:`spineflow.meshing.surfaces.structure_surfaces` returns it."""
    return {name: raw[name] for name in _vertebrae(raw)}


def hc_laplace10(raw: Meshes, label_map: LabelMap) -> Meshes:
    """The paper's conventional baseline: HC Laplace x10 (pymeshlab)."""
    return {
        name: raw[name].with_vertices(hc_laplace_smooth(raw[name].vertices, raw[name].faces, 10))
        for name in _vertebrae(raw)
    }


def taubin(raw: Meshes, label_map: LabelMap) -> Meshes:
    """Uniform Taubin lambda 0.5, mu -0.53, 30 iterations on the whole mesh."""
    out = {}
    for name in _vertebrae(raw):
        mesh = raw[name]
        average = uniform_laplacian(vertex_adjacency(mesh.faces, len(mesh.vertices)))
        out[name] = mesh.with_vertices(taubin_smooth(mesh.vertices, average, 0.5, -0.53, 30))
    return out


# ------------------------------------------------------------------- VTK references


def _vtk_image(array: np.ndarray, origin=(0.0, 0.0, 0.0)):
    import vtk
    from vtkmodules.util.numpy_support import numpy_to_vtk

    image = vtk.vtkImageData()
    image.SetDimensions(*array.shape)
    image.SetOrigin(*origin)
    image.SetSpacing(1.0, 1.0, 1.0)
    scalars = numpy_to_vtk(np.ascontiguousarray(array.ravel(order="F")), deep=True)
    scalars.SetName("labels")
    image.GetPointData().SetScalars(scalars)
    return image


def _polydata_triangles(polydata) -> tuple[np.ndarray, np.ndarray]:
    from vtkmodules.util.numpy_support import vtk_to_numpy

    points = vtk_to_numpy(polydata.GetPoints().GetData()).astype(np.float64)
    polys = polydata.GetPolys()
    offsets = vtk_to_numpy(polys.GetOffsetsArray())
    if len(offsets) > 1 and np.any(np.diff(offsets) != 3):
        raise RuntimeError("VTK output has non-triangle polygons")
    faces = vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64).reshape(-1, 3)
    return points, faces


def _to_world(index_points: np.ndarray, faces: np.ndarray, affine: np.ndarray) -> SurfaceMesh:
    """Index-space VTK output -> closed outward world-mm mesh (unused points dropped)."""
    used, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    vertices = index_points[used] @ affine[:3, :3].T + affine[:3, 3]
    mesh = SurfaceMesh(vertices, faces)
    v = mesh.vertices[mesh.faces]
    if np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() < 0:
        mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1])
    return mesh


def surfacenets(raw: Meshes, label_map: LabelMap) -> Meshes:
    """VTK ``vtkSurfaceNets3D`` on the whole label map with its built-in constrained
    smoothing (VTK defaults), triangles, in voxel index space, then the full affine."""
    import vtk
    from vtkmodules.util.numpy_support import vtk_to_numpy

    labels = label_map.labels
    present = [int(x) for x in np.unique(labels) if x != 0]
    nets = vtk.vtkSurfaceNets3D()
    nets.SetInputData(_vtk_image(labels.astype(np.int32)))
    for index, label in enumerate(present):
        nets.SetLabel(index, float(label))
    nets.SetOutputMeshTypeToTriangles()
    nets.SmoothingOn()
    nets.Update()
    output = nets.GetOutput()
    points, faces = _polydata_triangles(output)
    boundary = vtk_to_numpy(output.GetCellData().GetArray("BoundaryLabels")).astype(np.int64)
    out = {}
    for name in _vertebrae(raw):
        label = parse_structure_name(name)[1]
        first, second = boundary[:, 0] == label, boundary[:, 1] == label
        # a cell faces away from its first label; flip the cells this label owns second
        chosen = np.concatenate([faces[first], faces[second][:, ::-1]])
        out[name] = _to_world(points, chosen, label_map.affine)
    return out


def slicer(raw: Meshes, label_map: LabelMap, smoothing_factor: float = 0.5) -> Meshes:
    """3D Slicer's closed-surface export: ``vtkFlyingEdges3D`` of each label's binary
    mask in voxel index space, ``vtkWindowedSincPolyDataFilter`` (20 iterations,
    pass band 10^(-4 x smoothing factor) = 0.01 for Slicer's default factor 0.5,
    NormalizeCoordinates on, boundary and feature-edge smoothing off, non-manifold
    smoothing on), then the image-to-world matrix."""
    import vtk
    from scipy import ndimage

    labels = label_map.labels
    regions = ndimage.find_objects(labels.astype(np.int32))
    out = {}
    for name in _vertebrae(raw):
        label = parse_structure_name(name)[1]
        region = regions[label - 1]
        start = np.array([max(s.start - 2, 0) for s in region])
        stop = np.array([min(s.stop + 2, n) for s, n in zip(region, labels.shape)])
        crop = (labels[tuple(slice(a, b) for a, b in zip(start, stop))] == label).astype(np.uint8)
        mask = np.pad(crop, 1)
        edges = vtk.vtkFlyingEdges3D()
        edges.SetInputData(_vtk_image(mask, origin=tuple(float(x) for x in start - 1)))
        edges.SetValue(0, 0.5)
        edges.ComputeNormalsOff()
        edges.ComputeGradientsOff()
        edges.ComputeScalarsOff()
        smoother = vtk.vtkWindowedSincPolyDataFilter()
        smoother.SetInputConnection(edges.GetOutputPort())
        smoother.SetNumberOfIterations(20)
        smoother.SetPassBand(10.0 ** (-4.0 * smoothing_factor))
        smoother.BoundarySmoothingOff()
        smoother.FeatureEdgeSmoothingOff()
        smoother.NonManifoldSmoothingOn()
        smoother.NormalizeCoordinatesOn()
        smoother.Update()
        points, faces = _polydata_triangles(smoother.GetOutput())
        out[name] = _to_world(points, faces, label_map.affine)
    return out


# ------------------------------------------------------------------ spineflow presets


def _preset(preset: str, overrides: dict | None = None) -> Callable[[Meshes, LabelMap], Meshes]:
    def run(raw: Meshes, label_map: LabelMap) -> Meshes:
        from spineflow.config import default_config
        from spineflow.io.labels import vertebra_above
        from spineflow.smoothing.params import resolve_vertebra_params
        from spineflow.smoothing.vertebra import smooth_vertebra

        config = default_config()
        config["smoothing"]["presets"][preset].update(overrides or {})
        out = {}
        for name in _vertebrae(raw):
            label = parse_structure_name(name)[1]
            above = vertebra_above(label)
            discs = [
                raw[structure_name(100 + x)]
                for x in (above, label)
                if x is not None and structure_name(100 + x) in raw
            ]
            params = resolve_vertebra_params(config, label, preset)
            out[name], _ = smooth_vertebra(raw[name], label, discs, params, label_map.affine)
        return out

    run.__doc__ = f"spineflow.smoothing.vertebra.smooth_vertebra with the {preset!r} preset" + (
        f" and {overrides}." if overrides else "."
    )
    return run


def _fe(overrides: dict | None = None) -> Callable[[Meshes, LabelMap], Meshes]:
    def run(raw: Meshes, label_map: LabelMap) -> Meshes:
        import tempfile

        from spineflow.fe.check import boundary_faces
        from spineflow.fe.stage import build_model
        from spineflow.pipeline import _smooth_structures, read_meshes

        with tempfile.TemporaryDirectory() as folder:
            out = [Path(folder) / name for name in ("smoothed", "conventional", "interfaces")]
            for path in out:
                path.mkdir()
            _smooth_structures(raw, label_map.affine, {}, {"structures": {}}, *out)
            mesh, _, _ = build_model(read_meshes(out[0]), {**FE_OVERRIDES, **(overrides or {})})
        result = {}
        for label, name in mesh.names.items():
            if name not in raw or label >= 100:
                continue
            faces, _ = boundary_faces(mesh, label)
            used, local = np.unique(faces, return_inverse=True)
            result[name] = SurfaceMesh(mesh.nodes[used], local.reshape(-1, 3))
        return result

    run.__doc__ = (
        "The FE model's vertebra surfaces: ``default`` vertebra and disc smoothing, then "
        "spineflow.fe.stage.build_model (remeshing to fe.element_size_mm, TetGen per "
        f"structure) with fe overrides {overrides or {}}; each vertebra scored on the "
        "boundary triangles of its own tetrahedra."
    )
    return run


FE_OVERRIDES: dict = {}  # --fe-element-size / --fe-hausdorff set these for every fe method


METHODS: dict[str, Callable[[Meshes, LabelMap], Meshes]] = {
    "raw": raw_method,
    "hc_laplace10": hc_laplace10,
    "taubin": taubin,
    "surfacenets": surfacenets,
    "slicer": slicer,
    "paper": _preset("paper"),
    "default_no_relax": _preset("default", {"relax_iterations": 0}),
    "default_patch_mm": _preset("default", {"patch_data_units": "mm"}),
    "default": _preset("default"),
    "fe": _fe(),
    "fe_smoothed_triangles": _fe({"element_size_mm": None}),
}


# --------------------------------------------------------------------------- running


def run_case(
    case: str, spec: dict, methods: dict, rows: list[dict], levels, osteophyte_mm: float = 0.0
) -> None:
    started = time.perf_counter()
    spec = dict(spec)
    levels = spec.pop("levels", levels)
    phantom = make_spine_phantom(levels=levels, osteophyte_mm=osteophyte_mm, **spec)
    case_name = case
    case = f"{case} s{spec['seed']}"
    label_map = phantom.label_map()
    raw, _ = structure_surfaces(label_map)
    names = _vertebrae(raw)
    truth = {name: phantom.truth_mesh(name) for name in names}
    indexes = {name: centred_index(mesh) for name, mesh in truth.items()}
    print(f"[{case}] phantom, raw meshes and truth: {time.perf_counter() - started:.1f} s", file=sys.stderr)
    for method, function in methods.items():
        started = time.perf_counter()
        try:
            meshes = function(raw, label_map)
        except Exception as error:  # a method that cannot run is reported, not fatal
            print(f"[{case}] {method}: skipped ({type(error).__name__}: {error})", file=sys.stderr)
            continue
        seconds = time.perf_counter() - started
        for name in names:
            scores = score_surface(meshes[name], truth[name], truth_index=indexes[name])
            rows.append(
                {
                    "case": case_name,
                    "seed": spec["seed"],
                    "method": method,
                    "structure": name,
                    "vertices": len(meshes[name].vertices),
                    "seconds": seconds,
                    **{key: scores.get(key, float("nan")) for key in METRICS},
                    **triangle_angles(meshes[name]),
                }
            )
        print(f"[{case}] {method}: {seconds:.2f} s", file=sys.stderr)


def markdown_table(rows: list[dict]) -> str:
    """Means over the vertebrae (of every seed) of each case and method, one row each; for
    triangle quality the worst vertebra's smallest angle and 1st percentile, and the mean
    share of triangles below 10 degrees."""
    header = [
        "case",
        "method",
        "endplate mean",
        "endplate p95",
        "rim mean",
        "rim p95",
        "overall mean",
        "overall p95",
        "volume %",
        "min angle",
        "p1 angle",
        "% < 10 deg",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    keys = (
        "endplate_mean",
        "endplate_p95",
        "rim_mean",
        "rim_p95",
        "overall_mean",
        "overall_p95",
        "volume_change_pct",
    )
    seen = []
    for row in rows:
        if (row["case"], row["method"]) not in seen:
            seen.append((row["case"], row["method"]))
    for case, method in seen:
        group = [r for r in rows if r["case"] == case and r["method"] == method]
        means = [np.nanmean([r[key] for r in group]) for key in keys]
        cells = [f"{m:.3f}" for m in means[:-1]] + [f"{means[-1]:+.2f}"]
        cells += [
            f"{min(r['min_angle_deg'] for r in group):.1f}",
            f"{min(r['angle_p1_deg'] for r in group):.1f}",
            f"{np.mean([r['below_10_deg_pct'] for r in group]):.2f}",
        ]
        lines.append(f"| {case} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/fidelity.csv"))
    parser.add_argument(
        "--methods", default=",".join(METHODS), help="comma-separated subset of: " + ", ".join(METHODS)
    )
    parser.add_argument(
        "--cases",
        default=",".join(list(CASES)[:2]),
        help="comma-separated subset of: "
        + ", ".join(CASES)
        + "; 'sweep' stands for the last "
        + str(len(SWEEP)),
    )
    parser.add_argument("--levels", default="20,21,22,23,24", help="vertebra labels of the phantom")
    parser.add_argument(
        "--osteophyte-mm",
        type=float,
        default=0.0,
        help="give every endplate rim a sharp osteophyte this long (0: none)",
    )
    parser.add_argument(
        "--seeds", type=int, default=1, help="phantoms per case (seeds: the case's seed, +10, +20, ...)"
    )
    parser.add_argument(
        "--fe-element-size",
        type=float,
        default=None,
        help="fe.element_size_mm of the fe method (default: config.yaml's)",
    )
    parser.add_argument(
        "--fe-hausdorff",
        type=float,
        default=None,
        help="fe.remesh.hausdorff_fraction of the fe method (default: config.yaml's)",
    )
    args = parser.parse_args(argv)
    if args.fe_element_size is not None:
        FE_OVERRIDES["element_size_mm"] = args.fe_element_size
    if args.fe_hausdorff is not None:
        FE_OVERRIDES["remesh"] = {"hausdorff_fraction": args.fe_hausdorff}
    methods = {name: METHODS[name] for name in args.methods.split(",")}
    levels = tuple(int(x) for x in args.levels.split(","))
    rows: list[dict] = []
    cases = [name for case in args.cases.split(",") for name in (SWEEP if case == "sweep" else (case,))]
    for case in cases:
        for extra in range(args.seeds):
            spec = dict(CASES[case], seed=CASES[case]["seed"] + 10 * extra)
            run_case(case, spec, methods, rows, levels, args.osteophyte_mm)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(markdown_table(rows))
    print(f"\n{len(rows)} rows written to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
