"""Feature-aware tangential relaxation: better triangles on a smoothed surface, same shape.

Bounded fairing moves every vertex along its marching-cubes edge, which can bring the
corners of one triangle together (smallest angles below 1 degree). This step moves the
vertices *along* the faired surface instead, so the shape stays and the triangles even out:

1. Each movable vertex steps towards the area-weighted centroid of its triangles
   (``c_i = sum_f A_f g_f / sum_f A_f``, ``g_f`` the face centroid), damped by ``step``.
2. The step is restricted to the directions the surface allows there, from the
   area-weighted normal tensor of the *reference* (faired) surface at the vertex,
   ``T_i = sum_f A_f n_f n_f^T / sum_f A_f`` with eigenvalues ``l1 >= l2 >= l3``:
   a flat vertex (``l2 / l1`` below ``tan^2(feature_angle / 2)``) moves in its tangent
   plane, a ridge vertex (``l2`` above, ``l3`` below) only along the ridge, a corner
   (``l3`` above too) not at all. A sharp rim whose two sides meet at more than
   ``feature_angle`` therefore keeps vertices on its crest.
3. Region borders are lines: where vertices of two kinds meet (``kind``, e.g. the label
   of the voxel outside each marching-cubes vertex), the row of the larger kind is a
   border line (a disc-facing patch over a vertebra-contact patch over background
   ``0``). A border vertex moves only along its line (towards the middle of its two line
   neighbours) and is put back on the reference border polyline (its two reference
   segments), so the patch border is kept as a curve; a border vertex with other than
   two line neighbours (a junction, a one-vertex-wide patch) is held, and so are the
   vertices of a closed border line of fewer than 6 (sliding would draw them together).
4. Every other moved vertex is put back onto the reference surface: its closest point,
   searched over the faces that share a corner with the face it landed on last, walking
   on while a nearer face turns up (a step is shorter than a triangle, so the search
   stays on the vertex's own sheet, never on the far side of a thin wall); a vertex whose
   closest point lies on a face turned away from it (a fold) stays where it was.
5. A vertex is reverted to its previous position while any of its faces would turn
   over against the reference surface's normal there, or against the raw face normal
   (no triangle flips; a face already bad before the step is not held against it), or
   while the smallest angle of its faces would fall below ``guard_angle_deg`` where it
   was above, or below what it was (the worst triangles never get worse). After the
   steps, the moved corners of faces that cross another face of the surface go back to
   the reference surface (:func:`_undo_new_crossings`; a thin wall at 0.5 mm voxels).
6. Rescue: ``rescue_iterations`` more steps move only the corners of faces still below
   ``rescue_angle_deg`` (or turned over), and this surface's corners of guard triangles
   below it (another mesh's triangle on two patch-border nodes that came too close is a
   needle even where this surface's own triangles there are fine), in their tangent
   plane even on a ridge, a corner or a border line (``fixed`` vertices excepted): two
   ridge vertices that came too close cannot be separated along the ridge alone. A freed
   vertex can fold its faces over a crease: rescue moves whose faces cross another face
   of the surface (or one of the faces the FE assembly flips in where ``extra_faces``
   replace some of this surface's) are undone. Rescued corners that share a face or guard triangle move
   in turn, not together (a step undoes every moved corner of a face it made worse).
   A face still below ``rescue_angle_deg`` after such a step is then opened: each of its
   movable corners steps away from the line through the other two, in its tangent plane,
   to the height that would give the face that angle (a corner at the end of a cap's long
   edge, next to two held nodes, is pulled along that line by its centroid step), under
   the same guards; an opening the guards undo is tried at a half and a quarter of its
   length. Last, a face still below ``rescue_angle_deg`` and ``search_angle_deg`` (the
   configured floor of the rescue angle, 10 deg) is searched for: each of its
   movable corners tries 12 directions in its tangent plane at a whole, a half and a
   quarter of half its mean edge, each landed and guarded as above, and keeps a move only
   where its worst face or guard triangle gets better (two corners of a rim that the fairing drew
   together at one voxel corner, where no centroid or opening step helps). A caller takes
   the rescue angle from the raw surface
   (:meth:`RelaxParams.for_raw_surface`): as high as its raw triangles' smallest angle, within
   the configured range.

The steps run compiled (:mod:`spineflow.smoothing._relax_kernels`, numba), each face's state
kept from one step to the next and measured again only where a corner moved; they compute
the numbers the vectorised numpy steps did, bit for bit, except two that are cheaper and
tested against what they replaced: the normal tensors' eigenvectors in closed form (numpy's
``eigh`` to 1e-9) and the local closest-point search (a global search to 1e-5 mm).

Vertices with ``fixed`` set are bit-identical on output (the disc's shared contact
vertices, which are the vertebra's already relaxed nodes). Vertex order and faces never
change: relaxed vertex ``i`` is input vertex ``i``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..geometry.measures import cross_rows, face_normals, smallest_angles
from ..geometry.topology import face_keys, flip_edges_to_contain, in_sorted

# A face counts as turned over when its unit normal makes an angle of more than about
# 84 degrees with the reference normal there (cosine below this value). The compiled steps
# hold their own copy (spineflow.smoothing._relax_kernels.TURNED_COSINE; a test checks both).
TURNED_COSINE = 0.1


@dataclass(frozen=True)
class RelaxParams:
    """Parameters of :func:`relax_surface`; their values are the ``relax_*`` keys of a preset
    in ``config/config.yaml`` (:meth:`from_preset`), which is their only home.

    Attributes
    ----------
    iterations : relaxation steps (0: off); config ``relax_iterations``.
    step : fraction of the step to the area-weighted centroid taken each iteration, (0, 1];
        ``relax_step``.
    feature_angle_deg : two surface sides meeting at more than this angle (degrees)
        make a ridge (vertices move only along it); three, a corner (held);
        ``relax_feature_angle_deg``.
    guard_angle_deg : no move may lower a vertex's smallest face angle below this (or
        below what it was, if already lower), degrees; ``relax_guard_angle_deg``.
    rescue_iterations, rescue_angle_deg : the rescue steps (item 6 of the module docstring):
        how many, and the smallest face angle (degrees) below which a face's corners are
        rescued; ``relax_rescue_iterations``, ``relax_rescue_angle_deg``.
    rescue_angle_max_deg : a surface's rescue angle may rise to this (degrees, at least
        ``rescue_angle_deg``) where its raw marching-cubes triangles allow it
        (:meth:`for_raw_surface`); ``relax_rescue_angle_max_deg``.
    search_angle_deg : faces still below this after the rescue steps (and below the rescue
        angle) are searched for (degrees). :meth:`from_preset` sets it to
        ``relax_rescue_angle_deg``, the floor of every surface's rescue angle
        (:meth:`for_raw_surface` keeps it), so only the faces that stay poor by any measure
        move again.
    """

    iterations: int
    step: float
    feature_angle_deg: float
    guard_angle_deg: float
    rescue_iterations: int
    rescue_angle_deg: float
    rescue_angle_max_deg: float
    search_angle_deg: float

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"relaxation iterations must be >= 0, got {self.iterations}")
        if self.rescue_iterations < 0:
            raise ValueError(f"relaxation rescue iterations must be >= 0, got {self.rescue_iterations}")
        if not 0 < self.step <= 1:
            raise ValueError(f"relaxation step must be in (0, 1], got {self.step}")
        for name in (
            "feature_angle_deg",
            "guard_angle_deg",
            "rescue_angle_deg",
            "rescue_angle_max_deg",
            "search_angle_deg",
        ):
            if not 0 < getattr(self, name) < 180:
                raise ValueError(
                    f"relaxation {name.replace('_deg', '').replace('_', ' ')} "
                    f"must be in (0, 180) degrees, got {getattr(self, name)}"
                )
        if self.rescue_angle_max_deg < self.rescue_angle_deg:
            raise ValueError(
                f"relaxation rescue angle max ({self.rescue_angle_max_deg} deg) must be at least "
                f"the rescue angle ({self.rescue_angle_deg} deg)"
            )

    @classmethod
    def from_preset(cls, preset: Any) -> "RelaxParams":
        """The relaxation of a resolved preset: any object with the ``relax_iterations``,
        ``relax_step``, ``relax_feature_angle_deg``, ``relax_guard_angle_deg``,
        ``relax_rescue_iterations``, ``relax_rescue_angle_deg`` and
        ``relax_rescue_angle_max_deg`` attributes
        (:class:`spineflow.smoothing.params.VertebraParams`,
        :class:`spineflow.discs.conforming.DiscParams`)."""
        return cls(
            iterations=preset.relax_iterations,
            step=preset.relax_step,
            feature_angle_deg=preset.relax_feature_angle_deg,
            guard_angle_deg=preset.relax_guard_angle_deg,
            rescue_iterations=preset.relax_rescue_iterations,
            rescue_angle_deg=preset.relax_rescue_angle_deg,
            rescue_angle_max_deg=preset.relax_rescue_angle_max_deg,
            search_angle_deg=preset.relax_rescue_angle_deg,
        )

    def for_raw_surface(self, raw_vertices: np.ndarray, raw_faces: np.ndarray) -> "RelaxParams":
        """These parameters for one surface: its rescue angle the smallest triangle angle of
        its raw marching-cubes mesh (``raw_vertices`` (n, 3) world mm, ``raw_faces`` (m, 3)),
        clipped to ``[rescue_angle_deg, rescue_angle_max_deg]``.

        Raw triangles are as good as the voxels allow (30 deg on cubic voxels, 11.8 deg on
        1 x 1 x 3.3 mm ones) and relaxation keeps their connectivity, so rescuing faces up to
        a higher angle only pulls vertices off the rims.
        """
        raw_smallest = float(smallest_angles(raw_vertices, raw_faces).min(initial=180.0))
        angle = min(max(raw_smallest, self.rescue_angle_deg), self.rescue_angle_max_deg)
        return replace(self, rescue_angle_deg=angle)


def _kernels():
    """The compiled steps (:mod:`spineflow.smoothing._relax_kernels`), imported on first use:
    numba stays out of the jobs that only read the configuration."""
    from . import _relax_kernels

    return _relax_kernels


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors), where=length > 0)


def _per_vertex(faces: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum of per-face ``values`` (m,) or (m, k) over each vertex's faces, (n,) or (n, k)
    (as ``np.bincount`` over ``faces.ravel()`` adds them)."""
    columns = np.ascontiguousarray(values, dtype=np.float64).reshape(len(faces), -1)
    sums = _kernels().per_vertex_sums(np.ascontiguousarray(faces, dtype=np.int64), columns, n)
    return sums[:, 0] if values.ndim == 1 else sums


