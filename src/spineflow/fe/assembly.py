"""Assemble the smoothed surfaces of one subject into one node numbering.

Every structure keeps its own closed surface; a disc and a vertebra share a node where the
disc vertex has exactly the vertebra vertex's coordinates (the smoothing stage makes the
contact vertices bit-identical). Where the two triangulations of one contact differ
(marching-cubes ambiguities, a one-voxel pocket of background between disc and vertebra),
the disc takes the vertebra's own triangles over that patch, so the contact is one set of
triangles that both structures use. Vertebrae are never merged with each other: vertebrae
that touch keep distinct (possibly coincident) nodes and are recorded, not bonded.

All coordinates are world mm; vertices float64 (n, 3), faces int64 (m, 3), outward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..geometry.intersection import faces_cross_surface
from ..geometry.measures import face_normals
from ..geometry.topology import face_edge_keys, flip_edges_to_contain
from ..io.labels import parse_structure_name
from ..io.ply import SurfaceMesh

# A mismatch patch larger than this (faces on either side) is not a local ambiguity.
MAX_PATCH_FACES = 64


class AssemblyError(ValueError):
    """The surfaces cannot be assembled into a valid model (message names the structure)."""


@dataclass
class StructureSurface:
    """One closed structure surface in the subject's global node numbering.

    Attributes
    ----------
    name : ``vertebra-L`` or ``disc-D``.
    label : L or D.
    nodes : (n,) int64 global node id of each local vertex.
    vertices : (n, 3) float64 world mm.
    faces : (m, 3) int64 local vertex indices, outward.
    """

    name: str
    label: int
    nodes: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray


@dataclass
class Assembly:
    """All structure surfaces of a subject with shared disc-vertebra nodes.

    Attributes
    ----------
    points : (N, 3) float64 world mm of all surface nodes (global numbering).
    structures : name -> :class:`StructureSurface`, vertebrae first.
    pairs : (disc label, vertebra label) of every disc-vertebra pair with shared nodes.
    records : per-pair and per-structure notes (patches replaced, nodes shared, ...).
    vertebra_contacts : (vertebra a, vertebra b) -> coincident distinct node pairs.
    """

    points: np.ndarray
    structures: dict[str, StructureSurface]
    pairs: list[tuple[int, int]] = field(default_factory=list)
    records: dict = field(default_factory=dict)
    vertebra_contacts: dict[tuple[int, int], int] = field(default_factory=dict)


def _face_keys(faces: np.ndarray, size: int) -> np.ndarray:
    s = np.sort(faces, axis=1)
    return (s[:, 0] * size + s[:, 1]) * size + s[:, 2]


def _components(faces: np.ndarray, size: int, blocked: np.ndarray) -> np.ndarray:
    """Face components of ``faces`` connected across edges not in ``blocked`` (keys)."""
    if len(faces) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = face_edge_keys(faces, size)
    flat = keys.ravel()
    _, edge_id = np.unique(flat, return_inverse=True)
    open_edge = ~np.isin(flat, blocked)
    face_id = np.repeat(np.arange(len(faces)), 3)[open_edge]
    edge_id = edge_id[open_edge]
    n_nodes = len(faces) + (int(edge_id.max()) + 1 if len(edge_id) else 0)
    graph = coo_matrix((np.ones(len(face_id)), (face_id, len(faces) + edge_id)), shape=(n_nodes, n_nodes))
    return connected_components(graph, directed=False)[1][: len(faces)]


def _boundary_edges(faces: np.ndarray, size: int) -> np.ndarray:
    """Sorted undirected keys of the edges used once by ``faces``."""
    keys, counts = np.unique(face_edge_keys(faces, size).ravel(), return_counts=True)
    return keys[counts == 1]


def closed_and_oriented(faces: np.ndarray) -> bool:
    """Every edge in exactly two faces, once in each direction (closed, manifold, oriented)."""
    if len(faces) == 0:
        return False
    size = int(faces.max()) + 1
    start, end = faces.ravel(), faces[:, [1, 2, 0]].ravel()
    directed = np.sort(start * size + end)
    return bool(
        np.all(directed[1:] != directed[:-1])
        and np.all(start != end)
        and np.array_equal(np.sort(end * size + start), directed)
    )


# two new faces of a flip whose normals are further apart than this fold flat onto each
# other (a quad that was not convex: a disc-only vertex inside the vertebra's triangle);
# rim quads legitimately bend by up to 155 deg (4 mm slices)
FOLDED_FLIP_DEG = 170.0


def _flip_allowed(vertices: np.ndarray):
    """The ``allow`` of :func:`flip_edges_to_contain` for a surface at ``vertices`` (world
    mm): a flip whose two new faces fold flat onto each other (normals more than
    :data:`FOLDED_FLIP_DEG` apart) or cross another face of the surface is refused, and the
    surface keeps its two triangles there (a node of one side inside the other's triangle,
    not a crossing)."""
    limit = np.cos(np.radians(FOLDED_FLIP_DEG))

    def allow(faces: np.ndarray, i: int, j: int) -> bool:
        first, second = face_normals(vertices, faces[[i, j]])
        lengths = np.linalg.norm(first) * np.linalg.norm(second)
        if not lengths > 0 or first @ second < limit * lengths:
            return False
        return not faces_cross_surface(vertices, faces, np.array([i, j]))

    return allow


def conform_pair(
    disc_vertices: np.ndarray, disc_faces: np.ndarray, disc_nodes: np.ndarray, vertebra: StructureSurface
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Make a disc's contact with one vertebra use exactly the vertebra's triangles.

    Parameters
    ----------
    disc_vertices : (n, 3) float64 world mm; disc_faces (m, 3) outward.
    disc_nodes : (n,) int64 global node of each disc vertex (-1 where not yet assigned);
        vertices equal to a vertebra vertex already carry that vertebra node.
    vertebra : the vertebra, in the global numbering.

    Returns
    -------
    (vertices, faces, nodes, record): the disc with each mismatch patch enclosed by common
    triangles replaced by the vertebra's reversed triangles (vertebra vertices appended as
    needed, unused disc vertices dropped), ``record`` counts of what was done. At the rim,
    edges of one side are flipped to contain the other's triangles on shared corners
    (``rim_flips``, ``vertebra_rim_flips``), except where the flip would fold or cross
    that surface (``rim_flips_refused``, ``vertebra_rim_flips_refused``).
    """
    record = {"patches_replaced": 0, "patches_left": 0, "common_faces": 0}
    # the disc vertex carrying each vertebra node (the last one, should two carry it)
    assigned = np.flatnonzero(disc_nodes >= 0)
    by_node = np.argsort(disc_nodes[assigned], kind="stable")
    carried = disc_nodes[assigned][by_node]
    slot = np.searchsorted(carried, vertebra.nodes, side="right") - 1
    shared_v = (slot >= 0) & (carried[np.maximum(slot, 0)] == vertebra.nodes) if len(carried) else slot >= 0
    if not shared_v.any():
        return disc_vertices, disc_faces, disc_nodes, record
    # one index space: disc vertices 0..n-1, vertebra-only vertices n.., as disc indices
    n = len(disc_vertices)
    v_index = np.empty(len(vertebra.nodes), dtype=np.int64)
    v_index[shared_v] = assigned[by_node[slot[shared_v]]]
    v_index[~shared_v] = n + np.arange(int((~shared_v).sum()))
    size = n + int((~shared_v).sum())
    theirs = v_index[vertebra.faces][:, ::-1]  # reversed: outward of the disc
    key_d, key_v = _face_keys(disc_faces, size), _face_keys(theirs, size)
    # a vertebra triangle on shared corners that the disc covers with two triangles over
    # one disc-only vertex at the rim: flip that disc edge so the disc uses the triangle
    lonely = theirs[~np.isin(key_v, key_d) & (theirs < n).all(axis=1)]
    if len(lonely):
        disc_faces, flips, refused = flip_edges_to_contain(
            disc_faces, lonely, size, _flip_allowed(disc_vertices)
        )
        record["rim_flips"] = flips
        record["rim_flips_refused"] = refused
        key_d = _face_keys(disc_faces, size)
    # and the other way round: a disc triangle on shared corners that the vertebra covers
    # with two triangles over a vertebra-only vertex (the vertebra's copy is edited)
    shared_d = np.zeros(size, dtype=bool)
    shared_d[v_index[shared_v]] = True
    lonely_d = disc_faces[~np.isin(key_d, key_v) & shared_d[disc_faces].all(axis=1)]
    if len(lonely_d):
        to_vertebra = np.full(size, -1, dtype=np.int64)
        to_vertebra[v_index] = np.arange(len(v_index))
        vertebra.faces, flips, refused = flip_edges_to_contain(
            vertebra.faces,
            to_vertebra[lonely_d][:, ::-1],
            len(vertebra.vertices),
            _flip_allowed(vertebra.vertices),
        )
        record["vertebra_rim_flips"] = flips
        record["vertebra_rim_flips_refused"] = refused
        theirs = v_index[vertebra.faces][:, ::-1]
        key_v = _face_keys(theirs, size)
    common_d, common_v = np.isin(key_d, key_v), np.isin(key_v, key_d)
    record["common_faces"] = int(common_d.sum())
    if not common_d.any():
        return disc_vertices, disc_faces, disc_nodes, record
    blocked = np.unique(face_edge_keys(disc_faces[common_d], size).ravel())
    rest_d, rest_v = disc_faces[~common_d], theirs[~common_v]
    comp_d, comp_v = _components(rest_d, size, blocked), _components(rest_v, size, blocked)
    # small vertebra components keyed by their boundary
    by_boundary: dict[bytes, np.ndarray] = {}
    for c in np.unique(comp_v):
        patch = rest_v[comp_v == c]
        if len(patch) <= MAX_PATCH_FACES:
            bnd = _boundary_edges(patch, size)
            if len(bnd) and np.isin(bnd, blocked).all():
                by_boundary[bnd.tobytes()] = patch
    remove = np.zeros(len(rest_d), dtype=bool)
    add = []
    for c in np.unique(comp_d):
        in_c = comp_d == c
        patch = rest_d[in_c]
        if len(patch) > MAX_PATCH_FACES:
            continue
        bnd = _boundary_edges(patch, size)
        if not (len(bnd) and np.isin(bnd, blocked).all()):
            continue
        match = by_boundary.pop(bnd.tobytes(), None)
        if match is None:
            record["patches_left"] += 1
            continue
        remove |= in_c
        add.append(match)
    record["patches_left"] += len(by_boundary)
    if not add:
        return disc_vertices, disc_faces, disc_nodes, record
    faces = np.concatenate([disc_faces[common_d], rest_d[~remove], *add])
    if not closed_and_oriented(faces):
        record["patches_left"] += len(add)
        return disc_vertices, disc_faces, disc_nodes, record
    record["patches_replaced"] = len(add)
    # extend the vertex table with vertebra vertices, then drop unused vertices
    extra = np.flatnonzero(~shared_v)
    vertices = np.concatenate([disc_vertices, vertebra.vertices[extra]])
    nodes = np.concatenate([disc_nodes, vertebra.nodes[extra]])
    used = np.unique(faces)
    renumber = np.full(size, -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    return vertices[used], renumber[faces], nodes[used], record


def _box(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding box (lower (3,), upper (3,) corner, world mm) of ``vertices``."""
    return vertices.min(axis=0), vertices.max(axis=0)


def _boxes_meet(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    """Whether two closed boxes of :func:`_box` have a point in common."""
    return bool(np.all(a[0] <= b[1]) and np.all(b[0] <= a[1]))


def assemble(surfaces: dict[str, SurfaceMesh]) -> Assembly:
    """One node numbering for all structures of a subject.

    Parameters
    ----------
    surfaces : name (``vertebra-L`` / ``disc-D``) -> closed outward smoothed surface
        (world mm). Disc vertices bit-identical to a vertebra vertex become that vertebra's
        node; vertebrae never share nodes with each other.

    Returns
    -------
    :class:`Assembly`.

    Raises
    ------
    AssemblyError : a surface is not closed and oriented (names the structure).
    """
    points: list[np.ndarray] = []
    count = 0
    structures: dict[str, StructureSurface] = {}
    assembly = Assembly(np.zeros((0, 3)), structures)
    names = sorted(
        surfaces, key=lambda s: (parse_structure_name(s)[0] != "vertebra", parse_structure_name(s)[1])
    )
    lookup: dict[int, dict[tuple[float, float, float], int]] = {}
    for name in names:
        kind, label = parse_structure_name(name)
        mesh = surfaces[name]
        if not closed_and_oriented(mesh.faces):
            raise AssemblyError(f"{name}: surface is not closed, manifold and oriented")
        if kind != "vertebra":
            continue
        used = np.unique(mesh.faces)
        renumber = np.full(len(mesh.vertices), -1, dtype=np.int64)
        renumber[used] = np.arange(len(used))
        vertices = mesh.vertices[used]
        nodes = count + np.arange(len(used))
        count += len(used)
        points.append(vertices)
        structures[name] = StructureSurface(name, label, nodes, vertices, renumber[mesh.faces])
        lookup[label] = {tuple(p): int(g) for p, g in zip(vertices.tolist(), nodes)}
    # vertebra-vertebra contacts: coincident vertices stay distinct nodes
    labels = sorted(lookup)
    boxes = {label: _box(structures[f"vertebra-{label}"].vertices) for label in labels}
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            if not _boxes_meet(boxes[a], boxes[b]):
                continue
            common = len(lookup[a].keys() & lookup[b].keys())
            if common:
                assembly.vertebra_contacts[(a, b)] = common
    for name in names:
        kind, label = parse_structure_name(name)
        if kind != "disc":
            continue
        mesh = surfaces[name]
        vertices, faces = mesh.vertices, mesh.faces
        nodes = np.full(len(vertices), -1, dtype=np.int64)
        keys = [tuple(p) for p in vertices.tolist()]
        box = _box(vertices)
        record: dict = {"vertebrae": {}}
        for vlabel in labels:
            if not _boxes_meet(box, boxes[vlabel]):
                continue  # no vertex of one can be a vertex of the other
            table = lookup[vlabel]
            hits = np.array([table.get(k, -1) for k in keys], dtype=np.int64)
            # a disc vertex on two vertebrae (where they touch) keeps the first one only
            take = (hits >= 0) & (nodes < 0)
            record.setdefault("ambiguous_nodes", 0)
            record["ambiguous_nodes"] += int(((hits >= 0) & (nodes >= 0)).sum())
            if not take.any():
                continue
            nodes[take] = hits[take]
            vertices, faces, nodes, pair = conform_pair(
                vertices, faces, nodes, structures[f"vertebra-{vlabel}"]
            )
            keys = [tuple(p) for p in vertices.tolist()]
            box = _box(vertices)
            pair["shared_nodes"] = int(np.isin(nodes, structures[f"vertebra-{vlabel}"].nodes).sum())
            record["vertebrae"][vlabel] = pair
            assembly.pairs.append((label, vlabel))
        free = nodes < 0
        nodes[free] = count + np.arange(int(free.sum()))
        count += int(free.sum())
        points.append(vertices[free])
        if not closed_and_oriented(faces):
            raise AssemblyError(f"{name}: surface is not closed after conforming its contacts")
        structures[name] = StructureSurface(name, label, nodes, vertices, faces)
        assembly.records[name] = record
    assembly.points = np.concatenate(points) if points else np.zeros((0, 3))
    # order: global ids were given vertebrae first then disc-only nodes in disc order
    return assembly
