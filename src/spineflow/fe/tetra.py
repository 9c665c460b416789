"""Tetrahedralise each structure with TetGen, keeping its surface, into one subject mesh.

Each structure of an :class:`~spineflow.fe.assembly.Assembly` is meshed alone by TetGen
(``tetgen`` package, TetGen 1.6, AGPL-3.0) with ``Y``: its surface triangles and vertices
are kept exactly (the first ``n`` output nodes are the input vertices), so the structures
fit together on their shared contact triangles, and the per-structure meshes are joined
by their global node ids into one conforming mesh. Element regions are the structure
labels. Meshing structures one at a time avoids what makes TetGen reject a whole spine as
one piecewise-linear complex (touching vertebrae whose smoothed surfaces overlap, rim
triangles exposed on one side only), and vertebrae stay unbonded.

Nodes are float64 (N, 3) world mm; C3D4 elements int64 (E, 4) with
``((n2 - n1) x (n3 - n1)) . (n4 - n1) > 0``; C3D10 (E, 10) in Abaqus node order
(corners 1-4, then midside nodes of edges 1-2, 2-3, 3-1, 1-4, 2-4, 3-4).
"""

from __future__ import annotations

import contextlib
import tempfile
from dataclasses import dataclass, field

import numpy as np

from .assembly import Assembly, AssemblyError


class TetGenRejected(AssemblyError):
    """TetGen refused one structure's surface; ``name`` says which."""

    def __init__(self, name: str, message: str):
        self.name = name
        super().__init__(message)


DEFAULT_SWITCHES = "pq1.5/10YQ"


