"""Remesh a subject's assembled surfaces to an FE element size, conforming across contacts.

The smoothed surfaces' triangles are as small as the voxels; a solver wants 1-2 mm
elements. :func:`remesh_assembly` remeshes all structures of an
:class:`~spineflow.fe.assembly.Assembly` together as one surface complex: every triangle
is stored once, a disc-vertebra contact triangle belonging to both structures, so each
contact patch is remeshed once and both structures keep using it. The remesher is MMGS
(MMG 5.8, LGPL-3.0, through ``mmgpy``), isotropic, with a per-vertex target size, a
Hausdorff bound to the input surface and ridge detection. The lines where patches meet
(the endplate rims: contact patch, vertebra and disc free surface, three triangles to an
edge) are given to MMGS as required edges: they keep the smoothed surface's nodes and
edges, so every patch can be remeshed again on its own and still fit its neighbours.
(Left to MMGS's own non-manifold handling, a 3 mm CT's rim edges came out split into
0.09 mm pieces with needle triangles beside them: 7.6 % of triangles below 10 deg.)
Vertebrae that touch keep distinct nodes as in the assembly.

The target size at a vertex is its structure's element size, reduced where the structure
is thinner than that (ray-cast inward wall thickness) or where a bonded neighbour is that
close (outward gap, at the rims), so that the two sides of a thin wall or gap do not
cross. Where that target is below the input triangles' own edges, MMGS would only refine
them, and refining thin walls made most of the crossings: those triangles are kept as they
are from the first run on (``keep_below_edge_ratio``), and where one of them touches a rim,
so are the triangles of every patch within ``keep_rim_rings`` rings of that rim node (one
side of a rim wedge kept and the other remeshed cut each other). Where the new surface still crosses
itself (or an adjacent structure), the input triangles around the crossings are kept as
they are and the patches holding them are remeshed again, up to ``repair_rounds`` times;
then the structures still crossing keep all their input triangles. Crossings already in
the input are kept as they are and not counted. Last, edges of the triangles still poorer
than ``flip_below_deg`` are flipped inside their patches where that widens them
(:func:`spineflow.geometry.flips.flip_poor_triangles`): MMGS leaves such triangles where
its new nodes meet the kept input triangles, and TetGen's slivers stand on them.

All coordinates are world mm; vertices float64 (n, 3), triangles int64 (m, 3).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass, replace

import numpy as np

from ..io.labels import structure_name
from ..levels import positive_level_value
from .assembly import Assembly, AssemblyError, StructureSurface, closed_and_oriented


@dataclass(frozen=True)
class RemeshSettings:
    """How the FE stage remeshes surfaces (config ``fe``; sizes in mm).

    Attributes
    ----------
    element_size_mm : scalar or level table (by vertebra label; a disc takes the level of
        the vertebra above it): the target edge length.
    hausdorff_fraction : largest distance of the new surface from the input surface MMGS
        aims at, as a fraction of the patch's element size (a contact patch takes the
        smaller of its two structures' sizes).
    gradation : largest ratio of the sizes of adjacent edges.
    min_size_mm : no edge is made shorter than this (thin walls, curvature, repairs).
    thin_wall_factor : a vertex's size is at most this times the local wall thickness and
        this times the gap to a bonded neighbour.
    ridge_angle_deg : angle (deg) between the normals of two triangles above which their
        edge is a ridge MMGS keeps.
    repair_rounds : remeshing rounds (of the patches concerned) that keep the input
        triangles around crossings.
    repair_radius_mm : input triangles kept within this distance of a crossing (times
        the round number).
    keep_below_edge_ratio : input triangles whose target size (the smallest at their
        corners) is below their element size and below this times their own mean edge
        length are kept as they are from the first run on (:func:`finer_than_target`);
        0 keeps none.
    keep_rim_rings : where such a kept triangle touches a rim (a line where patches meet),
        the input triangles within this many rings of that rim node are kept too, on
        every patch (:func:`rim_rings`); 0 keeps none.
    flip_below_deg : after the last MMGS run, edges of triangles whose smallest angle is
        below this (degrees) are flipped inside their patch where the quad is nearly flat
        and the flip widens them (:func:`spineflow.geometry.flips.flip_poor_triangles`);
        0: none.
    """

    element_size_mm: float | list
    hausdorff_fraction: float
    gradation: float
    min_size_mm: float
    thin_wall_factor: float
    ridge_angle_deg: float
    repair_rounds: int
    repair_radius_mm: float
    keep_below_edge_ratio: float
    keep_rim_rings: int
    flip_below_deg: float

    @classmethod
    def from_config(cls, fe: Mapping) -> "RemeshSettings":
        """From the ``fe`` config section (``element_size_mm`` and ``remesh``)."""
        remesh = fe["remesh"]
        return cls(
            element_size_mm=fe["element_size_mm"],
            hausdorff_fraction=float(remesh["hausdorff_fraction"]),
            gradation=float(remesh["gradation"]),
            min_size_mm=float(remesh["min_size_mm"]),
            thin_wall_factor=float(remesh["thin_wall_factor"]),
            ridge_angle_deg=float(remesh["ridge_angle_deg"]),
            repair_rounds=int(remesh["repair_rounds"]),
            repair_radius_mm=float(remesh["repair_radius_mm"]),
            keep_below_edge_ratio=float(remesh["keep_below_edge_ratio"]),
            keep_rim_rings=int(remesh["keep_rim_rings"]),
            flip_below_deg=float(remesh["flip_below_deg"]),
        )

    def size_mm(self, label: int) -> float:
        """Element size (mm) of structure ``label`` (vertebra L or disc 100 + L)."""
        level = label - 100 if label >= 100 else label
        return positive_level_value(self.element_size_mm, level, "fe.element_size_mm")


@dataclass
class SurfaceComplex:
    """All structure surfaces of a subject, each triangle once.

    Attributes
    ----------
    points : (N, 3) float64 world mm.
    triangles : (m, 3) int64 node ids, oriented outward of ``patches[ref - 1][0]``.
    refs : (m,) int64 patch number (1-based) of each triangle.
    patches : the structure labels of each patch: ``(L,)`` a structure's own surface,
        ``(V, D)`` the contact of vertebra V and disc D (outward of the vertebra).
    source : (k,) for a remeshed complex, the input node ids of its first k nodes (the
        nodes it kept), else None.
    """

    points: np.ndarray
    triangles: np.ndarray
    refs: np.ndarray
    patches: list[tuple[int, ...]]
    source: np.ndarray | None = None

    def structure_faces(self, label: int) -> np.ndarray:
        """(k, 3) the closed surface of structure ``label``, outward, in node ids."""
        parts = []
        for ref, patch in enumerate(self.patches, start=1):
            if label in patch:
                faces = self.triangles[self.refs == ref]
                parts.append(faces if patch[0] == label else faces[:, ::-1])
        return np.concatenate(parts) if parts else np.zeros((0, 3), dtype=np.int64)


def surface_complex(assembly: Assembly) -> SurfaceComplex:
    """The assembly's surfaces as one complex (a shared contact triangle stored once)."""
    faces, owners = [], []
    for surface in assembly.structures.values():  # vertebrae first
        faces.append(surface.nodes[surface.faces])
        owners.append(np.full(len(surface.faces), surface.label, dtype=np.int64))
    faces, owners = np.concatenate(faces), np.concatenate(owners)
    _, first, inverse = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    # the structures holding each distinct triangle, in the order they come (vertebrae first)
    by_triangle = np.argsort(inverse, kind="stable")
    holders = np.bincount(inverse, minlength=len(first))
    start = np.cumsum(holders) - holders
    if (holders > 2).any():
        index = int(np.flatnonzero(holders > 2)[0])
        patch = owners[by_triangle[start[index] : start[index] + holders[index]]].tolist()
        raise AssemblyError(
            f"{', '.join(structure_name(x) for x in patch)}: one triangle "
            "is shared by more than two structures"
        )
    second = np.where(holders == 2, owners[by_triangle[np.minimum(start + 1, len(faces) - 1)]], -1)
    # patches numbered 1, 2, ... in the order of their first triangle
    base = int(owners.max()) + 2
    keys, first_triangle, patch_index = np.unique(
        owners[by_triangle[start]] * base + second + 1, return_index=True, return_inverse=True
    )
    order = np.argsort(first_triangle)
    number = np.empty(len(order), dtype=np.int64)
    number[order] = np.arange(1, len(order) + 1)
    patches = [(k // base,) if k % base == 0 else (k // base, k % base - 1) for k in keys[order].tolist()]
    return SurfaceComplex(assembly.points, faces[first], number[patch_index.ravel()], patches)


def ray_distance_mm(
    origins: np.ndarray, directions: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> np.ndarray:
    """(k,) distance (mm) along each unit ray (origins, directions (k, 3)) to the first
    triangle of the surface (``inf`` where the ray hits nothing)."""
    from ..geometry._open3d import open3d

    o3d = open3d()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


def wall_thickness_mm(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) distance (mm) from each vertex, inward along its normal, to the far side of the
    closed outward surface (``inf`` where the ray leaves without a hit)."""
    from ..geometry.measures import vertex_normals

    normals = vertex_normals(vertices, faces)
    return ray_distance_mm(vertices - 1e-3 * normals, -normals, vertices, faces)


def gap_mm(surface: StructureSurface, neighbours: list[StructureSurface]) -> np.ndarray:
    """(n,) distance (mm) from each vertex of ``surface``, outward along its normal, to
    the nearest of ``neighbours`` (``inf``: no hit, or the vertex is one of theirs)."""
    from ..geometry.measures import vertex_normals

    gap = np.full(len(surface.vertices), np.inf)
    normals = vertex_normals(surface.vertices, surface.faces)
    for other in neighbours:
        free = ~np.isin(surface.nodes, other.nodes)
        hit = ray_distance_mm(
            surface.vertices[free] + 1e-3 * normals[free], normals[free], other.vertices, other.faces
        )
        gap[free] = np.minimum(gap[free], hit)
    return gap


def target_sizes_mm(assembly: Assembly, settings: RemeshSettings) -> np.ndarray:
    """(N,) target edge length (mm) at each assembly node: the smallest over the
    structures holding it of min(element size, thin_wall_factor x wall thickness,
    thin_wall_factor x gap to a bonded neighbour), at least ``min_size_mm``."""
    neighbours: dict[int, list[StructureSurface]] = {}
    by_label = {s.label: s for s in assembly.structures.values()}
    for disc, vertebra in assembly.pairs:
        neighbours.setdefault(disc, []).append(by_label[vertebra])
        neighbours.setdefault(vertebra, []).append(by_label[disc])
    sizes = np.full(len(assembly.points), np.inf)
    for surface in assembly.structures.values():
        element = settings.size_mm(surface.label)
        room = np.minimum(
            wall_thickness_mm(surface.vertices, surface.faces),
            gap_mm(surface, neighbours.get(surface.label, [])),
        )
        local = np.clip(
            settings.thin_wall_factor * np.nan_to_num(room, posinf=element), settings.min_size_mm, element
        )
        sizes[surface.nodes] = np.minimum(sizes[surface.nodes], local)
    return np.where(np.isfinite(sizes), sizes, settings.min_size_mm)


# MMGS's mean edge length as a share of the target size it is given with a size field,
# measured on the phantom surfaces (L3-L5 at 1 x 1 x 2 mm, target 2 mm: mean 1.34 mm);
# the target handed to MMGS is the element size divided by it, so the mean edge is the size
MMGS_MEAN_EDGE_RATIO = 0.67


def finer_than_target(
    complex_: SurfaceComplex, sizes_mm: np.ndarray, element_mm: np.ndarray, ratio: float
) -> np.ndarray:
    """(m,) bool: the triangles of ``complex_`` in thin walls and narrow gaps that are
    already finer than their target: their target size (the smallest of ``sizes_mm`` (N,)
    at their corners, mm) is below their patch's element size (``element_mm`` (m,), so the
    wall thickness or the gap set it) and below ``ratio`` times their mean edge length.

    MMGS would only refine them, and refining them made most of the crossings of the first
    run (a vertebra's surface through itself); kept as they are, they need no repair.
    Triangles coarser than the element size itself (coarse voxels) are remeshed as usual.
    """
    if ratio <= 0 or not len(complex_.triangles):
        return np.zeros(len(complex_.triangles), dtype=bool)
    corners = complex_.points[complex_.triangles]
    mean_edge = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).mean(axis=1)
    target = sizes_mm[complex_.triangles].min(axis=1)
    return (target < element_mm) & (target < ratio * mean_edge)


def rim_rings(
    complex_: SurfaceComplex, kept: np.ndarray, rings: int, borders: np.ndarray | None = None
) -> np.ndarray:
    """(m,) bool: the triangles of ``complex_`` within ``rings`` rings of the rim nodes (on
    a line where patches meet) that are corners of a ``kept`` (m,) triangle, on every patch
    at those nodes; ring 1 is the triangles at the nodes, ring k + 1 adds those at ring k's
    corners.

    At a rim the disc's free surface meets its vertebra's at an acute wedge. Where only one
    side keeps its smoothed triangles (:func:`finer_than_target` decides per triangle, by
    its own edges) and MMGS remeshes the other, the new triangles next to the rim cut
    through the kept ones; on the 0.5 mm C3-L5 phantom 244 of the first run's 308 new
    crossing pairs were such, a median 0.22 mm from the rim. Kept on both sides, the wedge
    keeps its smoothed shape. ``borders``: :func:`border_edges` of the complex, if already
    computed.
    """
    triangles = complex_.triangles
    near = np.zeros(len(triangles), dtype=bool)
    if rings <= 0 or not kept.any():
        return near
    on_rim = np.zeros(len(complex_.points), dtype=bool)
    if borders is None:
        borders = border_edges(triangles, complex_.refs)
    on_rim[borders.ravel()] = True
    reached = np.zeros(len(complex_.points), dtype=bool)
    reached[triangles[kept].ravel()] = True
    reached &= on_rim
    for _ in range(rings):
        near = reached[triangles].any(axis=1)
        reached[triangles[near].ravel()] = True
    return near


def _patch_size_mm(complex_: SurfaceComplex, settings: "RemeshSettings", ref: int) -> float:
    """Element size (mm) of patch ``ref`` (1-based): the smallest of its structures'."""
    return min(settings.size_mm(label) for label in complex_.patches[ref - 1])


def patch_element_sizes_mm(complex_: SurfaceComplex, settings: "RemeshSettings") -> np.ndarray:
    """(m,) element size (mm) of each triangle's patch: the smallest of its structures'."""
    per_patch = np.array(
        [_patch_size_mm(complex_, settings, ref) for ref in range(1, len(complex_.patches) + 1)]
    )
    return per_patch[complex_.refs - 1]


def _face_edges(triangles: np.ndarray) -> np.ndarray:
    """(3m, 2) directed edges of ``triangles`` (m, 3), triangle by triangle (rows 3i..3i+2
    are triangle i's)."""
    return triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def _sorted_edge_keys(triangles: np.ndarray) -> tuple[np.ndarray, int]:
    """(3m,) int64 keys ``a * n + b`` of the sorted node pairs (a < b) of the edges of
    ``triangles`` (m, 3), triangle by triangle, and ``n`` (one more than the largest node
    id): key order is the lexicographic order of the pairs."""
    edges = np.sort(_face_edges(triangles), axis=1)
    n = int(edges.max()) + 1 if len(edges) else 1
    return _edge_keys(edges, n), n


def _pairs_of_keys(keys: np.ndarray, n: int) -> np.ndarray:
    """(k, 2) int64 node pairs of edge keys ``keys`` (k,) from :func:`_sorted_edge_keys`."""
    return np.column_stack([keys // n, keys % n])


def unique_edges(triangles: np.ndarray) -> np.ndarray:
    """(k, 2) int64 edges (sorted node pairs, in lexicographic order) of ``triangles`` (m, 3)."""
    keys, n = _sorted_edge_keys(triangles)
    return _pairs_of_keys(np.unique(keys), n)


def non_manifold_edges(triangles: np.ndarray) -> np.ndarray:
    """(k, 2) int64 edges (sorted node pairs) used by three or more of ``triangles``
    (m, 3): in a surface complex, the rims where a contact patch meets two free surfaces."""
    keys, n = _sorted_edge_keys(triangles)
    unique, counts = np.unique(keys, return_counts=True)
    return _pairs_of_keys(unique[counts >= 3], n)


def border_edges(triangles: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """(k, 2) int64 edges (sorted node pairs) of ``triangles`` (m, 3) whose triangles lie on
    more than one patch (``refs`` (m,) non-negative): the rims and any other line where
    patches meet."""
    keys, n = _sorted_edge_keys(triangles)
    if len(keys) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    patches = int(refs.max()) + 1
    edge_in_patch = np.unique(keys * patches + np.repeat(refs.astype(np.int64), 3))
    unique, counts = np.unique(edge_in_patch // patches, return_counts=True)
    return _pairs_of_keys(unique[counts > 1], n)


def remesh_complex(
    complex_: SurfaceComplex,
    sizes_mm: np.ndarray,
    settings: RemeshSettings,
    required: np.ndarray | None = None,
    borders: np.ndarray | None = None,
) -> SurfaceComplex:
    """One MMGS run over ``complex_`` with target sizes ``sizes_mm`` (N,) per node (mean
    edge lengths, see :data:`MMGS_MEAN_EDGE_RATIO`); triangles where ``required`` (m,)
    bool is set are kept as they are, and so are the ``borders`` (k, 2) node pairs (default:
    :func:`border_edges` of the complex): the lines where patches meet keep their nodes
    and edges, so patches remeshed in different runs still fit together.

    The returned complex's nodes that are input nodes (each input node carries its id as
    MMG reference; MMG rescales coordinates internally, so a node counts as kept when its
    reference names an input node at its position) come first, with their input
    coordinates bit-identically; its ``source`` (n_kept,) gives their input node ids. Raises
    :class:`AssemblyError` when MMGS fails or moves a border node.
    """
    from mmgpy._mmgpy import MmgMeshS

    if borders is None:
        borders = border_edges(complex_.triangles, complex_.refs)
    mesh = MmgMeshS()
    mesh.set_mesh_size(vertices=len(complex_.points), triangles=len(complex_.triangles), edges=len(borders))
    # each input node carries its id + 1 as its MMG reference: coincident distinct nodes
    # (vertebrae that touch) must not be matched to one input node
    mesh.set_vertices(
        np.ascontiguousarray(complex_.points, dtype=np.float64), np.arange(1, len(complex_.points) + 1)
    )
    mesh.set_triangles(
        np.ascontiguousarray(complex_.triangles, dtype=np.int32),
        np.ascontiguousarray(complex_.refs, dtype=np.int32),
    )
    if len(borders):
        mesh.set_edges(np.ascontiguousarray(borders, dtype=np.int32))
        mesh.set_required_edges(np.arange(len(borders), dtype=np.int32))
    if required is not None and required.any():
        mesh.set_required_triangles(np.flatnonzero(required).astype(np.int32))
    targets = np.ascontiguousarray(sizes_mm, dtype=np.float64) / MMGS_MEAN_EDGE_RATIO
    mesh["metric"] = targets.reshape(-1, 1)
    present = np.unique(complex_.refs)
    patch_sizes = {int(ref): _patch_size_mm(complex_, settings, int(ref)) for ref in present}
    mesh.set_local_parameters(
        [
            {
                "type": "triangle",
                "ref": ref,
                "hmin": settings.min_size_mm,
                "hmax": size / MMGS_MEAN_EDGE_RATIO,
                "hausd": settings.hausdorff_fraction * size,
            }
            for ref, size in patch_sizes.items()
        ]
    )
    info = mesh.remesh(
        hmin=settings.min_size_mm,
        hmax=float(np.max(targets)),
        hausd=settings.hausdorff_fraction * min(patch_sizes.values()),
        hgrad=settings.gradation,
        ar=settings.ridge_angle_deg,
        verbose=-1,
    )
    if info.get("return_code", 0) != 0:
        raise AssemblyError(f"MMGS remeshing failed (return code {info['return_code']})")
    points, point_refs = (np.asarray(x) for x in mesh.get_vertices_with_refs())
    points = points.astype(np.float64)
    triangles, refs = (np.asarray(x, dtype=np.int64) for x in mesh.get_triangles_with_refs())
    scale = float(np.ptp(complex_.points, axis=0).max())
    # a kept node has its input id as reference and its input position (new nodes on a
    # border may inherit a reference but not the position)
    nearest = np.clip(point_refs.astype(np.int64) - 1, 0, len(complex_.points) - 1)
    distance = np.linalg.norm(points - complex_.points[nearest], axis=1)
    kept = (point_refs > 0) & (distance <= 1e-9 * scale)
    border_nodes = np.unique(borders)
    if not np.isin(border_nodes, nearest[kept]).all():
        raise AssemblyError("MMGS moved or removed a node where patches meet")
    order = np.concatenate([np.flatnonzero(kept), np.flatnonzero(~kept)])
    renumber = np.empty(len(points), dtype=np.int64)
    renumber[order] = np.arange(len(points))
    points = points[order]
    source = nearest[order[: kept.sum()]]
    points[: len(source)] = complex_.points[source]
    triangles = _oriented_as(complex_, points, renumber[triangles], refs)
    return SurfaceComplex(points, triangles, refs, complex_.patches, source)


def _oriented_as(
    complex_: SurfaceComplex, points: np.ndarray, triangles: np.ndarray, refs: np.ndarray
) -> np.ndarray:
    """``triangles`` (m, 3) of a remeshed ``complex_`` (on ``points``, patches ``refs``)
    turned back to the input's orientation: MMGS orients each manifold piece of a surface
    consistently, which turns a contact patch (stored outward of its vertebra) over when
    only the disc's patches are remeshed. Each connected piece of a patch keeps or turns
    as the area-weighted majority of its triangles' normals against the nearest input
    triangle of that patch says."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from ..geometry.measures import face_normals

    triangles = triangles.copy()
    input_centroids = complex_.points[complex_.triangles].mean(axis=1)
    input_normals = face_normals(complex_.points, complex_.triangles)
    for ref in np.unique(refs):
        mine = np.flatnonzero(refs == ref)
        faces = triangles[mine]
        theirs = np.flatnonzero(complex_.refs == ref)
        cross = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
        nearest = cKDTree(input_centroids[theirs]).query(points[faces].mean(axis=1))[1]
        agreement = np.einsum("ij,ij->i", cross, input_normals[theirs[nearest]])
        keys, _ = _sorted_edge_keys(faces)
        owner = np.repeat(np.arange(len(faces)), 3)
        order = np.argsort(keys, kind="stable")
        same = np.flatnonzero(keys[order][1:] == keys[order][:-1])
        a, b = owner[order][same], owner[order][same + 1]
        graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(faces), len(faces)))
        _, piece = connected_components(graph, directed=False)
        turn = np.bincount(piece, agreement) < 0
        flip = mine[turn[piece]]
        triangles[flip] = triangles[flip][:, ::-1]
    return triangles


def sub_complex(complex_: SurfaceComplex, refs: np.ndarray) -> tuple[SurfaceComplex, np.ndarray, np.ndarray]:
    """The patches ``refs`` of ``complex_`` alone: (complex with its own node numbering,
    its nodes' ids (n,) in ``complex_``, mask (m,) of the triangles taken)."""
    taken = np.isin(complex_.refs, refs)
    nodes, local = np.unique(complex_.triangles[taken], return_inverse=True)
    part = SurfaceComplex(
        complex_.points[nodes], local.reshape(-1, 3), complex_.refs[taken], complex_.patches
    )
    return part, nodes, taken


def crossing_centres_mm(complex_: SurfaceComplex) -> dict[int, np.ndarray]:
    """Per structure label: (k, 3) centroids (mm) of its triangles that cross another of its
    triangles or one of an adjacent structure's (a disc with each of its vertebrae).

    One candidate search over the whole complex; a crossing pair counts for structure L
    when one triangle is L's and the other lies on L or on a structure bonded to it."""
    from ..geometry.intersection import faces_intersect
    from ..geometry._kernels import crossing_candidate_pairs

    groups: dict[int, set[int]] = {}
    for patch in complex_.patches:
        for label in patch:
            groups.setdefault(label, set()).update(patch)
    # counts[label][p, q]: a pair of triangles on patches p, q counts for ``label``
    counts = {
        label: np.array(
            [
                [
                    (label in p and set(q) <= members) or (label in q and set(p) <= members)
                    for q in complex_.patches
                ]
                for p in complex_.patches
            ]
        )
        for label, members in groups.items()
    }
    related = np.logical_or.reduce(list(counts.values()))
    pairs = crossing_candidate_pairs(complex_.points, complex_.triangles)
    if len(pairs) == 0:
        return {}
    patch_pairs = complex_.refs[pairs] - 1
    pairs = pairs[related[patch_pairs[:, 0], patch_pairs[:, 1]]]
    crossing = faces_intersect(complex_.points, complex_.triangles, pairs[:, 0], pairs[:, 1])
    pairs = pairs[crossing]
    patch_pairs = complex_.refs[pairs] - 1
    found = {}
    for label, table in counts.items():
        mine = pairs[table[patch_pairs[:, 0], patch_pairs[:, 1]]]
        if len(mine):
            found[label] = complex_.points[complex_.triangles[np.unique(mine.ravel())]].mean(axis=1)
    return found


def _structure_surface(complex_: SurfaceComplex, label: int) -> tuple[np.ndarray, np.ndarray]:
    """(node ids (n,), faces (k, 3) in local 0..n-1 numbering) of structure ``label``."""
    nodes, local = np.unique(complex_.structure_faces(label), return_inverse=True)
    return nodes, local.reshape(-1, 3)


def open_structures(complex_: SurfaceComplex) -> set[int]:
    """Labels of the structures whose surface in ``complex_`` is not closed and oriented."""
    labels = {label for patch in complex_.patches for label in patch}
    return {label for label in labels if not closed_and_oriented(_structure_surface(complex_, label)[1])}


def open_edge_points_mm(complex_: SurfaceComplex, label: int) -> np.ndarray:
    """(k, 3) midpoints (mm) of the edges of structure ``label``'s surface in ``complex_``
    that are not used once in each direction (open, non-manifold or misoriented edges)."""
    nodes, faces = _structure_surface(complex_, label)
    directed = _face_edges(faces)
    keys, n = _sorted_edge_keys(faces)
    forward = np.where(directed[:, 0] < directed[:, 1], 1, -1)
    unique, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    balance = np.bincount(inverse, forward)
    bad = (counts != 2) | (balance != 0)
    return complex_.points[nodes[_pairs_of_keys(unique[bad], n)]].mean(axis=1)


def complex_assembly(complex_: SurfaceComplex, source: Assembly) -> Assembly:
    """The structures of a remeshed complex as an :class:`Assembly` (names, pairs and
    vertebra contacts of ``source``). Raises :class:`AssemblyError` when a structure's
    surface is not closed and oriented."""
    structures: dict[str, StructureSurface] = {}
    for name, old in source.structures.items():
        nodes, local = _structure_surface(complex_, old.label)
        if not closed_and_oriented(local):
            raise AssemblyError(f"{name}: remeshed surface is not closed, manifold and oriented")
        structures[name] = StructureSurface(name, old.label, nodes, complex_.points[nodes], local)
    return Assembly(
        complex_.points, structures, list(source.pairs), dict(source.records), dict(source.vertebra_contacts)
    )


def remesh_assembly(
    assembly: Assembly, settings: RemeshSettings, keep_structures: Collection[str] = ()
) -> tuple[Assembly, dict]:
    """``assembly`` remeshed to the element sizes of ``settings`` (see the module docstring).

    The structures named in ``keep_structures`` keep all their input triangles from the
    start (every patch they have, so their contact patches too; e.g. one whose remeshed
    surface TetGen rejected).

    The first MMGS run remeshes every patch, except the input triangles that are finer
    than their target already (:func:`finer_than_target` with ``keep_below_edge_ratio``;
    ``kept_finer_than_target`` of the record), which are kept as they are in every run;
    the lines where patches meet keep their nodes and edges, so any patch can be remeshed
    again alone and still fit its neighbours. Where the remeshed surface crosses itself or
    an adjacent structure, the input triangles within ``repair_radius_mm`` of the crossings
    are kept as they are (MMG required triangles) and only the patches holding the crossing
    or the kept triangles are remeshed again, up to ``repair_rounds`` times; so is a
    structure whose remeshed surface MMGS left open, around its faulty edges. Crossings
    already in the input (``input_crossings`` of the record) are kept as they are from the
    start and not counted. When crossings or open edges remain after those rounds, the
    structures involved keep all their smoothed triangles (``kept_structures``, with those
    of ``keep_structures``).

    Returns (remeshed assembly, record: ``rounds`` (MMGS runs), ``kept_input_triangles``
    (all input triangles kept), ``kept_finer_than_target``, ``kept_at_rims`` (the further
    triangles :func:`rim_rings` keeps next to them), ``refined`` (structures
    repaired per round), ``kept_structures``, ``triangles_before`` / ``_after``). Raises
    :class:`AssemblyError` naming the structures that cross with all their smoothed
    triangles kept (not expected: the smoothed surfaces' own crossings are not counted).
    """
    from scipy.spatial import cKDTree

    from ..geometry.topology import in_sorted

    complex_ = surface_complex(assembly)
    sizes = target_sizes_mm(assembly, settings)
    n_input = len(complex_.points)
    borders = border_edges(complex_.triangles, complex_.refs)
    border_keys = np.sort(_edge_keys(borders, n_input))
    tree = cKDTree(complex_.points[complex_.triangles].mean(axis=1))
    required = finer_than_target(
        complex_, sizes, patch_element_sizes_mm(complex_, settings), settings.keep_below_edge_ratio
    )
    kept_fine = int(required.sum())
    at_rims = rim_rings(complex_, required, settings.keep_rim_rings, borders) & ~required
    required |= at_rims
    all_refs = np.arange(1, len(complex_.patches) + 1)

    def keep_around(centres: np.ndarray, radius: float) -> np.ndarray:
        """Require the input triangles near ``centres``; the refs of those newly required."""
        near = np.unique(
            np.concatenate([np.asarray(x, dtype=np.int64) for x in tree.query_ball_point(centres, radius)])
        )
        new = near[~required[near]]
        required[new] = True
        return np.unique(complex_.refs[new])

    # crossings already in the smoothed surfaces (a disc's free surface through its
    # vertebra's near a rim) are kept as they are and not counted as the remesher's
    before = crossing_centres_mm(complex_)
    known = cKDTree(np.concatenate(list(before.values()))) if before else None
    if before:
        keep_around(np.concatenate(list(before.values())), settings.repair_radius_mm)
    record: dict = {
        "triangles_before": int(len(complex_.triangles)),
        "input_crossings": {structure_name(k): len(v) for k, v in before.items()},
        "kept_finer_than_target": kept_fine,
        "kept_at_rims": int(at_rims.sum()),
        "refined": [],
    }
    record["kept_structures"] = []

    def keep_whole(labels: set[int], why: str | None) -> np.ndarray:
        """Require every triangle of the patches of ``labels``; their refs. With ``why``,
        raises :class:`AssemblyError` when they were all required already."""
        refs = np.array([ref for ref, patch in enumerate(complex_.patches, start=1) if set(patch) & labels])
        whole = np.isin(complex_.refs, refs)
        names = sorted(structure_name(label) for label in labels)
        if why is not None and required[whole].all():
            raise AssemblyError(
                f"{', '.join(names)}: remeshed surface {why} with every smoothed triangle kept"
            )
        required[whole] = True
        record["kept_structures"] += [name for name in names if name not in record["kept_structures"]]
        return refs

    new_points: list[np.ndarray] = []
    patch_triangles: dict[int, np.ndarray] = {}

    def remesh_patches(refs: np.ndarray) -> None:
        """Remesh the patches ``refs`` from the input; their triangles in global node ids
        (input nodes keep their ids, new nodes are numbered after every earlier one)."""
        part, nodes, taken = sub_complex(complex_, refs)
        edges = unique_edges(part.triangles)
        on_border = in_sorted(_edge_keys(nodes[edges], n_input), border_keys)
        out = remesh_complex(part, sizes[nodes], settings, required[taken], edges[on_border])
        ids = np.empty(len(out.points), dtype=np.int64)
        ids[: len(out.source)] = nodes[out.source]
        first_new = n_input + sum(len(x) for x in new_points)
        ids[len(out.source) :] = first_new + np.arange(len(out.points) - len(out.source))
        new_points.append(out.points[len(out.source) :])
        for ref in refs:
            patch_triangles[int(ref)] = ids[out.triangles[out.refs == ref]]

    def current() -> SurfaceComplex:
        refs = sorted(patch_triangles)
        triangles = np.concatenate([patch_triangles[ref] for ref in refs])
        triangle_refs = np.concatenate([np.full(len(patch_triangles[ref]), ref) for ref in refs])
        used, local = np.unique(triangles, return_inverse=True)
        points = np.concatenate([complex_.points, *new_points])[used]
        return SurfaceComplex(points, local.reshape(-1, 3), triangle_refs, complex_.patches)

    unknown = set(keep_structures) - set(assembly.structures)
    if unknown:
        raise ValueError(f"keep_structures: no such structure {sorted(unknown)}")
    if keep_structures:
        keep_whole({assembly.structures[name].label for name in keep_structures}, None)
    to_remesh = all_refs
    round_ = 0
    while True:
        remesh_patches(to_remesh)
        round_ += 1
        remeshed = current()
        # a structure MMGS left open (an edge of its surface not used by two of its
        # triangles) is repaired like a crossing, around its faulty edges
        defects = {label: open_edge_points_mm(remeshed, label) for label in open_structures(remeshed)}
        if not defects:
            defects = _new_crossing_centres_mm(remeshed, known)
        if not defects:
            break
        record["refined"].append(sorted(structure_name(label) for label in defects))
        centres = np.concatenate(list(defects.values()))
        centroids = remeshed.points[remeshed.triangles].mean(axis=1)
        at_defects = np.unique(remeshed.refs[cKDTree(centroids).query(centres)[1]])
        if len(record["refined"]) <= settings.repair_rounds:
            grown = keep_around(centres, settings.repair_radius_mm * len(record["refined"]))
            to_remesh = np.union1d(at_defects, grown)
            continue
        # still crossing or open: these structures keep all their smoothed triangles
        to_remesh = keep_whole(set(defects), "crosses itself or an adjacent structure or is not closed")
    record["rounds"] = round_
    remeshed, record["quality_flips"] = _flip_poor_triangles(remeshed, settings.flip_below_deg, known)
    record["kept_input_triangles"] = int(required.sum())
    record["triangles_after"] = int(len(remeshed.triangles))
    return complex_assembly(remeshed, assembly), record


def _new_crossing_centres_mm(complex_: SurfaceComplex, known) -> dict[int, np.ndarray]:
    """:func:`crossing_centres_mm` without the crossings the input had already (``known``: a
    k-d tree of their centres, or None)."""
    found = {}
    for label, centres in crossing_centres_mm(complex_).items():
        if known is not None:
            centres = centres[known.query(centres)[0] > 1e-9]
        if len(centres):
            found[label] = centres
    return found


def _flip_poor_triangles(
    complex_: SurfaceComplex, below_deg: float, known_crossings
) -> tuple[SurfaceComplex, int]:
    """``complex_`` with the edges of its triangles below ``below_deg`` flipped inside their
    patches (rims and patch borders stay); the flips of a structure whose surface then
    crosses itself or a bonded neighbour where it did not before (``known_crossings``: a
    k-d tree of the input's crossing centres, or None) are taken back. Returns the complex
    and the number of flips kept."""
    from ..geometry.flips import flip_poor_triangles

    if below_deg <= 0:
        return complex_, 0
    flipped, flips = flip_poor_triangles(complex_.points, complex_.triangles, complex_.refs, below_deg)
    if not flips:
        return complex_, 0
    candidate = replace(complex_, triangles=flipped)
    crossing = set(_new_crossing_centres_mm(candidate, known_crossings))
    if crossing:
        refs = [ref for ref, patch in enumerate(complex_.patches, start=1) if set(patch) & crossing]
        back = np.isin(complex_.refs, refs)
        flipped[back] = complex_.triangles[back]
        candidate = replace(complex_, triangles=flipped)
        flips = int((flipped != complex_.triangles).any(axis=1).sum() // 2)
    return candidate, flips


def _edge_keys(edges: np.ndarray, n: int) -> np.ndarray:
    """(k,) int64 keys of sorted node pairs ``edges`` (k, 2) with node ids below ``n``."""
    return edges[:, 0].astype(np.int64) * n + edges[:, 1]
