"""The per-subject FE stage: smoothed surfaces -> ``results/{subject}/fe/``.

The surfaces are remeshed to ``fe.element_size_mm`` (:mod:`spineflow.fe.remesh`) and
tetrahedralised; with ``fe.models`` ``stack`` it writes ``mesh.inp``, ``model.inp`` and
``mesh.vtu``, with ``segments`` one ``segment-<upper>-<lower>/`` folder (``mesh.inp``,
``model.inp``) per motion segment; always ``quality.csv`` (one FE QC row per structure),
``interfaces.json`` (the conformity check's per-pair numbers) and ``manifest.json``, all
into one folder renamed into place when complete. A subject whose
model fails the conformity check gets ``status: failed`` with the check's one-line reason
and no model files.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from pathlib import Path

import numpy as np

from ..stage import MANIFEST, atomic_folder, read_manifest, recorded_failure, write_json

log = logging.getLogger("spineflow")

QUALITY_COLUMNS = (
    "subject",
    "structure",
    "fe_element_type",
    "fe_tets",
    "fe_nodes",
    "fe_edge_mean_mm",
    "fe_edge_max_mm",
    "fe_min_dihedral_deg",
    "fe_pct_below_10deg",
    "fe_pct_below_5deg",
    "fe_inverted",
    "fe_volume_mm3",
    "fe_shared_fraction",
    "fe_files_mb",
)


def fe_settings(config: dict | None) -> dict:
    """``config`` (the ``fe`` section, possibly partial) over the ``fe`` defaults of
    ``config/config.yaml``, the only home of defaults."""
    from ..config import deep_merge, default_config

    return deep_merge(default_config()["fe"], config or {})


def raw_vertebra_fallback(surfaces: dict, raw: dict, name: str) -> dict:
    """``surfaces`` with vertebra ``name`` back at its raw (marching-cubes) positions and
    every disc vertex that was at one of its smoothed vertices moved with it, so the
    shared nodes stay bit-identical. Smoothing keeps the vertebra's vertex order."""
    smoothed, original = surfaces[name], raw[name]
    if smoothed.vertices.shape != original.vertices.shape:
        raise ValueError(f"{name}: raw and smoothed meshes differ in vertex count")
    moved = {tuple(p): q for p, q in zip(smoothed.vertices.tolist(), original.vertices.tolist())}
    result = dict(surfaces)
    result[name] = smoothed.with_vertices(original.vertices)
    for other, mesh in surfaces.items():
        if not other.startswith("disc-"):
            continue
        vertices = mesh.vertices.copy()
        hits = [i for i, p in enumerate(vertices.tolist()) if tuple(p) in moved]
        if hits:
            vertices[hits] = [moved[tuple(vertices[i])] for i in hits]
            result[other] = mesh.with_vertices(vertices)
    return result


def build_model(surfaces: dict, config: dict | None = None, subject: str = "", raw: dict | None = None):
    """Surfaces ``{name: SurfaceMesh}`` -> (checked :class:`TetMesh`, assembly, check report).

    With ``element_size_mm`` set, the assembled surfaces are first remeshed to that size
    (:func:`spineflow.fe.remesh.remesh_assembly`; its record in
    ``assembly.records["remesh"]``); null keeps the smoothed triangles.

    When TetGen rejects a structure's remeshed surface (it checks self-intersection more
    strictly than the remesher's own crossing test), the surfaces are remeshed again with
    that structure keeping all its smoothed triangles (``assembly.records["kept_for_tetgen"]``).
    When TetGen rejects a vertebra's smoothed triangles too (or there is no remeshing) and
    ``raw`` (the raw meshes) is given, that vertebra is meshed from its raw surface
    (:func:`raw_vertebra_fallback`; remeshed, and then kept as it is if TetGen rejects that
    too), recorded in ``assembly.records["raw_fallback"]``.

    Raises :class:`~spineflow.fe.assembly.AssemblyError` (a
    :class:`~spineflow.fe.tetra.TetGenRejected` when no step above is left) or
    :class:`~spineflow.fe.check.InterfaceError` (names the structure or pair).
    """
    from .assembly import assemble
    from .check import check_conforming
    from .remesh import RemeshSettings, remesh_assembly
    from .tetra import TetGenRejected, tetrahedralise

    settings = fe_settings(config)
    remesh = RemeshSettings.from_config(settings) if settings["element_size_mm"] else None
    surfaces = dict(surfaces)
    fallbacks: list[str] = []
    kept: list[str] = []  # structures whose input triangles TetGen gets, not remeshed ones
    while True:
        assembly = assemble(surfaces)
        if remesh is not None:
            assembly, record = remesh_assembly(assembly, remesh, kept)
            assembly.records["remesh"] = record
        try:
            mesh = tetrahedralise(
                assembly,
                settings["tetgen_switches"],
                order=2 if settings["element"] == "C3D10" else 1,
                peel_below_deg=settings["peel_slivers_below_deg"] or None,
                optimise=settings["optimise_tets"],
            )
            break
        except TetGenRejected as error:
            name = error.name
            if remesh is not None and name not in kept and name in assembly.structures:
                log.warning("subject %s: %s; remeshing again with its input triangles kept", subject, error)
                kept.append(name)
            elif raw is not None and name not in fallbacks and name in raw and name.startswith("vertebra-"):
                log.warning("subject %s: %s; meshing its raw surface instead", subject, error)
                surfaces = raw_vertebra_fallback(surfaces, raw, name)
                fallbacks.append(name)
                if name in kept:
                    kept.remove(name)
            else:
                raise
    assembly.records["raw_fallback"] = fallbacks
    assembly.records["kept_for_tetgen"] = kept
    report = check_conforming(mesh, settings["check_tolerance_mm"], subject, settings["min_shared_fraction"])
    return mesh, assembly, report


