"""Writers: Abaqus/CalculiX ``mesh.inp`` and ``model.inp``, and ``mesh.vtu`` (meshio).

``mesh.inp`` holds only ``*NODE``, ``*ELEMENT`` (element sets ``VERTEBRA_<L>`` /
``DISC_<D>``), node sets ``IFACE_<disc>_<vertebra>`` (the shared interface nodes) and one
element-face ``*SURFACE`` per endplate, ``ENDPLATE_<vertebra>_<disc>`` (the vertebra's
faces on that contact), so a user's own deck can ``*INCLUDE`` it. ``model.inp`` is a
ready-to-run linear static deck: materials, sections, the most caudal structure of the
bonded chain fixed, a compressive force on the most cranial vertebra along the stack axis.
Every file is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import atomic
from .check import boundary_faces
from .tetra import TetMesh, _face_key

# CalculiX reads at most 20 characters per number: 13 significant digits (1e-13 relative)
# fit any float64 with its exponent.

# tet face k (opposite corner k, see check._TET_FACES) -> Abaqus face label S1..S4
_ABAQUS_FACE = np.array([3, 4, 2, 1])


def set_name(label: int) -> str:
    """``VERTEBRA_<L>`` or ``DISC_<D>``."""
    return f"DISC_{label}" if label >= 100 else f"VERTEBRA_{label}"


def _write_text(path: Path, text: str) -> None:
    atomic.write_text(path, text, encoding="ascii")


def _lines(template: str, rows: np.ndarray) -> str:
    """``template`` (one line's %-format) applied to each row of ``rows`` (k, c): one
    %-format call for the whole block (``%d`` of a float64 holding an integer prints it
    as an integer)."""
    rows = np.asarray(rows)
    return (template * len(rows)) % tuple(rows.ravel().tolist())


def _rows(values: np.ndarray, per_line: int = 16) -> str:
    """Integers ``values``, ``per_line`` to a line, comma separated (a set's data lines)."""
    values = np.asarray(values, dtype=np.int64).ravel()
    full = len(values) // per_line * per_line
    text = _lines(", ".join(["%d"] * per_line) + "\n", values[:full].reshape(-1, per_line))
    if full < len(values):
        text += ", ".join(["%d"] * (len(values) - full)) % tuple(values[full:].tolist()) + "\n"
    return text


def interface_faces(
    mesh: TetMesh, disc: int, vertebra: int, boundaries: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Shared triangles of a pair: (node ids (k, 3), vertebra (element, face 0..3) (k, 2)).
    ``boundaries``: :func:`~spineflow.fe.check.boundary_faces` by label, where already known."""
    boundaries = boundaries or {}
    fd, _ = boundaries.get(disc) or boundary_faces(mesh, disc)
    fv, owner_v = boundaries.get(vertebra) or boundary_faces(mesh, vertebra)
    shared = np.isin(_face_key(fv), _face_key(fd))
    return fv[shared], owner_v[shared]


def element_order(mesh: TetMesh) -> np.ndarray:
    """Element indices grouped by structure (vertebrae, then discs, by label): the order in
    which they are numbered 1..E in ``mesh.inp``."""
    return np.argsort(mesh.labels, kind="stable")


def mesh_inp_text(mesh: TetMesh, subject: str = "") -> str:
    """The text of ``mesh.inp`` (1-based node and element ids)."""
    out = io.StringIO()
    out.write(
        f"** spineflow FE mesh, subject {subject}: {len(mesh.nodes)} nodes, "
        f"{len(mesh.elements)} {mesh.element_type} elements, world mm\n"
    )
    out.write("*NODE\n")
    ids = np.arange(1, len(mesh.nodes) + 1, dtype=np.float64)
    out.write(_lines("%d, %.13g, %.13g, %.13g\n", np.column_stack([ids, mesh.nodes])))
    order = element_order(mesh)
    number = np.empty(len(order), dtype=np.int64)
    number[order] = np.arange(1, len(order) + 1)
    for label in np.unique(mesh.labels).tolist():
        index = order[mesh.labels[order] == label]
        out.write(f"*ELEMENT, TYPE={mesh.element_type}, ELSET={set_name(label)}\n")
        block = np.column_stack([number[index], mesh.elements[index] + 1])
        out.write(_lines(", ".join(["%d"] * block.shape[1]) + "\n", block))
    boundaries = {label: boundary_faces(mesh, label) for label in {x for pair in mesh.pairs for x in pair}}
    for disc, vertebra in sorted(mesh.pairs):
        faces, owner = interface_faces(mesh, disc, vertebra, boundaries)
        out.write(f"*NSET, NSET=IFACE_{disc}_{vertebra}\n")
        out.write(_rows(np.unique(faces) + 1))
        out.write(f"*SURFACE, NAME=ENDPLATE_{vertebra}_{disc}, TYPE=ELEMENT\n")
        out.write(_lines("%d, S%d\n", np.column_stack([number[owner[:, 0]], _ABAQUS_FACE[owner[:, 1]]])))
    return out.getvalue()


def write_mesh_inp(path: str | os.PathLike, mesh: TetMesh, subject: str = "") -> None:
    """Write ``mesh.inp`` (see the module docstring)."""
    _write_text(Path(path), mesh_inp_text(mesh, subject))


@dataclass
class LoadCase:
    """The axial compression of :func:`model_inp_text`.

    Attributes
    ----------
    axis : (3,) unit vector from the fixed (caudal) to the loaded (cranial) vertebra.
    fixed, loaded : structure labels of the fixed and the loaded vertebra.
    force_n : total compressive force (N) applied along ``-axis``.
    fixed_nodes, loaded_nodes : sorted 0-based node ids (all nodes of those vertebrae in
        the main connected piece; every node of any other piece is fixed too).
    held : names of what is held fixed outside the load path (pieces not connected to it).
    """

    axis: np.ndarray
    fixed: int
    loaded: int
    force_n: float
    fixed_nodes: np.ndarray
    loaded_nodes: np.ndarray
    held: list[str]


def craniocaudal_key(label: int) -> float:
    from ..io.labels import CRANIOCAUDAL_ORDER

    vertebra = label - 100 if label >= 100 else label
    return CRANIOCAUDAL_ORDER.index(vertebra) + (0.5 if label >= 100 else 0.0)


def element_components(mesh: TetMesh) -> np.ndarray:
    """(E,) connected-piece id of each element (elements sharing a node are connected)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    count = len(mesh.elements)
    rows = np.repeat(np.arange(count), mesh.elements.shape[1])
    cols = count + mesh.elements.ravel()
    size = count + len(mesh.nodes)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(size, size))
    return connected_components(graph, directed=False)[1][:count]


def load_case(mesh: TetMesh, force_n: float) -> LoadCase:
    """Axial compression of the largest connected piece of the model: its most caudal
    vertebra fixed, ``force_n`` N on its most cranial vertebra towards the caudal one.
    Every node outside that piece (a fragment, a structure bonded to nothing) is fixed."""
    piece = element_components(mesh)
    main = np.bincount(piece).argmax()
    in_main = piece == main
    vertebrae = sorted((x for x in np.unique(mesh.labels[in_main]).tolist() if x < 100), key=craniocaudal_key)
    if len(vertebrae) < 2:
        raise ValueError("no two vertebrae bonded through a disc: no stack to compress")
    loaded, fixed = vertebrae[0], vertebrae[-1]
    nodes = {
        label: np.unique(mesh.elements[in_main & (mesh.labels == label), :4]) for label in (loaded, fixed)
    }
    axis = mesh.nodes[nodes[loaded]].mean(0) - mesh.nodes[nodes[fixed]].mean(0)
    axis /= np.linalg.norm(axis)
    loaded_nodes = np.unique(mesh.elements[in_main & (mesh.labels == loaded)])
    fixed_nodes = np.unique(mesh.elements[in_main & (mesh.labels == fixed)])
    held = sorted(mesh.names[x] for x in np.unique(mesh.labels[~in_main]).tolist())
    if held:
        outside = np.unique(mesh.elements[~in_main])
        fixed_nodes = np.union1d(fixed_nodes, outside)
        loaded_nodes = np.setdiff1d(loaded_nodes, outside)
    return LoadCase(axis, fixed, loaded, float(force_n), fixed_nodes, loaded_nodes, held)


def model_inp_text(
    mesh: TetMesh, case: LoadCase, materials: dict, subject: str = "", mesh_file: str = "mesh.inp"
) -> str:
    """A ready-to-run CalculiX/Abaqus deck including ``mesh_file``.

    ``materials``: ``{"bone": {"youngs_modulus_mpa", "poisson_ratio", "source"},
    "disc": {...}}`` (units N, mm, MPa). Output requests: total reaction force of set
    FIXED and displacements of set LOADED, in the .dat file.
    """
    out = io.StringIO()
    out.write(
        f"** spineflow FE model, subject {subject}: linear static axial compression\n"
        f"** units: mm, N, MPa. Stack axis (fixed -> loaded): "
        f"{case.axis[0]:.6f} {case.axis[1]:.6f} {case.axis[2]:.6f}\n"
        f"** fixed: {set_name(case.fixed)} (all nodes); loaded: {set_name(case.loaded)} "
        f"(total force {case.force_n:g} N along -axis, equal per node)\n"
    )
    if case.held:
        out.write("** pieces not connected to the load path, all nodes fixed: " + ", ".join(case.held) + "\n")
    out.write(f"*INCLUDE, INPUT={mesh_file}\n")
    for key, name in (("bone", "BONE"), ("disc", "DISC")):
        material = materials[key]
        out.write(f"** {name}: {material.get('source', '')}\n")
        out.write(
            f"*MATERIAL, NAME={name}\n*ELASTIC\n"
            f"{float(material['youngs_modulus_mpa'])!r}, "
            f"{float(material['poisson_ratio'])!r}\n"
        )
    for label in sorted(mesh.names):
        out.write(f"*SOLID SECTION, ELSET={set_name(label)}, MATERIAL={'DISC' if label >= 100 else 'BONE'}\n")
    fixed, loaded = case.fixed_nodes, case.loaded_nodes
    out.write("*NSET, NSET=FIXED\n" + _rows(fixed + 1))
    out.write("*NSET, NSET=LOADED\n" + _rows(loaded + 1))
    out.write("*BOUNDARY\nFIXED, 1, 3, 0.\n*STEP\n*STATIC\n*CLOAD\n")
    per_node = -case.axis * case.force_n / len(loaded)
    loads = np.column_stack(
        [np.repeat(loaded + 1, 3), np.tile([1, 2, 3], len(loaded)), np.tile(per_node, len(loaded))]
    )
    out.write(_lines("%d, %d, %.13g\n", loads))
    out.write("*NODE PRINT, NSET=FIXED, TOTALS=ONLY\nRF\n*NODE PRINT, NSET=LOADED\nU\n*END STEP\n")
    return out.getvalue()


def write_model_inp(
    path: str | os.PathLike,
    mesh: TetMesh,
    case: LoadCase,
    materials: dict,
    subject: str = "",
    mesh_file: str = "mesh.inp",
) -> None:
    _write_text(Path(path), model_inp_text(mesh, case, materials, subject, mesh_file))


def write_vtu(path: str | os.PathLike, mesh: TetMesh) -> None:
    """``mesh.vtu`` with cell data ``label`` (structure label), via meshio."""
    import meshio

    # VTK's quadratic tet has Abaqus' C3D10 node order (edges 01, 12, 20, 03, 13, 23)
    kind = "tetra" if mesh.elements.shape[1] == 4 else "tetra10"
    data = meshio.Mesh(
        mesh.nodes, [(kind, mesh.elements)], cell_data={"label": [mesh.labels.astype(np.int32)]}
    )
    with atomic.atomic_file(path, suffix=".vtu") as temporary:  # meshio picks its writer by suffix
        meshio.write(str(temporary), data, file_format="vtu")
