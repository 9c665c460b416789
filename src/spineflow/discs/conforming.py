"""Adaptive disc smoothing with exact shared nodes at the vertebra-disc interface.

Two methods, chosen by :class:`DiscParams` ``method``:

``paper`` (the paper's section 2.2, preset ``paper``)
    Taubin (0.5, -0.53) on the whole disc, 5 % dilation about the vertex centroid,
    interface vertices = disc vertices within the level's threshold (Table 2) of a smoothed
    adjacent vertebra surface, each moved onto its nearest vertebra vertex (several disc
    vertices may land on one vertebra vertex: the paper's failure, reproduced), then a Taubin
    post-pass with the snapped vertices pinned.

``conforming`` (preset ``default``)
    Marching cubes of two touching masks puts a disc vertex and a vertebra vertex at the
    same voxel-edge midpoint for every voxel face they share, so the raw contact vertices
    correspond one-to-one and bit-identically to raw vertebra vertices. Each such disc
    vertex takes the smoothed position of its vertebra vertex (smoothing keeps vertebra
    vertex order), is pinned, and only the other disc vertices are Taubin-smoothed, each
    kept within ``max_displacement_voxels`` of its raw position along every voxel axis. No
    dilation. The meshing stage has given the raw disc the vertebra's triangulation of their
    shared voxel faces (:mod:`spineflow.meshing.contact_faces`), removing disc cube-centre
    vertices with no vertebra vertex; a contact vertex without a partner left after it
    (``outside_label`` names the vertebra, but it is a cube-centre vertex of an ambiguous
    cube that could not be swapped, or meshing ran without ``conform_disc_contacts``) is put
    on the vertebra surface and pinned. Free disc
    vertices that end inside a vertebra by more than half the tolerance are projected onto
    its surface and pinned, and the free vertices are smoothed again, for ``repair_rounds``
    rounds; after the last round any offender left is projected without further smoothing.
    Then the free corners of any flipped or zero-area face are moved back toward their raw
    position (then, if that is not enough, toward their neighbours' mean) until the face
    is valid. Finally (``conform_faces``) the disc takes the vertebra's own triangles where
    the two triangulations of the shared patch differ (:func:`conform_contact_faces`), and
    (``relax_iterations``) the disc's own vertices are relaxed tangentially for better
    triangles (:mod:`spineflow.smoothing.relaxation`), the shared nodes held: they already
    are the vertebra's relaxed nodes.

Measured (``benchmarks/disc_interface.py --seeds 0 1 2``, phantoms at 1 x 1 x 3.3 mm and
1.5 mm, 18 discs, and the TPTBox MRI sample; ``benchmarks/results/disc_interface_3seeds.csv``):
the default shares every contact vertex except one without a vertebra vertex in one disc
(put on the vertebra surface), no disc vertex inside a vertebra, no zero-area or
flipped face, smallest angle 10.2 deg, volume -2.1 % to -0.2 % of the truth (raw -2.0 % to
+0.4 %), symmetric mean distance to the true disc surface 0.14-0.19 mm (raw 0.25-0.31 mm).
The paper preset: 71-90 % shared, gaps up to 2.7 mm, up to 91 vertices inside a vertebra by up
to 1.5 mm (404 on TPTBox), up to 108 collapsed vertex pairs and 208 zero-area faces, volume
+13.5 % to +16.2 %, distance 0.52-0.70 mm.

Vertex order never changes, so disc vertex ``i`` is raw disc vertex ``i`` and per-vertex
properties of the raw mesh carry over; faces change only where ``conform_faces`` swaps in
the vertebra's contact triangles, and vertices it needs from the vertebra are appended.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry.coincidence import exact_matches
from ..geometry.distance import SurfaceIndex, closest_points, in_box, inside_depth, surface_distance
from ..geometry.intersection import crossing_faces_mask
from ..geometry.measures import face_areas, face_normals, turned_or_degenerate_mask, zero_area_mask
from ..geometry.topology import vertex_adjacency
from ..io.atomic import atomic_file
from ..io.labels import disc_neighbours
from ..io.ply import SurfaceMesh
from ..levels import contact_threshold_mm
from ..meshing.contact_faces import swap_contact_faces
from ..smoothing.kernels import taubin_smooth, uniform_laplacian
from ..smoothing.fan_search import not_deeper_than, voxel_box, widen_fans, widen_needles
from ..smoothing.relaxation import RelaxParams, relax_surface

METHODS = ("paper", "conforming")


@dataclass(frozen=True)
class DiscParams:
    """Parameters of adaptive disc smoothing (lengths in mm), resolved from the config.

    Attributes
    ----------
    method : ``'paper'`` or ``'conforming'`` (see the module docstring).
    taubin_lambda, taubin_mu : Taubin factors (uniform weights) of both passes.
    iterations : Taubin iterations of the main pass (whole disc for ``paper``; the
        non-interface vertices for ``conforming``).
    dilation : linear scale-up about the vertex centroid after the main pass (0.05 = 5 %).
    post_iterations : ``paper`` only: Taubin iterations after snapping, snapped vertices pinned.
    max_displacement_voxels : ``conforming`` only: bound on each free vertex's displacement
        from its raw position along every voxel axis, in voxels (None: unbounded).
    penetration_tolerance : depth in mm inside a vertebra that counts as penetration.
    repair_rounds : ``conforming`` only: project-and-resmooth rounds against penetration.
    unfold_steps : ``conforming`` only: steps of undoing flipped or zero-area faces (the
        first half move their free corners halfway back to raw, the rest take local
        Laplace steps; :func:`_unfold`).
    conform_faces : ``conforming`` only: where the disc's contact triangles differ from the
        vertebra's (about 0.5 % of them, from marching-cubes ambiguities), take the
        vertebra's triangles, appending its cube-centre vertices to the disc, so both
        meshes have the same nodes and the same triangles on the contact patch.
    relax_iterations, relax_step, relax_feature_angle_deg, relax_guard_angle_deg,
    relax_rescue_iterations, relax_rescue_angle_deg, relax_rescue_angle_max_deg :
        ``conforming`` only: the
        triangle-quality step (:func:`spineflow.smoothing.relaxation.relax_surface`, its
        :class:`~spineflow.smoothing.relaxation.RelaxParams`) on the disc's own vertices, last;
        the shared nodes (already relaxed on the vertebra) and
        the vertices put on a vertebra surface are held. ``relax_iterations`` 0: off.
    relax_needle_angle_deg : ``conforming`` with the quality step only: after it, the free
        corners of triangles below this angle (degrees), turned over or folded flat, move on
        the disc's smoothed surface to widen them, and where that is not enough within
        ``max_displacement_voxels`` of raw (:func:`widen_free_needles`; 0: off).
    contact_threshold_table : the config's ``contact_threshold_mm`` level table, as
        ((first label, last label, mm), ...) rows; :meth:`threshold` reads it.
    """

    method: str
    taubin_lambda: float
    taubin_mu: float
    iterations: int
    dilation: float
    post_iterations: int
    max_displacement_voxels: float | None
    penetration_tolerance: float
    repair_rounds: int
    unfold_steps: int
    conform_faces: bool
    relax_iterations: int
    relax_step: float
    relax_feature_angle_deg: float
    relax_guard_angle_deg: float
    relax_rescue_iterations: int
    relax_rescue_angle_deg: float
    relax_rescue_angle_max_deg: float
    relax_needle_angle_deg: float
    contact_threshold_table: tuple[tuple[int, int, float], ...]

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"disc method must be one of {METHODS}, got {self.method!r}")
        if not self.taubin_lambda > 0 or not self.taubin_mu < -self.taubin_lambda:
            raise ValueError("Taubin needs lambda > 0 and mu < -lambda")
        if min(self.iterations, self.post_iterations, self.repair_rounds, self.unfold_steps) < 0:
            raise ValueError("iterations and rounds must be >= 0")
        if self.dilation <= -1:
            raise ValueError("dilation must be > -1")
        RelaxParams.from_preset(self)

    def threshold(self, vertebra_label: int) -> float:
        """Contact distance threshold in mm for ``vertebra_label``."""
        rows = [
            {"labels": [first, last], "value": value} for first, last, value in self.contact_threshold_table
        ]
        return contact_threshold_mm(rows, vertebra_label)

    @classmethod
    def from_config(cls, config: Mapping, preset: str | None = None) -> "DiscParams":
        """``DiscParams`` of the ``discs:`` section's preset (or ``preset``) with the
        section's optional ``overrides`` on top, and the config's ``contact_threshold_mm``.

        ``config`` is the workflow config (:func:`spineflow.config.workflow_config`);
        nothing is merged with defaults here.
        """
        section = config["discs"]
        name = section.get("preset") if preset is None else preset
        presets = section.get("presets") or {}
        if name not in presets:
            raise ValueError(f"discs: unknown preset {name!r} (known: {', '.join(sorted(presets))})")
        values = {**presets[name], **(section.get("overrides") or {})}
        missing = set(_PRESET_KEYS) - set(values)
        if missing:
            raise ValueError(f"discs.presets.{name}: missing parameter(s) {sorted(missing)}")
        table = tuple(
            (int(row["labels"][0]), int(row["labels"][1]), float(row["value"]))
            for row in config["contact_threshold_mm"]
        )
        return cls(**values, contact_threshold_table=table)


_PRESET_SCHEMA = {
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "method": {"enum": list(METHODS)},
        "taubin_lambda": {"type": "number", "exclusiveMinimum": 0, "maximum": 1},
        "taubin_mu": {"type": "number", "minimum": -2, "exclusiveMaximum": 0},
        "iterations": {"type": "integer", "minimum": 0, "maximum": 10000},
        "dilation": {"type": "number", "minimum": 0, "maximum": 1},
        "post_iterations": {"type": "integer", "minimum": 0, "maximum": 10000},
        "max_displacement_voxels": {"type": ["number", "null"], "exclusiveMinimum": 0, "maximum": 10},
        "penetration_tolerance": {"type": "number", "minimum": 0, "maximum": 10},
        "repair_rounds": {"type": "integer", "minimum": 0, "maximum": 100},
        "unfold_steps": {"type": "integer", "minimum": 0, "maximum": 10000},
        "conform_faces": {"type": "boolean"},
        "relax_iterations": {"type": "integer", "minimum": 0},
        "relax_step": {"type": "number", "exclusiveMinimum": 0, "maximum": 1},
        "relax_feature_angle_deg": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 180},
        "relax_guard_angle_deg": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 180},
        "relax_rescue_iterations": {"type": "integer", "minimum": 0},
        "relax_rescue_angle_deg": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 180},
        "relax_rescue_angle_max_deg": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 180},
        "relax_needle_angle_deg": {"type": "number", "minimum": 0, "exclusiveMaximum": 60},
    },
}
_PRESET_KEYS = tuple(_PRESET_SCHEMA["properties"])

DISC_CONFIG_SCHEMA: dict = {
    "type": "object",
    "additionalProperties": False,
    "required": ["preset", "presets"],
    "properties": {
        "preset": {"type": "string"},
        "presets": {
            "type": "object",
            "additionalProperties": {**_PRESET_SCHEMA, "required": list(_PRESET_KEYS)},
        },
        "overrides": _PRESET_SCHEMA,
    },
}


@dataclass
class InterfaceRecord:
    """Which disc vertex equals which smoothed vertebra vertex (exactly equal coordinates).

    Attributes
    ----------
    disc_label, vertebra_label : the pair, e.g. 120 and 20.
    disc_vertex : (k,) int64 indices into the smoothed disc mesh.
    vertebra_vertex : (k,) int64 indices into the smoothed vertebra mesh, with
        ``disc.vertices[disc_vertex] == vertebra.vertices[vertebra_vertex]`` exactly.
    coordinates : (k, 3) float64 world mm of the shared nodes.
    """

    disc_label: int
    vertebra_label: int
    disc_vertex: np.ndarray
    vertebra_vertex: np.ndarray
    coordinates: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __len__(self) -> int:
        return len(self.disc_vertex)


INTERFACE_COLUMNS = ("disc_label", "vertebra_label", "disc_vertex", "vertebra_vertex", "x", "y", "z")


def write_interface(path: str | os.PathLike, record: InterfaceRecord) -> None:
    """Write one interface record as CSV, atomically (temporary name, then ``os.replace``).

    Format: a header row ``disc_label,vertebra_label,disc_vertex,vertebra_vertex,x,y,z``,
    then one row per shared node: the two labels, the 0-based vertex index in the disc PLY
    and in the vertebra PLY (``meshes/smoothed/``), and the node's world coordinates in mm
    printed with 17 significant digits, so they parse back to the exact float64 values.
    A pair without shared nodes gives a header-only file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    xyz = np.asarray(record.coordinates, dtype=np.float64).reshape(-1, 3)
    # %r of a Python float is its shortest repr, which parses back to the same float64
    row = f"{int(record.disc_label)},{int(record.vertebra_label)},%d,%d,%r,%r,%r\n"
    values = itertools.chain.from_iterable(
        zip(
            np.asarray(record.disc_vertex, dtype=np.int64).tolist(),
            np.asarray(record.vertebra_vertex, dtype=np.int64).tolist(),
            *xyz.T.tolist(),
        )
    )
    with atomic_file(path) as temporary, open(temporary, "w", encoding="ascii") as handle:
        handle.write(",".join(INTERFACE_COLUMNS) + "\n")
        handle.write(row * len(record) % tuple(values))