@dataclass
class TetMesh:
    """One subject's tetrahedral mesh.

    Attributes
    ----------
    nodes : (N, 3) float64 world mm.
    elements : (E, 4) int64 (C3D4) or (E, 10) int64 (C3D10), 0-based node ids.
    labels : (E,) int64 structure label of each element (vertebra L, disc D).
    names : label -> structure name.
    surfaces : structure name -> (m, 3) int64 boundary triangles of that structure in
        global node ids (outward), as given to TetGen.
    pairs : (disc, vertebra) labels of the bonded pairs.
    """

    nodes: np.ndarray
    elements: np.ndarray
    labels: np.ndarray
    names: dict[int, str]
    surfaces: dict[str, np.ndarray]
    pairs: list[tuple[int, int]] = field(default_factory=list)

    @property
    def element_type(self) -> str:
        return "C3D4" if self.elements.shape[1] == 4 else "C3D10"


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E,) signed volume (mm^3) of corner tets (E, >=4): positive for C3D4 order."""
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def tetrahedralise_structure(
    vertices: np.ndarray, faces: np.ndarray, name: str, switches: str = DEFAULT_SWITCHES
) -> tuple[np.ndarray, np.ndarray]:
    """TetGen one closed surface, keeping it (the switches must contain ``Y``).

    Returns (nodes (k, 3) float64 whose first len(vertices) rows are ``vertices`` exactly,
    tets (t, 4) int64 in C3D4 orientation). Raises :class:`AssemblyError` naming ``name``
    when TetGen fails or moves an input vertex.

    TetGen runs in a temporary working folder: on a surface that crosses itself it writes
    ``tetgen-tmpfile_skipped.node`` / ``.face`` into the working folder, which would otherwise
    be the user's (the workflow's) folder. The process's working folder changes meanwhile, so
    do not call this from several threads at once.
    """
    import tetgen

    if "Y" not in switches:
        raise ValueError(f"TetGen switches {switches!r} must contain Y (keep the surface)")
    try:
        generator = tetgen.TetGen(
            np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int32)
        )
        with tempfile.TemporaryDirectory(prefix="spineflow-tetgen-") as scratch, contextlib.chdir(scratch):
            result = generator.tetrahedralize(switches=switches)
    except Exception as error:  # TetGen reports through RuntimeError and friends
        raise TetGenRejected(name, f"{name}: TetGen failed: {str(error).splitlines()[0]}") from None
    nodes, tets = np.asarray(result[0], dtype=np.float64), np.asarray(result[1], dtype=np.int64)
    if len(tets) == 0:
        raise AssemblyError(f"{name}: TetGen produced no tetrahedra")
    if len(nodes) < len(vertices) or not np.array_equal(nodes[: len(vertices)], vertices):
        raise TetGenRejected(name, f"{name}: TetGen moved or dropped surface vertices")
    tets = tets[:, :4]
    flip = signed_volumes(nodes, tets) < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return nodes, tets


_TET_FACES = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))


def _min_dihedral(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    from .quality import min_dihedral_deg

    return min_dihedral_deg(nodes, tets)


def peel_surface_slivers(
    nodes: np.ndarray, tets: np.ndarray, keep: np.ndarray, min_angle_deg: float = 10.0, rounds: int = 10
) -> tuple[np.ndarray, int]:
    """Remove flat tets lying on a structure's free surface.

    A sliver with two boundary faces sits on a surface edge that is slightly reflex (two
    nearly coplanar triangles); removing it is the same as flipping that surface edge: the
    surface then runs over the sliver's two inner faces, its vertices unchanged, the
    enclosed volume smaller by the sliver's (near zero) volume. A tet is removed only when
    its smallest dihedral angle is below ``min_angle_deg``, none of its boundary faces is in
    ``keep`` (shared contact triangles, sorted keys of :func:`_face_key`), its two inner
    faces are not already boundary faces, their common edge is not a boundary edge (the
    surface stays manifold) and every node stays in use.

    Parameters
    ----------
    nodes : (k, 3) float64 world mm; tets (t, 4) C3D4-oriented local node ids.
    keep : sorted int64 keys of boundary faces that must stay.

    Returns (tets without the removed slivers, number removed).
    """
    removed_total = 0
    for _ in range(rounds):
        faces = np.concatenate([tets[:, list(f)] for f in _TET_FACES])
        keys = _face_key(faces)
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
        unique, first, counts = np.unique(sorted_keys, return_index=True, return_counts=True)
        on_boundary = np.zeros(len(keys), dtype=bool)
        on_boundary[order[first[counts == 1]]] = True
        boundary = on_boundary.reshape(4, -1).T  # (t, 4): face k of tet i on the boundary
        two = np.flatnonzero(boundary.sum(1) == 2)
        if len(two) == 0:
            break
        angles = _min_dihedral(nodes, tets[two])
        two = two[angles < min_angle_deg]
        if len(two) == 0:
            break
        boundary_keys = np.sort(keys[on_boundary])
        edges_b = faces[on_boundary]
        edge_keys = np.unique(
            np.concatenate(
                [_edge_key(edges_b[:, [0, 1]]), _edge_key(edges_b[:, [1, 2]]), _edge_key(edges_b[:, [2, 0]])]
            )
        )
        # per candidate: its two outer (boundary) and two inner face slots, vectorised
        slots = np.argsort(~boundary[two], axis=1, kind="stable")  # outer first, then inner
        face_nodes = np.array(_TET_FACES)
        cand = tets[two]

        def slot_keys(column):
            local = face_nodes[slots[:, column]]
            return _face_key(np.take_along_axis(cand, local, axis=1))

        outer = np.column_stack([slot_keys(0), slot_keys(1)])
        inner = np.column_stack([slot_keys(2), slot_keys(3)])
        # the inner faces' common edge joins the corners opposite the two outer faces
        edge = np.column_stack(
            [np.take_along_axis(cand, slots[:, [0]], axis=1), np.take_along_axis(cand, slots[:, [1]], axis=1)]
        )
        ok = (
            ~np.isin(outer, keep).any(axis=1)
            & ~np.isin(inner, boundary_keys).any(axis=1)
            & ~np.isin(_edge_key(edge), edge_keys)
        )
        use_count = np.bincount(tets.ravel(), minlength=len(nodes))
        remove = np.zeros(len(tets), dtype=bool)
        touched = np.zeros(len(nodes), dtype=bool)
        for i in two[ok].tolist():
            corners = tets[i]
            if np.any(use_count[corners] <= 1) or touched[corners].any():
                continue
            remove[i] = True
            touched[corners] = True  # one sliver per neighbourhood per round
            use_count[corners] -= 1
        if not remove.any():
            break
        removed_total += int(remove.sum())
        tets = tets[~remove]
    return tets, removed_total


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(m, 3) int64 faces of C3D4-oriented ``tets`` (t, 4) used by one tet only, outward."""
    faces = np.concatenate([tets[:, list(f)] for f in _TET_FACES])
    unique, inverse, counts = np.unique(_face_key(faces), return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1]