def motion_projectors(
    vertices: np.ndarray, faces: np.ndarray, feature_angle_deg: float, area_vectors: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex projector onto the directions it may slide in, from the normal tensor.

    Returns ``projectors`` (n, 3, 3) (tangent plane, ridge direction or zero, see the
    module docstring) and ``feature`` (n,) int8: 0 flat, 1 ridge, 2 corner.
    ``area_vectors``: ``face_normals(vertices, faces)`` if already computed.
    """
    n = len(vertices)
    area_vectors = face_normals(vertices, faces) if area_vectors is None else area_vectors
    doubled = np.linalg.norm(area_vectors, axis=1)
    unit = _unit(area_vectors)
    outer = (unit[:, :, None] * unit[:, None, :]).reshape(-1, 9) * doubled[:, None]
    tensor = _per_vertex(faces, outer, n).reshape(n, 3, 3)
    weight = _per_vertex(faces, doubled, n)
    tensor /= np.maximum(weight, 1e-300)[:, None, None]
    return _kernels().tensor_projectors(tensor, weight, np.tan(np.radians(feature_angle_deg) / 2.0) ** 2)


def border_lines(faces: np.ndarray, kind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Border line vertices and their two line neighbours.

    A line edge joins two vertices of one kind ``k`` and lies on a face whose third vertex
    has a smaller kind (so the larger kind's row is the line). Returns ``line`` (n,) bool
    (vertices on a line edge) and ``neighbours`` (n, 2) int: the two line neighbours of a
    line vertex with exactly two, -1 otherwise and on closed lines shorter than
    :data:`SHORTEST_SLIDING_LOOP` (such line vertices are held).
    """
    n = len(kind)
    kind = np.asarray(kind)
    edges = []
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        i, j, other = faces[:, a], faces[:, b], faces[:, c]
        keep = (kind[i] == kind[j]) & (kind[other] < kind[i])
        edges.append(np.column_stack([i[keep], j[keep]]))
    pairs = np.sort(np.concatenate(edges), axis=1)
    pairs = np.unique(pairs, axis=0) if len(pairs) else pairs.reshape(0, 2)
    line = np.zeros(n, dtype=bool)
    neighbours = np.full((n, 2), -1, dtype=np.int64)
    if not len(pairs):
        return line, neighbours
    line[pairs.ravel()] = True
    ends = np.concatenate([pairs, pairs[:, ::-1]])
    order = np.argsort(ends[:, 0], kind="stable")
    ends = ends[order]
    count = np.bincount(ends[:, 0], minlength=n)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    two = np.flatnonzero(count == 2)
    neighbours[two, 0] = ends[start[two], 1]
    neighbours[two, 1] = ends[start[two] + 1, 1]
    neighbours[_short_loops(pairs, count == 2, n)] = -1
    return line, neighbours


SHORTEST_SLIDING_LOOP = 6
"""Closed border lines of fewer vertices are held: sliding each vertex towards the middle of
its two line neighbours draws a loop of 3 together (a one-triangle patch island)."""


def _short_loops(pairs: np.ndarray, has_two: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: the vertices of closed border lines (every vertex with two line
    neighbours, ``has_two``) of fewer than :data:`SHORTEST_SLIDING_LOOP` vertices;
    ``pairs`` (k, 2) the line edges."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    on_line = np.zeros(n, dtype=bool)
    on_line[pairs.ravel()] = True
    size = np.bincount(component[on_line], minlength=component.max() + 1)
    open_end = np.bincount(component[on_line & ~has_two], minlength=len(size))
    return on_line & (size[component] < SHORTEST_SLIDING_LOOP) & (open_end[component] == 0)


def _angles(sines: np.ndarray) -> np.ndarray:
    """Smallest angles, degrees, from their sines (:func:`smallest_angles`' last step)."""
    return np.degrees(np.arcsin(np.clip(sines, 0.0, 1.0)))


def _incidence(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Faces grouped by vertex: ``(indptr (n + 1,), face_of (3 m,))``, the faces at vertex
    ``i`` being ``face_of[indptr[i]:indptr[i + 1]]`` in the order of their flat corner index
    (so a sum over them adds in ``np.bincount``'s order)."""
    order = np.argsort(faces.ravel(), kind="stable")
    indptr = np.concatenate([[0], np.cumsum(np.bincount(faces.ravel(), minlength=n))])
    return indptr.astype(np.int64), (order // 3).astype(np.int64)


@dataclass
class _Surface:
    """What the relaxation steps share: the faces (own and extra), their reference and raw
    normals, the reference surface to land on, and the state of every face at the current
    vertices (area vectors, turned bits, smallest-angle sines and angles), kept up to date by
    each step for the next (a face's state depends only on its three corners)."""

    faces: np.ndarray  # (m, 3) int64, own faces then extra faces
    indptr: np.ndarray  # incidence of ``faces`` (:func:`_incidence`)
    face_of: np.ndarray
    reference_normals: np.ndarray  # (m, 3)
    raw_normals: np.ndarray  # (m, 3), or (0, 3) without raw vertices
    face_unit_normals: np.ndarray  # (own m, 3) unit reference normals of the own faces
    vertex_normals: np.ndarray  # (n, 3) unit reference vertex normals
    guard: tuple[np.ndarray, np.ndarray, np.ndarray]  # guard faces, points, raw normals (maybe empty)
    spheres: np.ndarray = None  # (own m, 4) bounding spheres of the own faces (the reference surface)
    landed_face: np.ndarray = None  # (n,) int64 the own face each vertex last landed on
    stamp: np.ndarray = None  # (m + 1,) int64 scratch of the closest-point search
    normals: np.ndarray = None  # (m, 3) area vectors at the current vertices
    turned: np.ndarray = None  # (m,) uint8 turned bits
    sines: np.ndarray = None  # (m,) smallest-angle sines
    angles: np.ndarray = None  # (m,) smallest angles, degrees
    face_mark: np.ndarray = None  # (m,) bool scratch of the kernels
    vertex_mark: np.ndarray = None  # (n,) uint8 scratch of the kernels
    guard_indptr: np.ndarray = None  # incidence of the guard faces (:func:`_incidence`)
    guard_of: np.ndarray = None
    reverted: int = 0

    def measure(self, vertices: np.ndarray) -> None:
        """The state of every face at ``vertices``."""
        m = len(self.faces)
        self.normals = np.empty((m, 3))
        self.turned = np.empty(m, dtype=np.uint8)
        self.sines = np.empty(m)
        _kernels().face_states(
            vertices,
            self.faces,
            self.reference_normals,
            self.raw_normals,
            self.normals,
            self.turned,
            self.sines,
        )
        self.angles = _angles(self.sines)
        self.face_mark = np.zeros(m, dtype=bool)
        self.vertex_mark = np.zeros(len(vertices), dtype=np.uint8)

    def remeasure(self, vertices: np.ndarray, changed: np.ndarray) -> np.ndarray:
        """Update the state of the faces at the ``changed`` vertices; returns those faces."""
        check = _kernels().faces_at_states(
            vertices,
            self.faces,
            changed,
            self.indptr,
            self.face_of,
            self.face_mark,
            self.reference_normals,
            self.raw_normals,
            self.normals,
            self.turned,
            self.sines,
        )
        self.angles[check] = _angles(self.sines[check])
        return check

    def guard_incidence(self) -> tuple[np.ndarray, np.ndarray]:
        """Guard triangles grouped by this surface's corners (:func:`_incidence`; corners of
        the other mesh, numbered from n, have entries too), computed once."""
        if self.guard_indptr is None:
            guard_faces = self.guard[0]
            size = max(len(self.indptr) - 1, int(guard_faces.max(initial=-1)) + 1)
            self.guard_indptr, self.guard_of = _incidence(guard_faces, size)
        return self.guard_indptr, self.guard_of

    def start_landing(self, reference: np.ndarray, own_count: int) -> None:
        """Each vertex starts the closest-point search from its first own face."""
        if self.landed_face is None:
            self.landed_face = self.face_of[self.indptr[:-1]].astype(np.int64)
            self.stamp = np.zeros(len(self.faces) + 1, dtype=np.int64)
            self.spheres = _kernels().face_spheres(reference, self.faces, own_count)


def _iterate(
    current: np.ndarray,
    reference: np.ndarray,
    surface: _Surface,
    params: RelaxParams,
    free_index: np.ndarray,
    line_index: np.ndarray,
    line_neighbours: np.ndarray,
    prev_reference: np.ndarray,
    next_reference: np.ndarray,
    projectors: np.ndarray,
    moving: np.ndarray,
    query: np.ndarray | None = None,
) -> np.ndarray:
    """One relaxation step of the ``free_index`` and ``line_index`` vertices; returns the
    new vertices (n, 3) and leaves ``surface``'s face state at them. ``projectors``
    (n, 3, 3): the directions each free vertex may take; ``moving`` (n,) bool: the vertices
    this step may move; ``query`` (k, 3): where the free vertices step to before landing
    (default: towards their centroids)."""
    s, kernels = surface, _kernels()
    turned_before = s.turned.copy()
    floor = kernels.vertex_floor(s.angles, s.indptr, s.face_of, params.guard_angle_deg)
    guard_before = kernels.guard_turned(current, *s.guard)
    proposal = current.copy()
    if len(free_index):
        if query is None:
            query = kernels.free_queries(
                current, s.faces, s.normals, s.indptr, s.face_of, free_index, projectors, params.step
            )
        landed, on_face = kernels.closest_reference_points(
            query, free_index, reference, s.faces, s.spheres, s.indptr, s.face_of, s.landed_face, s.stamp
        )
        # a closest point on a face turned away from the vertex (a fold of the faired
        # surface) would move it to the other side: such a vertex stays put
        kernels.land_free(
            proposal, current, free_index, landed, on_face, s.face_unit_normals, s.vertex_normals
        )
    if len(line_index):
        kernels.line_moves(
            proposal,
            current,
            reference,
            line_index,
            line_neighbours,
            prev_reference,
            next_reference,
            params.step,
        )
    # undo moves that turn a face over, or lower a vertex's smallest angle below the guard
    # (where it was above, else below what it was), until none does
    changed = np.flatnonzero(moving)
    for _ in range(100):
        check = s.remeasure(proposal, changed)
        if not len(check):
            break
        changed = kernels.revert_round(
            proposal,
            current,
            s.faces,
            check,
            s.turned,
            turned_before,
            s.angles,
            floor,
            s.indptr,
            s.face_of,
            s.vertex_mark,
            *s.guard,
            guard_before,
        )
        if not len(changed):
            break
        s.reverted += len(changed)
    else:
        s.remeasure(proposal, changed)  # the faces at the last reverted vertices
    return proposal


def _poor_guard_corners(
    current: np.ndarray, guard: tuple[np.ndarray, np.ndarray, np.ndarray], rescue_angle_deg: float
) -> np.ndarray:
    """This surface's corners (indices below ``len(current)``) of the guard triangles whose
    smallest angle is below ``rescue_angle_deg`` at ``current`` (the other mesh's own
    corners at their guard points): two nodes of a patch border that came too close make
    a needle of the other mesh's triangle on them even where this surface's are fine."""
    guard_faces, guard_points, _ = guard
    if not len(guard_faces):
        return np.zeros(0, dtype=np.int64)
    points = np.concatenate([current, guard_points])
    poor = smallest_angles(points, guard_faces) < rescue_angle_deg
    corners = guard_faces[poor].ravel()
    return corners[corners < len(current)]


def _independent_groups(vertices: np.ndarray, surface: "_Surface") -> list[np.ndarray]:
    """The distinct ``vertices`` (k,) split into groups of which no two share a face of
    ``surface`` or a guard triangle (greedy colouring in their order), each the (j,) int64
    positions of its members in ``vertices``, ascending.

    A step undoes every moved corner of a face it made worse, so two rescued corners of one
    face moved together can each undo the other's good move; moved in turn, they cannot."""
    vertices = np.asarray(vertices, dtype=np.int64)
    colours = _kernels().independent_colours(
        vertices, surface.faces, surface.indptr, surface.face_of, surface.guard[0], *surface.guard_incidence()
    )
    return [np.flatnonzero(colours == c) for c in range(int(colours.max(initial=-1)) + 1)]


def _rescue_step(
    current: np.ndarray,
    reference: np.ndarray,
    surface: "_Surface",
    params: RelaxParams,
    group: np.ndarray,
    tangent_planes: np.ndarray,
    line_neighbours: np.ndarray,
    query: np.ndarray | None = None,
) -> np.ndarray:
    """One step of the ``group`` (k,) vertices alone, in their tangent planes (n, 3, 3)."""
    alone = np.zeros(len(current), dtype=bool)
    alone[group] = True
    return _iterate(
        current,
        reference,
        surface,
        params,
        group,
        np.zeros(0, dtype=np.int64),
        line_neighbours,
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        tangent_planes,
        alone,
        query,
    )


def _openings(
    surface: "_Surface", rescue_angle_deg: float, fixed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The movable corners (k,) of the faces below ``rescue_angle_deg`` or turned over, each
    with the worst such face it is a corner of (k,)."""
    poor = np.flatnonzero((surface.angles < rescue_angle_deg) | (surface.turned > 0))
    corners = surface.faces[poor].ravel()
    face = np.repeat(poor, 3)
    movable = ~fixed[corners]
    corners, face = corners[movable], face[movable]
    order = np.lexsort((surface.angles[face], corners))
    corners, face = corners[order], face[order]
    first = np.ones(len(corners), dtype=bool)
    first[1:] = corners[1:] != corners[:-1]
    return corners[first].astype(np.int64), face[first].astype(np.int64)


def _open_faces(
    current: np.ndarray,
    opened: np.ndarray,
    opened_face: np.ndarray,
    surface: "_Surface",
    params: RelaxParams,
    tangent_planes: np.ndarray,
    move_in_groups: Callable[..., np.ndarray],
) -> np.ndarray:
    """Open each face ``opened_face`` (k,) at its corner ``opened`` (k,): the corner steps to
    the height that gives the face the rescue angle; a corner whose step the guards undid
    (another of its faces would get too poor) tries a half and then a quarter of it."""
    tan_rescue = np.tan(np.radians(params.rescue_angle_deg))
    for fraction in (1.0, 0.5, 0.25):

        def queries(at: np.ndarray, in_group: np.ndarray, fraction: float = fraction) -> np.ndarray:
            corners = opened[in_group]
            full = _kernels().opening_queries(
                at,
                surface.faces,
                corners,
                opened_face[in_group],
                surface.vertex_normals,
                tangent_planes,
                tan_rescue,
            )
            return full if fraction == 1.0 else at[corners] + fraction * (full - at[corners])

        before = current[opened]
        current = move_in_groups(current, opened, queries)
        still_poor = surface.angles[opened_face] < params.rescue_angle_deg
        undone = (current[opened] == before).all(axis=1) & still_poor
        opened, opened_face = opened[undone], opened_face[undone]
        if not len(opened):
            break
    return current


SEARCH_DIRECTIONS = 12  # candidate directions per vertex in its tangent plane
SEARCH_FRACTIONS = (1.0, 0.5, 0.25)  # of half the vertex's mean edge: the candidate steps


def _poor_corners(surface: "_Surface", angle_deg: float, fixed: np.ndarray) -> np.ndarray:
    """The movable corners (k,) int64 of the faces whose smallest angle is below ``angle_deg``."""
    corners = np.unique(surface.faces[surface.angles < angle_deg].ravel())
    return corners[~fixed[corners]].astype(np.int64)


def _gather(indptr: np.ndarray, items: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The entries ``items[indptr[v]:indptr[v + 1]]`` of each of ``vertices`` (k,),
    concatenated (j,), and how many each vertex has (k,)."""
    starts, stops = indptr[vertices], indptr[vertices + 1]
    counts = stops - starts
    ends = counts.cumsum()
    total = int(ends[-1]) if len(ends) else 0
    return items[np.repeat(starts - (ends - counts), counts) + np.arange(total)], counts


def _vertex_worst_angles(surface: "_Surface", vertices: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(k,) the smallest angle (degrees) over the faces and the guard triangles (the other
    mesh's triangles, at ``current`` (n, 3)) of each of ``vertices`` (k,)."""
    faces, counts = _gather(surface.indptr, surface.face_of, vertices)
    worst = np.minimum.reduceat(surface.angles[faces], counts.cumsum() - counts)
    guard_faces, guard_points, _ = surface.guard
    at, counts = _gather(*surface.guard_incidence(), vertices)
    if len(at):
        angles = smallest_angles(np.concatenate([current, guard_points]), guard_faces[at])
        np.minimum.at(worst, np.repeat(np.arange(len(vertices)), counts), angles)
    return worst


def _mean_edges(current: np.ndarray, surface: "_Surface", vertices: np.ndarray) -> np.ndarray:
    """(k,) mean length (mm) of the edges at each of ``vertices`` (k,) over its faces."""
    faces, counts = _gather(surface.indptr, surface.face_of, vertices)
    owner = np.repeat(vertices, counts)
    lengths = np.linalg.norm(current[surface.faces[faces]] - current[owner][:, None], axis=2).sum(axis=1)
    return np.add.reduceat(lengths, counts.cumsum() - counts) / (2.0 * counts)


class _LocalCrossings:
    """Which moved vertices have a face that crosses another face near it.

    ``faces`` (m, 3) are the faces no move may make cross (as :func:`_undo_crossings` tests
    them); the faces tested for a vertex are those of its two rings of faces (a step folds a
    face over its neighbours; a crossing farther away is left to the crossing undo)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.faces = faces
        self.reach = 2.0 * _kernels().largest_corner_distance(vertices, faces)
        self.indptr, self.face_of = _incidence(faces, len(vertices))

    def __call__(self, vertices: np.ndarray, group: np.ndarray) -> np.ndarray:
        """(k,) bool: which of ``group`` (k,) are corners of a face crossing another at
        ``vertices`` (n, 3)."""
        first_ring, _ = _gather(self.indptr, self.face_of, group)
        second_ring, _ = _gather(self.indptr, self.face_of, np.unique(self.faces[first_ring]))
        local = self.faces[np.unique(second_ring)]
        at_group = np.zeros(len(vertices), dtype=bool)
        at_group[group] = True
        crossing = _kernels().crossing_faces(vertices, local, at_group[local].any(axis=1), self.reach)
        bad = np.zeros(len(vertices), dtype=bool)
        bad[local[crossing].ravel()] = True
        return bad[group]

    def new(self, before: np.ndarray, after: np.ndarray, group: np.ndarray) -> np.ndarray:
        """(k,) bool: which of ``group`` (k,) are corners of a face crossing another at
        ``after`` (n, 3) but at none at ``before``."""
        crossing = self(after, group)
        if crossing.any():
            crossing[crossing] = ~self(before, group[crossing])
        return crossing


def _search_faces(
    current: np.ndarray,
    surface: "_Surface",
    params: RelaxParams,
    fixed: np.ndarray,
    step_group: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    crossings: "_LocalCrossings",
) -> tuple[np.ndarray, np.ndarray]:
    """Last resort for faces still below ``rescue_angle_deg`` and ``search_angle_deg``: each
    movable corner tries :data:`SEARCH_DIRECTIONS` directions in its tangent plane at the
    steps :data:`SEARCH_FRACTIONS` of half its mean edge (world mm), each landed and guarded as a
    rescue step (``step_group(vertices, group, query points)``), and keeps a move only where
    its worst face or guard triangle gets better and ``crossings``
    (:meth:`_LocalCrossings.new`) finds none of its faces crossing another that did not
    before (a move on a fold can improve its angles by folding further; undone later, it
    would take the group's good moves with it).
    Returns the vertices (n, 3) and the corners (k,) moved."""
    searched = np.zeros(len(current), dtype=bool)
    normals = surface.vertex_normals
    limit = min(params.rescue_angle_deg, params.search_angle_deg)
    for f_index, fraction in enumerate(SEARCH_FRACTIONS):
        corners = _poor_corners(surface, limit, fixed)
        if not len(corners):
            break
        helper = np.eye(3)[np.argmin(np.abs(normals[corners]), axis=1)]
        first = _unit(cross_rows(normals[corners], helper))
        second = cross_rows(normals[corners], first)
        reach = 0.5 * fraction * _mean_edges(current, surface, corners)
        groups = _independent_groups(corners, surface)
        for k in range(SEARCH_DIRECTIONS):
            theta = 2.0 * np.pi * (k + 0.5 * f_index) / SEARCH_DIRECTIONS
            direction = np.cos(theta) * first + np.sin(theta) * second
            for members in groups:
                worst = _vertex_worst_angles(surface, corners[members], current)
                members = members[worst < limit]
                if not len(members):
                    continue
                group, worst = corners[members], worst[worst < limit]
                before = current[group].copy()
                previous = current
                current = step_group(current, group, before + reach[members, None] * direction[members])
                kept = _vertex_worst_angles(surface, group, current) > worst + 1e-3
                if kept.any():
                    kept[kept] = ~crossings.new(previous, current, group[kept])
                if not kept.all():
                    current[group[~kept]] = before[~kept]
                    surface.remeasure(current, group[~kept])
                searched[group[kept]] = True
    return current, np.flatnonzero(searched)


def _with_assembled_faces(faces: np.ndarray, extra_faces: np.ndarray, n: int) -> np.ndarray:
    """``faces`` (m, 3) and the faces (k, 3) the FE assembly's edge flips make where the
    other mesh's ``extra_faces`` replace some of them
    (:func:`spineflow.geometry.topology.flip_edges_to_contain`, as
    :func:`spineflow.fe.assembly.conform_pair` does it to a vertebra): the faces no move may
    make cross each other. The two triangulations of one flipped quad share two corners,
    so they never count as crossing each other."""
    # a flip only touches faces with two corners on its target (so both of its quad's apexes,
    # and any face already on the new diagonal): the faces on two extra-face corners suffice
    near = faces[np.isin(faces, extra_faces).sum(axis=1) >= 2]
    assembled, _, _ = flip_edges_to_contain(near, extra_faces, n)
    new = ~in_sorted(face_keys(assembled, n), np.sort(face_keys(near, n)))
    return np.concatenate([faces, assembled[new]]) if new.any() else faces


def _undo_crossings(
    current: np.ndarray,
    before: np.ndarray,
    faces: np.ndarray,
    moved: np.ndarray,
    retry: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    rounds: int = 5,
) -> np.ndarray:
    """Reset ``moved`` vertices (n,) bool of faces that cross another face of the surface
    to their ``before`` positions, until no face at a moved vertex crosses another.

    With ``retry(vertices, reset, targets)``, the first two rounds move the reset vertices
    (k,) again, a half and then a quarter of the way to where they were (``targets``
    (k, 3)), each move landed and guarded as a relaxation step; later rounds only reset.
    Only pairs of faces whose centroids are at most twice the largest centroid-to-corner
    distance (at the start) apart are tested: faces farther apart cannot meet."""
    kernels = _kernels()
    current = current.copy()
    reach = 2.0 * kernels.largest_corner_distance(current, faces)
    near = moved[faces].any(axis=1)
    if not near.any():
        return current
    for round_ in range(rounds):
        crossing = kernels.crossing_faces(current, faces, near, reach)
        if not crossing.any():
            break
        reset = np.unique(faces[crossing])
        reset = reset[moved[reset]]
        if not len(reset):
            break
        moved_to = current[reset]
        current[reset] = before[reset]
        if retry is not None and round_ < 2:
            current = retry(current, reset, before[reset] + 0.5 ** (round_ + 1) * (moved_to - before[reset]))
    return current


def _undo_new_crossings(
    current: np.ndarray, reference: np.ndarray, faces: np.ndarray, moved: np.ndarray, rounds: int = 5
) -> np.ndarray:
    """``current`` (n, 3) with the ``moved`` (n,) bool corners of faces (m, 3) that cross
    another face put back at their ``reference`` positions, until no face at a reset vertex
    crosses another (at most ``rounds`` times). The whole surface is searched first, as the
    QC searches it (:func:`spineflow.geometry._kernels.crossing_candidate_pairs`, then the
    exact test), then only the faces at the vertices reset."""
    from ..geometry.intersection import crossing_faces_mask

    crossing = crossing_faces_mask(current, faces)
    if not crossing.any():
        return current
    current = current.copy()
    reach = 2.0 * _kernels().largest_corner_distance(current, faces)
    for _ in range(rounds):
        reset = np.unique(faces[crossing])
        reset = reset[moved[reset] & (current[reset] != reference[reset]).any(axis=1)]
        if not len(reset):
            break
        current[reset] = reference[reset]
        at_reset = np.zeros(len(current), dtype=bool)
        at_reset[reset] = True
        crossing = _kernels().crossing_faces(current, faces, at_reset[faces].any(axis=1), reach)
        if not crossing.any():
            break
    return current


def relax_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    kind: np.ndarray | None,
    params: RelaxParams,
    fixed: np.ndarray | None = None,
    raw_vertices: np.ndarray | None = None,
    guard_triangles: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    extra_faces: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Tangential relaxation of a closed surface on itself (see the module docstring).

    Parameters
    ----------
    vertices : (n, 3) float64 the smoothed (reference) surface, world mm.
    faces : (m, 3) int triangles, outward.
    kind : (n,) int region of each vertex (e.g. ``outside_label``); None: one region.
    params : :class:`RelaxParams` (e.g. :meth:`RelaxParams.from_preset` of a resolved preset).
    fixed : (n,) bool vertices kept bit-identical.
    raw_vertices : (n, 3) the raw positions; when given, no face may turn over against
        its raw normal either.
    guard_triangles : ``(corners (k, 3) int, points (p, 3), raw normals (k, 3))``:
        triangles of another mesh that no move may turn over against their raw normal;
        corner ``i < n`` is vertex ``i`` of this surface, ``n + j`` is the fixed point
        ``j`` (e.g. a disc's triangles at the shared patch border, its own corners at
        their raw positions).
    extra_faces : (k, 3) int triangles over this surface's vertices that another mesh has
        instead of some of ``faces`` (oriented as ``faces``): they are relaxed as if they
        were faces too (centroid, no turning over, smallest angles), e.g. a disc's own
        triangulation of part of the shared patch.

    Returns
    -------
    vertices : (n, 3) float64 relaxed vertices, world mm, on the reference surface.
    info : ``relax_iterations``, ``relax_rescue_angle_deg`` (``params.rescue_angle_deg``),
        ``relax_line_vertices``, ``relax_ridge_vertices``,
        ``relax_held_vertices`` (corners, junctions and ``fixed``),
        ``relax_reverted_moves`` (vertex moves undone against a flip, summed over the
        iterations), ``relax_mean_move_mm``, ``relax_max_move_mm``.
    """
    reference = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    n = len(reference)
    kind = np.zeros(n, dtype=np.int64) if kind is None else np.asarray(kind, dtype=np.int64)
    fixed = np.zeros(n, dtype=bool) if fixed is None else np.asarray(fixed, dtype=bool)
    info: dict[str, Any] = {
        "relax_iterations": params.iterations,
        "relax_rescue_angle_deg": params.rescue_angle_deg,
    }
    if params.iterations == 0 or n == 0 or len(faces) == 0:
        info.update(
            relax_line_vertices=0,
            relax_ridge_vertices=0,
            relax_held_vertices=0,
            relax_reverted_moves=0,
            relax_mean_move_mm=0.0,
            relax_max_move_mm=0.0,
        )
        return reference.copy(), info
    area_vectors = face_normals(reference, faces)
    projectors, feature = motion_projectors(reference, faces, params.feature_angle_deg, area_vectors)
    line, line_neighbours = border_lines(faces, kind)
    on_line = line & (line_neighbours[:, 0] >= 0)
    held = fixed | (line & ~on_line) | (feature == 2)
    sliding = on_line & ~held
    free = ~held & ~line
    free_index = np.flatnonzero(free)
    line_index = np.flatnonzero(sliding)
    moving = free | sliding
    # reference surface normal at each face: the mean of its corners' vertex normals
    reference_vertex_normals = _unit(_per_vertex(faces, area_vectors, n))
    reference_normals = _unit(reference_vertex_normals[faces].sum(axis=1))
    raw_normals = (
        np.zeros((0, 3))
        if raw_vertices is None
        else face_normals(np.asarray(raw_vertices, dtype=np.float64), faces)
    )
    prev_reference = np.ascontiguousarray(reference[line_neighbours[line_index, 0]])
    next_reference = np.ascontiguousarray(reference[line_neighbours[line_index, 1]])
    own_faces = faces
    crossing_test_faces = own_faces
    if extra_faces is not None and len(extra_faces):
        extra_faces = np.asarray(extra_faces, dtype=np.int64)
        crossing_test_faces = _with_assembled_faces(own_faces, extra_faces, n)
        reference_normals = np.concatenate(
            [reference_normals, _unit(reference_vertex_normals[extra_faces].sum(axis=1))]
        )
        if raw_vertices is not None:
            raw_normals = np.concatenate(
                [raw_normals, face_normals(np.asarray(raw_vertices, dtype=np.float64), extra_faces)]
            )
        faces = np.concatenate([faces, extra_faces])
    if guard_triangles is None:
        guard = (np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    else:
        guard = (
            np.ascontiguousarray(guard_triangles[0], dtype=np.int64),
            np.ascontiguousarray(guard_triangles[1], dtype=np.float64),
            np.ascontiguousarray(guard_triangles[2], dtype=np.float64),
        )
    surface = _Surface(
        faces,
        *_incidence(faces, n),
        np.ascontiguousarray(reference_normals),
        np.ascontiguousarray(raw_normals, dtype=np.float64),
        _unit(area_vectors),
        reference_vertex_normals,
        guard,
    )
    surface.start_landing(reference, len(own_faces))
    current = reference.copy()
    surface.measure(current)
    for _ in range(params.iterations):
        current = _iterate(
            current,
            reference,
            surface,
            params,
            free_index,
            line_index,
            line_neighbours,
            prev_reference,
            next_reference,
            projectors,
            moving,
        )
    undone = _undo_new_crossings(current, reference, crossing_test_faces, moving)
    if undone is not current:
        surface.remeasure(undone, np.flatnonzero((undone != current).any(axis=1)))
        current = undone
    rescued = np.zeros(n, dtype=bool)
    before_rescue = current.copy()
    tangent_planes = None

    @functools.cache
    def crossings() -> _LocalCrossings:  # built when the first rescue step needs it
        return _LocalCrossings(current, crossing_test_faces)

    def move_in_groups(
        at: np.ndarray,
        vertices: np.ndarray,
        queries: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    ) -> np.ndarray:
        """Rescue steps of ``vertices`` (k,), one independent group after the other; each
        group's query points ``queries(at, in_group)`` (default: towards centroids). A
        vertex whose step makes one of its faces cross another face (that did not before)
        goes back: the steps widen a triangle by folding it over its neighbours too, and the
        crossing undo after the rescue then took whole groups back to the faired surface."""
        for in_group in _independent_groups(vertices, surface):
            query = None if queries is None else queries(at, in_group)
            group = vertices[in_group]
            stepped = _rescue_step(
                at, reference, surface, params, group, tangent_planes, line_neighbours, query
            )
            moved = group[(stepped[group] != at[group]).any(axis=1)]
            if len(moved):
                folded = crossings().new(at, stepped, moved)
                if folded.any():
                    stepped[moved[folded]] = at[moved[folded]]
                    surface.remeasure(stepped, moved[folded])
            at = stepped
        return at

    for _ in range(params.rescue_iterations):
        # faces still poor or turned over: their corners (other than ``fixed``) may leave
        # lines and ridges, in the tangent plane
        poor = (surface.angles < params.rescue_angle_deg) | (surface.turned > 0)
        corners = np.zeros(n, dtype=bool)
        corners[faces[poor].ravel()] = True
        corners[_poor_guard_corners(current, guard, params.rescue_angle_deg)] = True
        corners &= ~fixed
        if not corners.any():
            break
        rescued |= corners
        if tangent_planes is None:
            tangent_planes = (
                np.eye(3)[None] - reference_vertex_normals[:, :, None] * reference_vertex_normals[:, None, :]
            )
        current = move_in_groups(current, np.flatnonzero(corners))
        # a face still poor is opened at its movable corners: each moves away from the
        # line through the other two (a centroid step can leave a corner on that line)
        opened, opened_face = _openings(surface, params.rescue_angle_deg, fixed)
        rescued[opened] = True
        current = _open_faces(current, opened, opened_face, surface, params, tangent_planes, move_in_groups)
    if params.rescue_iterations and tangent_planes is not None:

        def step_group(at: np.ndarray, group: np.ndarray, query: np.ndarray) -> np.ndarray:
            return _rescue_step(at, reference, surface, params, group, tangent_planes, line_neighbours, query)

        before_search = current.copy()
        current, searched = _search_faces(current, surface, params, fixed, step_group, crossings())
        if len(searched):
            # a searched move whose faces cross another face is undone here, so the crossing
            # undo below resets no rescued vertex for it
            moved = np.zeros(n, dtype=bool)
            moved[searched] = True
            current = _undo_crossings(current, before_search, crossing_test_faces, moved)
            surface.remeasure(current, searched)
            rescued[searched] = True
    if rescued.any():

        def retry(vertices: np.ndarray, reset: np.ndarray, targets: np.ndarray) -> np.ndarray:
            surface.remeasure(vertices, reset)
            return move_in_groups(vertices, reset, lambda at, in_group: targets[in_group])

        current = _undo_crossings(current, before_rescue, crossing_test_faces, rescued, retry)
    moving = moving | rescued
    current[~moving] = reference[~moving]
    distance = np.linalg.norm(current - reference, axis=1)
    info.update(
        relax_line_vertices=int(line.sum()),
        relax_ridge_vertices=int((feature == 1).sum()),
        relax_held_vertices=int(held.sum()),
        relax_reverted_moves=int(surface.reverted),
        relax_mean_move_mm=float(distance.mean()),
        relax_max_move_mm=float(distance.max()),
    )
    return current, info


__all__ = ["RelaxParams", "relax_surface", "motion_projectors", "border_lines", "smallest_angles"]