def read_interface(path: str | os.PathLike) -> InterfaceRecord:
    """Read a CSV written by :func:`write_interface` (labels from its rows, or its name)."""
    path = Path(path)
    with open(path, encoding="ascii") as handle:
        header = handle.readline().strip().split(",")
        rows = [line.strip().split(",") for line in handle if line.strip()]
    if tuple(header) != INTERFACE_COLUMNS:
        raise ValueError(f"{path}: not an interface record (header {header})")
    if not rows:
        empty = np.zeros(0, dtype=np.int64)
        return InterfaceRecord(-1, -1, empty, empty.copy(), np.zeros((0, 3)))
    ints = np.array([[int(v) for v in row[:4]] for row in rows], dtype=np.int64)
    xyz = np.array([[float(v) for v in row[4:]] for row in rows], dtype=np.float64)
    return InterfaceRecord(int(ints[0, 0]), int(ints[0, 1]), ints[:, 2], ints[:, 3], xyz)


def _bounded_taubin(
    vertices: np.ndarray,
    raw: np.ndarray,
    average,
    params: DiscParams,
    movable: np.ndarray,
    affine: np.ndarray | None,
) -> np.ndarray:
    """Taubin on ``movable`` vertices, each iteration clamped to the raw voxel box."""
    if params.max_displacement_voxels is None or affine is None:
        return taubin_smooth(
            vertices, average, params.taubin_lambda, params.taubin_mu, params.iterations, movable
        )
    to_voxel = np.linalg.inv(affine[:3, :3])
    raw_voxel = raw @ to_voxel.T
    bound = params.max_displacement_voxels
    smoothed = np.array(vertices, dtype=np.float64, copy=True)
    index = np.flatnonzero(movable)
    low, high = raw_voxel[index] - bound, raw_voxel[index] + bound
    # the operator's movable rows only: the same sums as taubin_smooth's, on fewer rows
    average_movable = average[index]
    current = smoothed[index]
    for _ in range(params.iterations):
        for factor in (params.taubin_lambda, params.taubin_mu):
            current = current + factor * (average_movable @ smoothed - current)
            smoothed[index] = current
        current = np.clip(current @ to_voxel.T, low, high) @ affine[:3, :3].T
        smoothed[index] = current
    return smoothed