def write_quality_csv(path: Path, rows: list[dict]) -> None:
    from ..io import atomic

    with atomic.atomic_file(path) as temporary:
        with open(temporary, "w", newline="") as stream:
            writer = csv.DictWriter(stream, fieldnames=QUALITY_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)


def read_quality_csv(path: str | os.PathLike) -> list[dict]:
    """Rows of a ``quality.csv`` (numbers parsed), [] when the file is missing."""
    path = Path(path)
    if not path.is_file():
        return []
    with open(path, newline="") as stream:
        rows = list(csv.DictReader(stream))
    for row in rows:
        for key, value in row.items():
            if key not in ("subject", "structure", "fe_element_type") and value not in ("", None):
                row[key] = float(value)
    return rows


def write_model(folder: Path, mesh, settings: dict, subject: str, vtu: bool = False) -> dict:
    """``mesh.inp`` and ``model.inp`` (and ``mesh.vtu``) of one model into ``folder``
    (created); returns its record: load case, tets, nodes, file sizes (MB)."""
    from .writers import load_case, write_mesh_inp, write_model_inp, write_vtu

    folder.mkdir(parents=True, exist_ok=True)
    write_mesh_inp(folder / "mesh.inp", mesh, subject)
    record: dict = {
        "tets": int(len(mesh.elements)),
        "nodes": int(len(mesh.nodes)),
        "structures": [mesh.names[label] for label in sorted(mesh.names)],
    }
    try:
        case = load_case(mesh, settings["load_n"])
    except ValueError as error:
        record["load_case"] = f"no model.inp: {error}"
    else:
        write_model_inp(folder / "model.inp", mesh, case, settings["materials"], subject)
        record.update(
            fixed=mesh.names[case.fixed],
            loaded=mesh.names[case.loaded],
            axis=case.axis,
            load_n=case.force_n,
            held=case.held,
        )
    if vtu:
        write_vtu(folder / "mesh.vtu", mesh)
    sizes = {
        path.name: path.stat().st_size for path in sorted(folder.iterdir()) if path.suffix in (".inp", ".vtu")
    }
    record["files_mb"] = round(sum(sizes.values()) / 1e6, 3)
    record["file_bytes"] = sizes
    return record