# MMG3D's target edge length at a node: this times the node's mean edge length in TetGen's
# mesh. Measured on the demo's synthetic-lumbar-pir and totalseg-ct (whole structures):
# 1.0 added 13 % tets, 1.3 kept TetGen's count (+1 %, -0.1 %) with the same slivers
# left, 1.6 took 7 % off but 25 % longer.
OPTIMISE_SIZE_FACTOR = 1.3


def mean_edge_length_mm(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(k,) mean length (mm) of the tet edges at each node of ``tets`` (t, 4); 0 if unused."""
    keys = np.unique(_edge_key(np.concatenate([tets[:, list(e)] for e in C3D10_EDGES])))
    edges = np.column_stack([keys >> 32, keys & 0xFFFFFFFF])
    lengths = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1)
    total = np.bincount(edges[:, 0], lengths, len(nodes)) + np.bincount(edges[:, 1], lengths, len(nodes))
    return total / np.maximum(np.bincount(edges.ravel(), minlength=len(nodes)), 1)


def optimise_tets(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove slivers from one structure's tets with MMG3D, its surface kept exactly
    (:func:`optimise_structures` of one structure; see there)."""
    return optimise_structures([(nodes, tets)])[0]


def optimise_structures(
    structures: list[tuple[np.ndarray, np.ndarray]],
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Remove slivers from each structure's tets with MMG3D, every surface kept exactly.

    MMG3D (MMG 5.8 through ``mmgpy``, LGPL-3.0) runs with ``nosurf`` (the structures'
    boundary triangles required) and a size map of :data:`OPTIMISE_SIZE_FACTOR` times
    the local edge length, so it swaps, moves, inserts and collapses interior nodes for
    quality while the tet count stays about TetGen's. All structures go to one MMG3D run
    as separate components (own nodes, tet reference = structure): MMG3D's fixed cost per
    run (about 0.4 s: its allocation and analysis) is paid once, not per structure. MMG
    rescales coordinates internally: each structure's surface nodes are matched back
    within its own component and get their input coordinates.

    Parameters
    ----------
    structures : per structure (nodes (k, 3) float64 world mm, the structure's surface
        nodes first, as TetGen's output with ``Y``; tets (t, 4) int64 C3D4-oriented).

    Returns, per structure, (nodes (k', 3), tets (t', 4) int64 C3D4-oriented) with every
    surface node in its row, bit-identical. A structure's input is returned unchanged when
    MMG3D changed its surface, inverted one of its tets or left more of its tets below 5
    or 10 degrees than there were; when the joint run fails, each structure is run alone.
    """
    from mmgpy._mmgpy import MmgMesh3D

    faces = [boundary_faces(tets) for _, tets in structures]
    offsets = np.cumsum([0] + [len(nodes) for nodes, _ in structures])
    all_faces = np.concatenate([f + offset for f, offset in zip(faces, offsets)])
    all_tets = np.concatenate([tets + offset for (_, tets), offset in zip(structures, offsets)])
    refs = np.concatenate([np.full(len(tets), i + 1) for i, (_, tets) in enumerate(structures)])
    mesh = MmgMesh3D()
    mesh.set_mesh_size(vertices=int(offsets[-1]), tetrahedra=len(all_tets), triangles=len(all_faces))
    all_nodes = np.concatenate([nodes for nodes, _ in structures])
    mesh.set_vertices(np.ascontiguousarray(all_nodes, dtype=np.float64))
    mesh.set_tetrahedra(np.ascontiguousarray(all_tets, dtype=np.int32), refs.astype(np.int32))
    mesh.set_triangles(np.ascontiguousarray(all_faces, dtype=np.int32))
    mesh.set_required_triangles(np.arange(len(all_faces), dtype=np.int32))
    sizes = [OPTIMISE_SIZE_FACTOR * mean_edge_length_mm(nodes, tets) for nodes, tets in structures]
    mesh["metric"] = np.concatenate(sizes).reshape(-1, 1)
    try:
        info = mesh.remesh(nosurf=True, hgrad=-1.0, verbose=-1)
        failed = info.get("return_code", 0) != 0
    except RuntimeError:  # mmgpy raises when MMG3D gives up
        failed = True
    if failed:
        return structures if len(structures) == 1 else [optimise_tets(*structure) for structure in structures]
    out_nodes = np.asarray(mesh.get_vertices(), dtype=np.float64)
    out_tets, out_refs = (np.asarray(x, dtype=np.int64) for x in mesh.get_tetrahedra_with_refs())
    result = []
    for i, ((nodes, tets), own_faces) in enumerate(zip(structures, faces)):
        mine = out_tets[out_refs == i + 1]
        used, local = np.unique(mine, return_inverse=True)
        candidate = _matched_back(nodes, tets, own_faces, out_nodes[used], local.reshape(-1, 4))
        result.append(candidate if candidate is not None else (nodes, tets))
    return result


def _matched_back(
    nodes: np.ndarray, tets: np.ndarray, faces: np.ndarray, out_nodes: np.ndarray, out_tets: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """MMG3D's result for one structure (``out_nodes``, ``out_tets``) renumbered so that the
    input's surface nodes come first with their input coordinates; None when the surface
    changed, a tet is inverted or more tets are below 5 or 10 degrees than in ``tets``."""
    from scipy.spatial import cKDTree

    from .quality import min_dihedral_deg

    n_surface = int(faces.max()) + 1
    if len(out_tets) == 0 or len(out_nodes) < n_surface:
        return None
    scale = float(np.ptp(nodes, axis=0).max())
    distance, found = cKDTree(out_nodes).query(nodes[:n_surface])
    if distance.max() > 1e-9 * scale or np.unique(found).size != n_surface:
        return None
    order = np.concatenate([found, np.setdiff1d(np.arange(len(out_nodes)), found)])
    renumber = np.empty(len(out_nodes), dtype=np.int64)
    renumber[order] = np.arange(len(out_nodes))
    out_nodes = out_nodes[order]
    out_nodes[:n_surface] = nodes[:n_surface]
    out_tets = renumber[out_tets]
    flip = signed_volumes(out_nodes, out_tets) < 0
    out_tets[flip] = out_tets[flip][:, [0, 2, 1, 3]]
    same_surface = np.array_equal(np.unique(_face_key(boundary_faces(out_tets))), np.unique(_face_key(faces)))
    if not same_surface or np.any(signed_volumes(out_nodes, out_tets) <= 0):
        return None
    before, after = min_dihedral_deg(nodes, tets), min_dihedral_deg(out_nodes, out_tets)
    if any(np.count_nonzero(after < limit) > np.count_nonzero(before < limit) for limit in (5.0, 10.0)):
        return None
    return out_nodes, out_tets


# a face key packs three node ids of 21 bits each into one int64
MAX_FACE_KEY_NODES = 1 << 21


def _face_key(faces: np.ndarray) -> np.ndarray:
    """(m,) int64 key of each triangle ``faces`` (m, 3) (node ids below
    :data:`MAX_FACE_KEY_NODES`), the same for any order of its corners."""
    s = np.sort(np.asarray(faces, dtype=np.int64).reshape(-1, 3), axis=1)
    return (s[:, 0] << 42) | (s[:, 1] << 21) | s[:, 2]


def _edge_key(edges: np.ndarray) -> np.ndarray:
    s = np.sort(np.asarray(edges, dtype=np.int64).reshape(-1, 2), axis=1)
    return (s[:, 0] << 32) | s[:, 1]


def _contact_keys(assembly: Assembly) -> dict[str, np.ndarray]:
    """Per structure: sorted local face keys of its triangles shared with another structure."""
    global_keys = {name: _face_key(s.nodes[s.faces]) for name, s in assembly.structures.items()}
    counts: dict[int, int] = {}
    for keys in global_keys.values():
        for k in np.unique(keys).tolist():
            counts[k] = counts.get(k, 0) + 1
    result = {}
    for name, surface in assembly.structures.items():
        shared = np.array([counts[k] > 1 for k in global_keys[name].tolist()], dtype=bool)
        result[name] = np.sort(_face_key(surface.faces[shared]))
    return result


def tetrahedralise(
    assembly: Assembly,
    switches: str = DEFAULT_SWITCHES,
    order: int = 1,
    peel_below_deg: float | None = 10.0,
    optimise: bool = True,
) -> TetMesh:
    """Mesh every structure of ``assembly`` and join them on the shared nodes.

    ``order`` 1 gives C3D4, 2 gives C3D10 (midside nodes shared along common edges).
    ``peel_below_deg``: remove surface slivers below this dihedral angle from the free
    surfaces (:func:`peel_surface_slivers`; None keeps TetGen's tets). ``optimise``: then
    remove slivers with MMG3D inside each structure, its surface kept
    (:func:`optimise_structures`, one MMG3D run for all structures). Surface nodes keep
    their global ids 0..N_surface-1; interior nodes follow.
    """
    contact = _contact_keys(assembly) if peel_below_deg else {}
    if order not in (1, 2):
        raise ValueError(f"element order must be 1 (C3D4) or 2 (C3D10), got {order}")
    node_blocks = [assembly.points]
    count = len(assembly.points)
    elements, labels, names, surfaces = [], [], {}, {}
    local = []
    for name, surface in assembly.structures.items():
        local_nodes, tets = tetrahedralise_structure(surface.vertices, surface.faces, name, switches)
        if peel_below_deg:
            tets, _ = peel_surface_slivers(local_nodes, tets, contact[name], peel_below_deg)
        local.append((local_nodes, tets))
    if optimise:
        local = optimise_structures(local)
    for (name, surface), (local_nodes, tets) in zip(assembly.structures.items(), local):
        mapping = np.concatenate([surface.nodes, count + np.arange(len(local_nodes) - len(surface.nodes))])
        node_blocks.append(local_nodes[len(surface.nodes) :])
        count += len(local_nodes) - len(surface.nodes)
        elements.append(mapping[tets])
        labels.append(np.full(len(tets), surface.label, dtype=np.int64))
        names[surface.label] = name
        surfaces[name] = surface.nodes[surface.faces]
    nodes = np.concatenate(node_blocks)
    elements = np.concatenate(elements)
    mesh = TetMesh(nodes, elements, np.concatenate(labels), names, surfaces, list(assembly.pairs))
    return quadratic(mesh) if order == 2 else mesh


# C3D10 midside nodes: edges (1-2, 2-3, 3-1, 1-4, 2-4, 3-4) in 0-based corner indices
C3D10_EDGES = ((0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3))


def quadratic(mesh: TetMesh) -> TetMesh:
    """The C3D10 version of a C3D4 mesh: one midside node per edge, shared by all tets
    (and so by both structures of a bonded contact), at the edge midpoint."""
    tets = mesh.elements[:, :4]
    edges = np.concatenate([tets[:, list(e)] for e in C3D10_EDGES])
    edges = np.sort(edges, axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = len(mesh.nodes) + inverse.reshape(len(C3D10_EDGES), len(tets)).T
    nodes = np.concatenate([mesh.nodes, mesh.nodes[unique].mean(axis=1)])
    return TetMesh(
        nodes, np.concatenate([tets, mid], axis=1), mesh.labels, mesh.names, mesh.surfaces, mesh.pairs
    )