def _conforming(raw: SurfaceMesh, disc_label: int, vertebrae, indexes, params, affine, info):
    n = len(raw.vertices)
    outside = raw.vertex_data.get("outside_label", np.zeros(n, dtype=np.int32))
    positions = raw.vertices.copy()
    pinned = np.zeros(n, dtype=bool)
    owner = np.zeros(n, dtype=np.int32)
    partner = np.full(n, -1, dtype=np.int64)
    unmatched: dict[int, np.ndarray] = {}
    for label, (vertebra_raw, vertebra_smooth) in vertebrae.items():
        # a raw disc vertex equal to a raw vertebra vertex sits on a voxel face they share
        match = exact_matches(raw.vertices, vertebra_raw.vertices)
        contact = np.flatnonzero(match >= 0)
        match = match[contact]
        unmatched[label] = np.flatnonzero((outside == label) & (partner < 0))
        unmatched[label] = unmatched[label][~np.isin(unmatched[label], contact)]
        if len(unmatched[label]):
            info.notes.append(
                f"{len(unmatched[label])} disc vertices facing vertebra {label} "
                "have no bit-identical raw vertebra vertex (cube-centre vertices "
                "of an ambiguous marching-cubes case): put on its surface"
            )
        info.unmatched_contact_vertices[label] = int(len(unmatched[label]))
        positions[contact] = vertebra_smooth.vertices[match]
        matched = np.zeros(len(vertebra_smooth.vertices), dtype=bool)
        matched[match] = True
        patch = vertebra_smooth.faces[matched[vertebra_smooth.faces].all(axis=1)]
        inherited = int(zero_area_mask(face_areas(vertebra_smooth.vertices, patch)).sum())
        if inherited:
            info.notes.append(
                f"smoothed vertebra {label} has {inherited} zero-area "
                "faces on the interface; the disc shares their nodes"
            )
        pinned[contact] = True
        owner[contact] = label
        partner[contact] = match
    interface = pinned.copy()
    adjacency = vertex_adjacency(raw.faces, n)
    average = uniform_laplacian(adjacency)
    smoothed = _bounded_taubin(positions, raw.vertices, average, params, ~pinned, affine)
    surface_of = np.zeros(n, dtype=np.int32)  # the vertebra each vertex is put on, 0 else
    for label, index in unmatched.items():
        if len(index):
            start = _shared_neighbour_means(smoothed, index, adjacency, interface)
            positions[index] = closest_points(start, indexes[label])
            surface_of[index] = label
            pinned[index] = True
    if surface_of.any():
        smoothed = _bounded_taubin(positions, raw.vertices, average, params, ~pinned, affine)
    info.surface_pinned_vertices = int((surface_of > 0).sum())
    projected = np.zeros(n, dtype=np.int32)  # the vertebra each offender was put on
    rounds = 0
    while True:
        put_on = _project_offenders(smoothed, ~pinned, vertebrae, indexes, params)
        offenders = put_on > 0
        projected[offenders] = put_on[offenders]
        if not offenders.any() or rounds == params.repair_rounds:
            break
        rounds += 1
        pinned |= offenders
        positions[offenders] = smoothed[offenders]
        smoothed = _bounded_taubin(positions, raw.vertices, average, params, ~pinned, affine)
    info.repair_rounds = rounds
    info.projected_vertices = int((projected > 0).sum())
    # put on a vertebra to end a penetration, then held by the quality step: such a wall
    # vertex may leave that surface again to widen or turn back a poor fan of its own
    released = pinned & (projected > 0)  # only free vertices were ever projected
    smoothed, info.unfolded_vertices, info.bad_faces = _unfold(
        smoothed, raw, average, ~pinned, params.unfold_steps
    )
    return smoothed, interface, owner, partner, pinned, surface_of, released