def fe_subject(
    subject: str, smoothed_folder: str | os.PathLike, fe_folder: str | os.PathLike, config: dict | None = None
) -> dict:
    """Build, check and write one subject's FE model (see the module docstring)."""
    from ..pipeline import read_meshes
    from ..io.labels import SubjectInputError
    from .assembly import AssemblyError
    from .check import InterfaceError
    from .quality import quality_rows

    settings = fe_settings(config)
    upstream = read_manifest(smoothed_folder)
    manifest: dict = {
        "subject": subject,
        "stage": "fe",
        "status": "ok",
        "element": settings["element"],
        "tetgen_switches": settings["tetgen_switches"],
    }
    with atomic_folder(fe_folder) as folder:
        if upstream.get("status") != "ok":
            manifest["status"] = "skipped"
            manifest["error"] = upstream.get("error", "an earlier stage failed")
        else:
            with recorded_failure(manifest, subject, "fe"):
                started = time.perf_counter()
                surfaces = read_meshes(smoothed_folder)
                raw_folder = Path(smoothed_folder).parent / "raw"
                raw = read_meshes(raw_folder) if raw_folder.is_dir() else None
                try:
                    mesh, assembly, report = build_model(surfaces, settings, subject, raw)
                except (AssemblyError, InterfaceError) as error:
                    message = str(error).removeprefix(f"subject {subject}: ")
                    raise SubjectInputError(subject, smoothed_folder, message) from None
                rows = quality_rows(mesh, subject)
                shared = {}
                for pair in report["pairs"].values():
                    for label in (pair["disc"], pair["vertebra"]):
                        shared.setdefault(label, []).append(pair["shared_fraction"])
                for row in rows:
                    label = next((k for k, v in mesh.names.items() if v == row["structure"]), None)
                    fractions = (
                        shared.get(label)
                        if label is not None
                        else [p["shared_fraction"] for p in report["pairs"].values()]
                    )
                    row["fe_shared_fraction"] = min(fractions) if fractions else ""
                models = {}
                if "stack" in settings["models"]:
                    models["stack"] = write_model(folder, mesh, settings, subject, vtu=True)
                if "segments" in settings["models"]:
                    from .segments import segment_meshes

                    for name, segment in segment_meshes(mesh).items():
                        models[name] = write_model(folder / name, segment, settings, f"{subject} {name}")
                files_mb = round(sum(m["files_mb"] for m in models.values()), 3)
                for row in rows:
                    row["fe_files_mb"] = files_mb
                manifest["model"] = models.pop("stack", "not written (fe.models)")
                manifest["segments"] = models
                write_quality_csv(folder / "quality.csv", rows)
                write_json(folder / "interfaces.json", report)
                manifest.update(
                    nodes=len(mesh.nodes),
                    elements=len(mesh.elements),
                    assembly=assembly.records,
                    raw_fallback=assembly.records.get("raw_fallback", []),
                    kept_for_tetgen=assembly.records.get("kept_for_tetgen", []),
                    vertebra_contacts=[
                        {"vertebrae": list(k), "coincident_nodes": n, "note": "distinct nodes, not bonded"}
                        for k, n in assembly.vertebra_contacts.items()
                    ],
                    seconds=round(time.perf_counter() - started, 3),
                )
                log.info(
                    "subject %s: FE mesh %d nodes, %d elements", subject, len(mesh.nodes), len(mesh.elements)
                )
        write_json(folder / MANIFEST, manifest)
    return manifest


def axial_stiffness_estimate(mesh, case, disc_modulus_mpa: float) -> dict:
    """Closed-form axial stiffness (N/mm) of the stack as discs in series, k = 1 / sum(h/EA).

    Per disc: ``h`` the distance between the centroids of its two shared interfaces (mm),
    ``A = V / h`` with ``V`` its tet volume (mm^3). Bone compliance is neglected. This is
    the uniaxial-stress value; a disc bonded to stiff endplates cannot bulge freely, so
    the true stiffness lies between it and the confined (uniaxial-strain) value
    ``(1 - nu) / ((1 + nu)(1 - 2 nu))`` times larger.
    """
    from .tetra import signed_volumes
    from .writers import interface_faces

    compliance, discs = 0.0, {}
    for label in sorted(x for x in mesh.names if x >= 100):
        vertebrae = [v for d, v in mesh.pairs if d == label]
        if len(vertebrae) != 2:
            continue
        centres = [mesh.nodes[np.unique(interface_faces(mesh, label, v)[0])].mean(0) for v in vertebrae]
        height = float(np.linalg.norm(centres[0] - centres[1]))
        volume = float(signed_volumes(mesh.nodes, mesh.elements[mesh.labels == label]).sum())
        area = volume / height
        discs[label] = {
            "height_mm": height,
            "area_mm2": area,
            "stiffness_n_per_mm": disc_modulus_mpa * area / height,
        }
        compliance += height / (disc_modulus_mpa * area)
    return {"discs": discs, "stiffness_n_per_mm": 1.0 / compliance if compliance else None}