def _shared_neighbour_means(
    vertices: np.ndarray, index: np.ndarray, adjacency, shared: np.ndarray
) -> np.ndarray:
    """(k, 3) for each of the vertices ``index`` (k,): the mean of its neighbours (``adjacency``
    (n, n) CSR) that are ``shared`` (n,) nodes, at ``vertices`` (n, 3) world mm; its own
    position where fewer than two neighbours are shared.

    A contact vertex without a bit-identical vertebra vertex is the centre of an ambiguous
    marching-cubes cube, between shared contact nodes. Put on the vertebra surface from the
    middle of those nodes it stays inside their fan; from the disc's smoothed position (moved
    along the coarse axis with the free wall) it could land next to one of them and make a
    needle or a flipped triangle (a 0.8 x 0.8 x 3 mm phantom's discs 115, 117, 118)."""
    means = vertices[index].copy()
    for row, vertex in enumerate(index):
        neighbours = adjacency.indices[adjacency.indptr[vertex] : adjacency.indptr[vertex + 1]]
        neighbours = neighbours[shared[neighbours]]
        if len(neighbours) >= 2:
            means[row] = vertices[neighbours].mean(axis=0)
    return means


def reseat_surface_vertices(
    vertices: np.ndarray,
    faces: np.ndarray,
    surface_of: np.ndarray,
    indexes: Mapping[int, SurfaceIndex],
    raw_vertices: np.ndarray,
    below_deg: float,
) -> tuple[np.ndarray, int]:
    """Move each vertex put on a vertebra surface along that surface to widen its fan's
    smallest triangle angle where it is below ``below_deg``
    (:func:`spineflow.smoothing.fan_search.widen_fans` over the closest points on that surface).

    Such a vertex (a cube-centre contact vertex without a vertebra partner) is held while
    the quality step moves its free neighbours, so a needle can form at it that no free
    move widens, or a fan face turn over against its raw normal; or it lands where the
    shared patch's own triangles are, and its fan folds over them.

    Parameters
    ----------
    vertices : (n', 3) float64 the disc's vertices, world mm (n' >= n: appended vertebra
        vertices follow the raw ones).
    faces : (m, 3) int the disc's triangles.
    surface_of : (n,) int vertebra label whose surface each raw vertex was put on, 0 else.
    indexes : vertebra label -> :class:`SurfaceIndex` of the smoothed vertebra.
    raw_vertices : (n, 3) the raw disc's vertices, world mm.
    below_deg : fans whose smallest angle is at least this, none of their faces turned
        over or crossing another face, are left alone.

    Returns
    -------
    (n', 3) vertices (``vertices`` itself when none moved) and how many vertices moved.
    """
    movable = np.flatnonzero(surface_of)
    if not len(movable):
        return vertices, 0
    raw_all = np.concatenate([raw_vertices, vertices[len(raw_vertices) :]])

    def on_vertebra(vertex: int, points: np.ndarray) -> np.ndarray:
        return closest_points(points, indexes[int(surface_of[vertex])])

    reseated, moved = widen_fans(vertices, faces, movable, raw_all, below_deg, on_vertebra)
    return reseated, len(moved)


def widen_free_needles(
    vertices: np.ndarray,
    reference: SurfaceMesh,
    free: np.ndarray,
    indexes: Mapping[int, SurfaceIndex],
    raw_vertices: np.ndarray,
    needle_deg: float,
    limit_mm: float,
    to_box: Callable[[int, np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, int]:
    """Move the free corners of the disc's triangles below ``needle_deg``, turned over
    against raw or of zero area, to widen their fans and turn them back
    (:func:`spineflow.smoothing.fan_search.widen_needles`): first on the disc's smoothed
    surface, then (where a fan is still below, with ``to_box``) anywhere within the disc's
    displacement bound about raw.

    The quality step keeps each vertex's smallest angle from falling below its guard, so a
    needle whose widening narrows a neighbour triangle under the guard stays (2.05 deg on
    disc-121 of a ragged 0.8 x 0.8 x 3.3 mm phantom; 4.89 deg after this). Moving one vertex
    changes only its own fan, so the fan's smallest angle is the measure. Where the disc's
    surface itself is that thin (a wall vertex in line with two shared rim nodes that the
    vertebra's smoothing moved 1.3 mm along a 3.3 mm axis: 0.24 deg on disc-110 of a clean
    1 x 1 x 3.3 mm phantom), no position on it helps; within half a voxel of raw, off that
    surface, the vertex widens it (to 13.9 deg there).

    Parameters
    ----------
    vertices : (n', 3) float64 the disc after the quality step, world mm.
    reference : the smoothed disc before it (same faces): the surface the vertices stay on.
    free : (n',) bool the vertices that may move.
    indexes : vertebra label -> :class:`SurfaceIndex`: no vertex may go more than
        ``limit_mm`` into one of them.
    raw_vertices : (n', 3) the raw positions (appended vertices at their smoothed ones).
    needle_deg : triangles below this angle are widened (0: none).
    to_box : ``to_box(vertex, points (p, 3)) -> (p, 3)``: the points clipped to that vertex's
        displacement bound, world mm; None: no second pass.

    Returns
    -------
    (n', 3) vertices (``vertices`` itself when none moved) and how many vertices moved.
    """
    if not needle_deg > 0:
        return vertices, 0
    outside_vertebrae = not_deeper_than(indexes.values(), limit_mm)
    widened, moved = widen_needles(
        vertices, SurfaceIndex(reference), free, raw_vertices, needle_deg, outside_vertebrae, to_box
    )
    return widened, len(moved)


def _relax_disc(
    mesh: SurfaceMesh,
    raw: SurfaceMesh,
    held: np.ndarray,
    params: DiscParams,
    info: "DiscRecord",
    indexes: Mapping[int, SurfaceIndex],
    surface_of: np.ndarray,
    affine: np.ndarray | None = None,
    released: np.ndarray | None = None,
) -> SurfaceMesh:
    """The quality step on the disc's free vertices; ``held`` (n,) (the shared nodes, the
    vertices put on a vertebra surface) stay bit-identical. Appended vertices are shared.
    A free vertex the step moves more than half ``penetration_tolerance`` into one of the
    vertebrae (``indexes``) goes back where it was (:func:`_undo_penetrations`). Then the
    vertices put on a vertebra surface (``surface_of`` (n,), that vertebra's label, 0 else)
    whose fans are poor are moved along it (:func:`reseat_surface_vertices`), and the free
    corners of needles or of faces turned over (:func:`widen_free_needles`), and the
    ``released`` (n,) held vertices among them (wall vertices put on a vertebra to end a
    penetration: free of that surface again, not of the vertebra)."""
    n = len(raw.vertices)
    fixed = np.ones(len(mesh.vertices), dtype=bool)
    fixed[:n] = held[:n]
    widen = ~fixed
    if released is not None:
        widen[:n] |= released[:n]
    reference_raw = np.concatenate([raw.vertices, mesh.vertices[n:]])
    relax_params = RelaxParams.from_preset(params).for_raw_surface(raw.vertices, raw.faces)
    relaxed, relax_info = relax_surface(
        mesh.vertices,
        mesh.faces,
        mesh.vertex_data.get("outside_label"),
        relax_params,
        fixed=fixed,
        raw_vertices=reference_raw,
    )
    raw_normals = face_normals(reference_raw, mesh.faces)
    relaxed, relax_info["relax_inside_reverted"] = _undo_penetrations(
        relaxed,
        mesh.vertices,
        mesh.faces,
        ~fixed,
        indexes,
        params.penetration_tolerance / 2,
        reference_raw,
        raw_normals,
    )
    info.relaxation.update(relax_info)
    relaxed, info.reseated_vertices = reseat_surface_vertices(
        relaxed, mesh.faces, surface_of, indexes, raw.vertices, relax_params.rescue_angle_deg
    )
    to_box = None
    if affine is not None and params.max_displacement_voxels is not None:
        to_box = voxel_box(reference_raw, affine, params.max_displacement_voxels)
    relaxed, info.widened_vertices = widen_free_needles(
        relaxed,
        mesh,
        widen,
        indexes,
        reference_raw,
        params.relax_needle_angle_deg,
        params.penetration_tolerance / 2,
        to_box,
    )
    info.bad_faces = int(turned_or_degenerate_mask(reference_raw, relaxed, mesh.faces, raw_normals).sum())
    return mesh.with_vertices(relaxed)


def _undo_penetrations(
    relaxed: np.ndarray,
    before: np.ndarray,
    faces: np.ndarray,
    free: np.ndarray,
    indexes: Mapping[int, SurfaceIndex],
    limit_mm: float,
    raw_vertices: np.ndarray,
    raw_normals: np.ndarray,
    rounds: int = 5,
) -> tuple[np.ndarray, int]:
    """``relaxed`` (n, 3) with the ``free`` (n,) vertices that moved deeper than ``limit_mm``
    into a vertebra (``indexes``) back at their ``before`` positions, and then the corners of
    faces that reverting turned bad (flipped against ``raw_normals`` or of zero area, where
    they were not before) too, up to ``rounds`` times. Returns the vertices and how many
    went back. The relaxation lands a vertex on the disc's own surface, and that surface's
    faces can dip into a vertebra between vertices that are outside it."""
    moved = np.flatnonzero(free & (relaxed != before).any(axis=1))
    back = np.zeros(len(relaxed), dtype=bool)
    for index in indexes.values():
        back[moved[inside_depth(relaxed[moved], index) > limit_mm]] = True
    if not back.any():
        return relaxed, 0
    relaxed = relaxed.copy()
    bad_before = turned_or_degenerate_mask(raw_vertices, before, faces, raw_normals)
    reverted = back.copy()
    for _ in range(rounds):
        relaxed[back] = before[back]
        worse = turned_or_degenerate_mask(raw_vertices, relaxed, faces, raw_normals) & ~bad_before
        back = np.zeros(len(relaxed), dtype=bool)
        back[faces[worse].ravel()] = True
        back &= free & (relaxed != before).any(axis=1)
        if not back.any():
            break
        reverted |= back
    return relaxed, int(reverted.sum())


def _project_offenders(smoothed, free, vertebrae, indexes, params) -> np.ndarray:
    """Move free vertices deeper than half the tolerance inside a vertebra onto its surface;
    returns (n,) int32 the label of the vertebra each was put on, 0 for the others."""
    offenders = np.zeros(len(smoothed), dtype=np.int32)
    index = np.flatnonzero(free)
    for label in vertebrae:
        depth = inside_depth(smoothed[index], indexes[label])
        inside = index[depth > params.penetration_tolerance / 2]
        if len(inside):
            smoothed[inside] = closest_points(smoothed[inside], indexes[label])
            offenders[inside] = label
    return offenders


def _unfold(smoothed, raw: SurfaceMesh, average, free, steps: int):
    """Undo flipped or zero-area faces, and faces crossing another face of the disc, by
    moving their free corners back toward raw.

    Each step halves the free corners' displacement from raw; after ``steps // 2`` steps
    it switches to local Laplace steps (for a fold that the raw position of the free
    corners does not undo, since the pinned corners moved). Returns the vertices, the
    number of vertices moved and the number of bad faces left.

    A crossing without a flipped face: next to the contact patch of a 1 mm phantom
    (disc-110 of C1-L5 RPI, seed 5) the pinned nodes, moved 0.57 mm by the vertebra's
    smoothing, and the bounded Taubin of the free ones folded four faces over each other,
    none turned over against raw; TetGen rejected the disc and the subject got no model.
    """
    moved = np.zeros(len(smoothed), dtype=bool)
    raw_normals = face_normals(raw.vertices, raw.faces)

    def bad_faces(vertices: np.ndarray) -> np.ndarray:
        turned = turned_or_degenerate_mask(raw.vertices, vertices, raw.faces, raw_normals)
        return turned | crossing_faces_mask(vertices, raw.faces)

    bad = bad_faces(smoothed)
    for step in range(steps):
        corners = np.unique(raw.faces[bad])
        corners = corners[free[corners]]
        if len(corners) == 0:
            break
        moved[corners] = True
        if step < steps // 2:
            smoothed[corners] = 0.5 * (smoothed[corners] + raw.vertices[corners])
        else:
            smoothed[corners] += 0.5 * (average @ smoothed - smoothed)[corners]
        bad = bad_faces(smoothed)
    return smoothed, int(moved.sum()), int(bad.sum())


def _paper(raw: SurfaceMesh, disc_label: int, vertebrae, indexes, params, info):
    n = len(raw.vertices)
    average = uniform_laplacian(vertex_adjacency(raw.faces, n))
    smoothed = taubin_smooth(raw.vertices, average, params.taubin_lambda, params.taubin_mu, params.iterations)
    centroid = smoothed.mean(axis=0)
    smoothed = centroid + (1.0 + params.dilation) * (smoothed - centroid)
    best = np.full(n, np.inf)
    owner = np.zeros(n, dtype=np.int32)
    partner = np.full(n, -1, dtype=np.int64)
    for label, (_, vertebra_smooth) in vertebrae.items():
        threshold = params.threshold(label)
        # beyond the vertebra's bounding box by more than the threshold is too far; the pad
        # covers open3d's float32 rounding many times over
        low, high = indexes[label].lower_mm, indexes[label].upper_mm
        pad = threshold + 1e-4 * (1.0 + max(np.abs(low).max(), np.abs(high).max()))
        near = np.flatnonzero(in_box(smoothed, low - pad, high + pad))
        distance = np.full(n, np.inf)
        distance[near] = surface_distance(smoothed[near], indexes[label])
        chosen = np.flatnonzero((distance <= threshold) & (distance < best))
        if len(chosen) == 0:
            continue
        _, nearest = indexes[label].tree.query(smoothed[chosen])
        best[chosen] = distance[chosen]
        owner[chosen] = label
        partner[chosen] = nearest
    interface = owner != 0
    for label, (_, vertebra_smooth) in vertebrae.items():
        here = owner == label
        smoothed[here] = vertebra_smooth.vertices[partner[here]]
    smoothed = taubin_smooth(
        smoothed, average, params.taubin_lambda, params.taubin_mu, params.post_iterations, ~interface
    )
    return smoothed, interface, owner, partner


def _with_appended_vertices(
    disc: SurfaceMesh, vertebra: SurfaceMesh, faces: np.ndarray, appended: np.ndarray, vertebra_label: int
) -> SurfaceMesh:
    """The disc with ``faces`` and the vertebra's vertices ``appended`` (k,) after its own:
    shared (``interface`` 1, ``interface_vertebra`` the vertebra), ``outside_label`` the
    vertebra, ``edge_axis`` 3, other properties 0."""
    n = len(disc.vertices)
    vertices = np.concatenate([disc.vertices, vertebra.vertices[appended]])
    data = {}
    for name, values in disc.vertex_data.items():
        values = np.asarray(values)
        data[name] = np.concatenate([values, np.zeros(len(appended), dtype=values.dtype)])
    data["interface"][n:] = 1
    data["interface_vertebra"][n:] = vertebra_label
    if "outside_label" in data:
        data["outside_label"][n:] = vertebra_label
    if "edge_axis" in data:
        data["edge_axis"][n:] = 3
    return SurfaceMesh(vertices, faces, data)


def conform_contact_faces(
    disc: SurfaceMesh, disc_label: int, vertebra_label: int, vertebra: SurfaceMesh, partner: np.ndarray
) -> tuple[SurfaceMesh, np.ndarray, int, int]:
    """Give the disc the vertebra's own triangles on their shared contact patch.

    The smoothed-stage pass of :func:`spineflow.meshing.contact_faces.swap_contact_faces`
    (the meshing stage has already conformed the raw meshes, so this finds differences only
    where a raw swap was refused): no disc vertex may go, vertebra vertices a swapped region
    needs are appended to the disc (shared, ``interface`` 1, ``edge_axis`` 3).

    Parameters
    ----------
    disc : smoothed disc with vertex properties ``interface`` and ``interface_vertebra``.
    vertebra : the smoothed vertebra (vertex property ``outside_label``).
    partner : (n,) vertebra vertex index of each disc vertex (-1 where none).

    Returns
    -------
    (disc, partner, regions replaced, vertices appended); vertices ``0..n-1`` are unchanged.
    """
    shared = (disc.vertex_data["interface"] == 1) & (disc.vertex_data["interface_vertebra"] == vertebra_label)
    facing = vertebra.vertex_data.get("outside_label")
    if facing is None:
        return disc, partner, 0, 0
    swap = swap_contact_faces(
        disc.faces, np.where(shared, partner, -1), vertebra.faces, np.asarray(facing) == disc_label
    )
    if swap is None:
        return disc, partner, 0, 0
    mesh = _with_appended_vertices(disc, vertebra, swap.faces, swap.appended, vertebra_label)
    return mesh, np.concatenate([partner, swap.appended]), swap.regions, len(swap.appended)


def smooth_disc(
    raw_disc: SurfaceMesh,
    disc_label: int,
    vertebrae: dict[int, tuple[SurfaceMesh, SurfaceMesh]],
    params: DiscParams | None = None,
    affine: np.ndarray | None = None,
    indexes: Mapping[int, SurfaceIndex] | None = None,
) -> tuple[SurfaceMesh, list[InterfaceRecord], "DiscRecord"]:
    """Smooth one disc and make its contact vertices the smoothed vertebrae's own nodes.

    Parameters
    ----------
    raw_disc : raw marching-cubes disc (world mm); its vertices bit-identical to a raw
        vertebra vertex are the contact vertices. Vertex property ``outside_label`` (optional)
        finds contact vertices without such a partner.
    disc_label : 100 + X, the disc below vertebra X.
    vertebrae : vertebra label -> (raw mesh, smoothed mesh) of the vertebrae present next to
        the disc (usually X and the one below); a smoothed vertebra has the faces and vertex
        order of its raw mesh. Missing neighbours are simply absent.
    params : :class:`DiscParams` (the repository config's preset when None).
    affine : (4, 4) voxel -> world mm of the label map; needed for the displacement bound in
        voxels (without it the bound is not applied).
    indexes : vertebra label -> :class:`SurfaceIndex` of its smoothed mesh (the very object
        in ``vertebrae``), to share one scene and one tree per vertebra between its two
        discs; built here for the vertebrae it lacks.

    Returns
    -------
    mesh : smoothed disc; vertices ``0..n-1`` are ``raw_disc``'s in the same order (faces the
        same except contact triangles swapped by ``conform_faces``, whose appended vertebra
        vertices follow), vertex properties of the raw mesh plus ``interface`` (uint8, 1
        where the vertex equals a vertebra vertex) and ``interface_vertebra`` (int32
        vertebra label, 0 elsewhere).
    records : one :class:`InterfaceRecord` per vertebra in ``vertebrae``.
    info : :class:`DiscRecord`, what happened (its :meth:`DiscRecord.as_dict` is the
        manifest record).
    """
    if params is None:
        from ..config import default_config

        params = DiscParams.from_config(default_config())
    for label, (vertebra_raw, vertebra_smooth) in vertebrae.items():
        if vertebra_raw.vertices.shape != vertebra_smooth.vertices.shape:
            raise ValueError(
                f"vertebra {label}: smoothed mesh has {len(vertebra_smooth.vertices)}"
                f" vertices, raw {len(vertebra_raw.vertices)}; smoothing must keep "
                "the vertex order"
            )
    info = _neighbour_record(raw_disc, disc_label, vertebrae, params.method)
    given = indexes or {}
    indexes = {
        label: given[label] if label in given and given[label].mesh is smooth else SurfaceIndex(smooth)
        for label, (_, smooth) in vertebrae.items()
    }
    if params.method == "paper":
        vertices, interface, owner, partner = _paper(raw_disc, disc_label, vertebrae, indexes, params, info)
    else:
        vertices, interface, owner, partner, held, surface_of, released = _conforming(
            raw_disc, disc_label, vertebrae, indexes, params, affine, info
        )
    mesh = raw_disc.with_vertices(
        vertices, interface=interface.astype(np.uint8), interface_vertebra=owner.astype(np.int32)
    )
    if params.method == "conforming" and params.conform_faces:
        for label in sorted(vertebrae):
            mesh, partner, patches, appended = conform_contact_faces(
                mesh, disc_label, label, vertebrae[label][1], partner
            )
            info.conformed_patches += patches
            info.appended_vertices += appended
        vertices = mesh.vertices
        interface = mesh.vertex_data["interface"] == 1
        owner = mesh.vertex_data["interface_vertebra"]
    if params.method == "conforming" and params.relax_iterations:
        mesh = _relax_disc(
            mesh, raw_disc, interface[: len(held)] | held, params, info, indexes, surface_of, affine, released
        )
        vertices = mesh.vertices
    records = _interface_records(disc_label, sorted(vertebrae), vertices, interface, owner, partner, info)
    return mesh, records, info


@dataclass
class DiscRecord:
    """What :func:`smooth_disc` did to one disc (the smooth stage's manifest record).

    Attributes
    ----------
    disc : disc label; method : ``'paper'`` or ``'conforming'``.
    neighbours : the vertebra labels expected above and below; present : those given;
        missing : expected but not given; single_neighbour : exactly one of them present.
    interface_vertices : vertebra label -> shared disc vertices.
    unmatched_contact_vertices : (conforming) vertebra label -> contact vertices without a
        bit-identical vertebra vertex (put on the vertebra surface and pinned,
        ``surface_pinned_vertices`` in all); ``reseated_vertices`` of them moved on that
        surface after the quality step to widen a poor triangle of theirs
        (:func:`reseat_surface_vertices`).
    widened_vertices : free vertices (and wall vertices the penetration repair put on a
        vertebra) moved after the quality step to widen a triangle below
        ``relax_needle_angle_deg`` or turn one back (:func:`widen_free_needles`).
    collapsed_vertices : disc vertices sharing one vertebra vertex with another (paper).
    projected_vertices, repair_rounds : penetration repair (conforming).
    unfolded_vertices, bad_faces : flipped or zero-area faces undone / left (conforming).
    conformed_patches, appended_vertices : ``conform_faces`` patches swapped in, vertebra
        vertices appended.
    relaxation : the quality step's numbers (``relax_*``), empty without it.
    notes : what a reader of the manifest should know, one line each.
    """

    disc: int
    method: str
    neighbours: list[int]
    present: list[int]
    missing: list[int]
    single_neighbour: bool
    interface_vertices: dict[int, int] = field(default_factory=dict)
    unmatched_contact_vertices: dict[int, int] = field(default_factory=dict)
    collapsed_vertices: int = 0
    projected_vertices: int = 0
    repair_rounds: int = 0
    unfolded_vertices: int = 0
    bad_faces: int = 0
    surface_pinned_vertices: int = 0
    reseated_vertices: int = 0
    widened_vertices: int = 0
    conformed_patches: int = 0
    appended_vertices: int = 0
    relaxation: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        """The manifest record: every field, the quality step's numbers at the top level."""
        record = {name: getattr(self, name) for name in self.__dataclass_fields__ if name != "relaxation"}
        return {**record, **self.relaxation}


def _neighbour_record(
    raw_disc: SurfaceMesh, disc_label: int, vertebrae: dict[int, tuple[SurfaceMesh, SurfaceMesh]], method: str
) -> DiscRecord:
    """The disc's expected and given neighbours, with notes on what is missing."""
    above, below = disc_neighbours(disc_label, set(vertebrae))
    expected = [label for label in (above, below) if label is not None]
    missing = [x for x in expected if x not in vertebrae]
    info = DiscRecord(
        disc_label,
        method,
        expected,
        sorted(vertebrae),
        missing,
        len([x for x in expected if x in vertebrae]) == 1,
    )
    for label in missing:
        info.notes.append(
            f"vertebra {label} next to disc {disc_label} is missing: that side "
            "is smoothed as free wall, no interface record"
        )
    if not vertebrae:
        info.notes.append("no adjacent vertebra: disc smoothed without interface")
    outside = raw_disc.vertex_data.get("outside_label")
    if outside is not None:
        for label in sorted(set(np.unique(outside).tolist()) - {0} - set(vertebrae)):
            if label < 100:
                info.notes.append(f"disc touches vertebra {label} but no mesh of it was given")
    return info


def _interface_records(
    disc_label: int,
    labels: list[int],
    vertices: np.ndarray,
    interface: np.ndarray,
    owner: np.ndarray,
    partner: np.ndarray,
    info: DiscRecord,
) -> list[InterfaceRecord]:
    """One :class:`InterfaceRecord` per vertebra (its shared disc vertices, their vertebra
    vertices and coordinates); counts the shared and collapsed vertices into ``info``."""
    records = []
    for label in labels:
        index = np.flatnonzero(interface & (owner == label))
        records.append(
            InterfaceRecord(disc_label, label, index, partner[index].copy(), vertices[index].copy())
        )
        info.interface_vertices[label] = int(len(index))
        used = partner[index]
        info.collapsed_vertices += int(len(used) - len(np.unique(used)))
    return records


__all__ = [
    "DiscParams",
    "DISC_CONFIG_SCHEMA",
    "InterfaceRecord",
    "smooth_disc",
    "write_interface",
    "read_interface",
]
