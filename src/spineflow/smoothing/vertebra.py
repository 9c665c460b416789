"""Selective vertebra smoothing: smooth endplates, keep rims and posterior elements.

Every function here only moves vertices: the smoothed mesh has the raw mesh's faces
and vertex order, so smoothed vertex ``i`` is raw vertex ``i``. The disc stage
relies on this: a disc's raw contact vertex is bit-identical to a raw vertebra
vertex, and the same index gives that vertex's smoothed position.

Methods (chosen by :attr:`VertebraParams.method`, see :mod:`spineflow.smoothing.params`):

``selective_laplace`` (``paper`` preset, Approach 3c)
    Uniform Taubin on the whole vertebra and uniform Laplace on the endplate contact
    vertices only (every other vertex bit-identical), in the configured order. The
    contact selection is made on the raw vertebra against the raw disc meshes.
``bounded_fairing`` (``default`` preset)
    One bounded least-squares fairing of the whole vertebra. Each vertex moves only along
    its marching-cubes edge, by at most ``bound_voxels`` of that voxel edge (the true
    surface crosses the edge within half a voxel of the vertex). The fairing energy is the
    umbrella Laplacian with neighbours of the vertex's own kind (``outside_label``: facing
    a disc, background or another vertebra), and on the rim line, where two kinds meet,
    only along the rim line itself, so the endplate rim stays sharp while the stair-steps
    on either side are removed. On the disc-facing patch only the normal component of the
    Laplacian counts (normals of a Taubin-smoothed copy, then of the previous pass's
    result, ``fairing_passes`` solves), so the lattice's uneven tangential spacing does
    not bend it. The endplate mask (contact selection by distance, as the paper) is
    recorded; the fairing itself needs no selection. A last step pulls the corners of any
    face that turned over back toward raw. Flattening within the bounds can swell or
    shrink the walls: each solve keeps the linearised volume change of the wall vertices
    within ``volume_tolerance`` of the raw volume (a constraint of the bounded
    least-squares problem, see :func:`spineflow.smoothing.kernels.bounded_edge_fairing`).
    Then the quality step (``relax_iterations``, :mod:`spineflow.smoothing.relaxation`):
    tangential relaxation on the faired surface, so the triangles even out without changing
    the shape; rims and ridges sharper than ``relax_feature_angle_deg`` and the disc-facing
    patch borders slide only along themselves, the patch within itself. Vertex order and
    faces are kept, and the disc stage takes the relaxed patch as it is.
``hc_laplace`` (``conventional`` preset)
    10 iterations of HC Laplace on the whole mesh (MeshLab's filter, in numpy).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from .contact import contact_mask
from ..geometry.distance import SurfaceIndex, as_index
from ..geometry.measures import face_normals, signed_volume, turned_face_mask, vertex_normals
from ..geometry.topology import vertex_adjacency
from ..io.labels import DISC_LABELS
from ..io.ply import SurfaceMesh
from .params import VertebraParams
from .fan_search import not_deeper_than, voxel_box, widen_needles
from .relaxation import RelaxParams, relax_surface
from ..geometry.coincidence import exact_matches
from .kernels import (
    FairingProblem,
    SolverStop,
    bounded_edge_fairing,
    fairing_system,
    hc_laplace_smooth,
    kind_averaging,
    laplace_smooth,
    taubin_smooth,
    uniform_laplacian,
    volume_gradient,
)


def repair_flips(
    raw_vertices: np.ndarray, vertices: np.ndarray, faces: np.ndarray, min_area_ratio: float, rounds: int
) -> tuple[np.ndarray, int]:
    """Pull the corners of flipped or collapsed faces back toward raw until none is left.

    Each round halves the displacement of every vertex of a face caught by
    :func:`spineflow.geometry.measures.turned_face_mask` with ``min_area_ratio``; the raw
    mesh has none, so this ends with none unless ``rounds`` run out, when those vertices
    are reset to raw (config ``flip_repair_area_ratio``, ``flip_repair_rounds``). Moves
    stay on the segment from raw to the given position (bounds are kept). Returns the
    repaired vertices (n, 3) and the number of vertices touched.
    """
    vertices = np.array(vertices, dtype=np.float64, copy=True)
    raw_normals = face_normals(raw_vertices, faces)
    touched = np.zeros(len(vertices), dtype=bool)
    checked = np.arange(len(faces))  # only faces at a vertex moved in the last round can flip
    for round_ in range(rounds + 1):
        flipped = checked[
            turned_face_mask(raw_vertices, vertices, faces[checked], min_area_ratio, raw_normals[checked])
        ]
        if not len(flipped):
            break
        corners = np.unique(faces[flipped])
        touched[corners] = True
        if round_ == rounds:
            vertices[corners] = raw_vertices[corners]
        else:
            vertices[corners] = raw_vertices[corners] + 0.5 * (vertices[corners] - raw_vertices[corners])
        moved = np.zeros(len(vertices), dtype=bool)
        moved[corners] = True
        checked = np.flatnonzero(moved[faces].any(axis=1))
    return vertices, int(touched.sum())


def edge_directions(edge_axis: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """World vector (n, 3) of one voxel step along each vertex's marching-cubes edge axis, mm.

    Vertices that marching cubes put inside a cube (``edge_axis`` 3) get a zero vector.
    """
    steps = np.vstack([np.asarray(affine, dtype=np.float64)[:3, :3].T, np.zeros((1, 3))])
    return steps[np.minimum(np.asarray(edge_axis, dtype=np.int64), 3)]


def part_coincident_edge_ends(
    raw_vertices: np.ndarray, directions: np.ndarray, step: np.ndarray, bound: float, margin: float = 0.02
) -> tuple[np.ndarray, int]:
    """``step`` (n,) with vertices that the fairing took to the same point pulled back.

    A vertex moved the full half voxel (``|t| = bound = 0.5``) sits on the voxel centre at
    its edge's end, where other edges end too: two of them there are one point of the surface
    twice (on a 0.6 x 0.6 x 2.5 mm phantom two vertebra-20 vertices on one voxel row, and the
    disc that takes both crossed itself there). Each vertex of such a group goes back to
    ``bound - margin`` of its edge. ``raw_vertices`` (n, 3) and ``directions`` (n, 3) world mm
    as in :func:`bounded_edge_fairing`. Returns the steps and how many vertices moved back.
    """
    at_end = np.flatnonzero(np.abs(step) >= bound - 1e-9)
    if len(at_end) < 2:
        return step, 0
    ends_mm = raw_vertices[at_end] + step[at_end, None] * directions[at_end]
    _, group, counts = np.unique(np.round(ends_mm, 6), axis=0, return_inverse=True, return_counts=True)
    together = at_end[counts[group.ravel()] > 1]
    if len(together) == 0:
        return step, 0
    step = step.copy()
    step[together] = np.sign(step[together]) * (bound - margin)
    return step, int(len(together))


def patch_data_weights(
    data_weight: float, directions: np.ndarray, affine: np.ndarray, normals: np.ndarray, patch: np.ndarray
) -> np.ndarray:
    """(n,) weight of each vertex's pull toward its raw position, with the disc-facing
    patch's pull measured in voxels along the patch axis.

    The fairing energy weighs a move ``t_i d_i`` along a marching-cubes edge in mm^2, so an
    edge of a thick slice (``|d_i|`` mm long) holds its vertex at the stair step's midpoint
    ``(|d_i| / h)^2`` times harder, per fraction of its edge, than an edge of the finest
    spacing ``h`` does. Where the thick axis crosses the endplate (axial slices), the patch
    then stays terraced. On the patch the weight is ``data_weight (1 - (1 - (h / |d_i|)^2)
    c_i^2)``, ``c_i`` the cosine between the edge and the patch axis (the principal
    direction of the patch ``normals``): an edge along the axis is held per voxel fraction
    like a finest-spacing edge, an edge across it (thick slices beside the endplate, as in
    sagittal MRI) as before. Elsewhere, and on cubic voxels everywhere, ``data_weight``.

    Parameters
    ----------
    data_weight : the fairing's ``alpha`` (dimensionless: mm^2 of data term per mm^2 moved).
    directions : (n, 3) one voxel step along each vertex's edge, world mm (zero rows: no edge).
    affine : (4, 4) voxel index -> world mm of the label map.
    normals : (n, 3) unit normals; rows of ``patch`` used.
    patch : (n,) bool, the disc-facing patch.
    """
    weights = np.full(len(directions), float(data_weight))
    if not patch.any():
        return weights
    finest_mm = float(np.linalg.norm(np.asarray(affine, dtype=np.float64)[:3, :3], axis=0).min())
    length_mm = np.linalg.norm(directions, axis=1)
    on_patch = patch & (length_mm > 0)
    patch_normals = normals[patch]
    axis = np.linalg.eigh(patch_normals.T @ patch_normals)[1][:, -1]
    cosine = directions[on_patch] @ axis / length_mm[on_patch]
    held = (finest_mm / length_mm[on_patch]) ** 2
    weights[on_patch] *= 1.0 - (1.0 - held) * cosine**2
    return weights


def conventional_vertebra(raw: SurfaceMesh, iterations: int) -> SurfaceMesh:
    """The paper's conventional baseline: HC Laplace (as MeshLab) ``iterations`` times.

    Same faces and vertex order as ``raw``; vertex properties are carried over.
    """
    return raw.with_vertices(hc_laplace_smooth(raw.vertices, raw.faces, iterations))


def smooth_vertebra(
    raw: SurfaceMesh,
    label: int,
    adjacent_discs: Sequence[SurfaceMesh | SurfaceIndex],
    params: VertebraParams,
    affine: np.ndarray,
) -> tuple[SurfaceMesh, dict[str, Any]]:
    """Smooth one raw marching-cubes vertebra.

    Parameters
    ----------
    raw : the vertebra from :func:`spineflow.meshing.surfaces.structure_surfaces` (world mm), with
        vertex properties ``outside_label`` and ``edge_axis`` (needed by
        ``bounded_fairing``).
    label : vertebra label (must equal ``params.label``).
    adjacent_discs : raw disc meshes above and below (or their
        :class:`spineflow.geometry.distance.SurfaceIndex`); empty for VerSe input or a vertebra
        with no disc in the image: then only the whole-vertebra pass runs.
    params : from :func:`spineflow.smoothing.params.resolve_vertebra_params`.
    affine : (4, 4) voxel index -> world mm of the label map the mesh came from.

    Returns
    -------
    mesh : same faces and vertex order as ``raw``, vertex property ``endplate`` (uint8,
        1 = contact selection) added to the raw properties.
    record : ``preset``, ``method``, ``label``, ``has_adjacent_disc``, ``adjacent_discs``,
        ``contact_vertices``, ``passes`` (list of dicts, in the order run), ``flipped_faces``,
        ``max_displacement_mm``, ``mean_displacement_mm``.
    """
    if label != params.label:
        raise ValueError(f"params were resolved for label {params.label}, not {label}")
    affine = np.asarray(affine, dtype=np.float64)
    if affine.shape != (4, 4):
        raise ValueError(f"affine must be (4, 4), got {affine.shape}")
    discs = list(adjacent_discs)
    record: dict[str, Any] = {
        "preset": params.preset,
        "method": params.method,
        "label": int(label),
        "has_adjacent_disc": bool(discs),
        "adjacent_discs": len(discs),
        "passes": [],
    }
    if params.contact_threshold_mm is not None and discs:
        endplate = contact_mask(raw.vertices, discs, params.contact_threshold_mm)
    else:
        endplate = np.zeros(len(raw.vertices), dtype=bool)
    record["contact_vertices"] = int(endplate.sum())
    if not discs:
        record["note"] = "no adjacent disc: whole-vertebra pass only, no endplate selection"

    if params.method == "selective_laplace":
        vertices = _selective_laplace(raw, endplate, params, record)
    elif params.method == "bounded_fairing":
        vertices = _bounded_fairing(raw, params, affine, record)
        vertices = _relax(raw, vertices, params, discs, affine, record)
    elif params.method == "hc_laplace":
        vertices = hc_laplace_smooth(raw.vertices, raw.faces, params.hc_iterations)
        record["passes"].append({"name": "hc_laplace", "vertices": "all", "iterations": params.hc_iterations})
    else:
        raise ValueError(f"unknown smoothing method {params.method!r}")

    displacement = np.linalg.norm(vertices - raw.vertices, axis=1)
    record["flipped_faces"] = int(turned_face_mask(raw.vertices, vertices, raw.faces).sum())
    record["max_displacement_mm"] = float(displacement.max(initial=0.0))
    record["mean_displacement_mm"] = float(displacement.mean()) if len(displacement) else 0.0
    return raw.with_vertices(vertices, endplate=endplate.astype(np.uint8)), record


NEEDLE_DISC_DEPTH_MM = 0.025
"""How far (mm) a vertex that widens a needle may go into an adjacent raw disc: half the
default disc preset's ``penetration_tolerance``, as for the disc's own needles."""


def _relax(
    raw: SurfaceMesh,
    vertices: np.ndarray,
    params: VertebraParams,
    discs: Sequence[SurfaceMesh | SurfaceIndex],
    affine: np.ndarray,
    record: dict[str, Any],
) -> np.ndarray:
    """The quality step (:func:`spineflow.smoothing.relaxation.relax_surface`) on the faired surface.

    The regions are the raw mesh's ``outside_label`` parts, so each disc-facing patch is
    relaxed within itself and its border row slides only along itself. The raw disc
    triangles on the patch that the vertebra does not have (marching-cubes ambiguities
    resolved differently on the two sides) are relaxed with the vertebra's own, and the
    disc triangles next to the patch border may not turn over, so the disc, which takes
    these nodes, stays valid. Off when ``relax_iterations`` is 0 or unset.

    Then the corners of triangles still below ``relax_needle_angle_deg``, turned over or
    folded flat, that a disc does not share or that are inner vertices of a disc-facing
    patch (:func:`_widenable`) move to widen their fans
    (:func:`spineflow.smoothing.fan_search.widen_needles`): along the faired surface, and
    where that cannot help, within ``bound_voxels`` of raw along each voxel axis; never more
    than :data:`NEEDLE_DISC_DEPTH_MM` into an adjacent raw disc. Where a ragged border left
    a voxel-sized bump, the fairing draws three wall vertices to one point and the guards
    of the relaxation keep a needle there (1.37 deg on vertebra-21 of a 0.6 x 0.6 x 2.5 mm
    phantom with ragged borders; 6.62 deg after this).
    """
    if not params.relax_iterations:
        return vertices
    relax = RelaxParams.from_preset(params).for_raw_surface(raw.vertices, raw.faces)
    kind = raw.vertex_data.get("outside_label")
    foreign, guard = _disc_triangles(raw, discs)
    relaxed, info = relax_surface(
        vertices,
        raw.faces,
        kind,
        relax,
        raw_vertices=raw.vertices,
        guard_triangles=guard,
        extra_faces=foreign,
    )
    relaxed, widened = widen_needles(
        relaxed,
        SurfaceIndex(raw.with_vertices(vertices)),
        _widenable(len(raw.vertices), raw.faces, kind, foreign, guard),
        raw.vertices,
        params.relax_needle_angle_deg or 0.0,
        not_deeper_than((as_index(disc) for disc in discs), NEEDLE_DISC_DEPTH_MM),
        voxel_box(raw.vertices, affine, params.bound_voxels),
    )
    record["passes"].append(
        {
            "name": "relaxation",
            **info,
            "widened_vertices": int(len(widened)),
            "step": params.relax_step,
            "feature_angle_deg": params.relax_feature_angle_deg,
            "disc_only_patch_triangles": int(len(foreign)),
        }
    )
    return relaxed


def _widenable(
    n: int,
    faces: np.ndarray,
    kind: np.ndarray | None,
    foreign: np.ndarray,
    guard: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
) -> np.ndarray:
    """(n,) bool: which of the ``n`` vertices the needle search may move: those no disc
    shares, and the disc-facing patch's inner vertices (their whole ring on that patch, and
    no corner of a disc triangle the vertebra lacks, ``foreign``, or of one next to the patch
    border, ``guard``: :func:`_disc_triangles`), whose disc triangles are the vertebra's own,
    reversed, so the disc that takes them stays valid."""
    if kind is None:
        return np.ones(n, dtype=bool)
    kind = np.asarray(kind)
    facing_disc = np.isin(kind, sorted(DISC_LABELS))
    # a vertex with a neighbour of another kind is on the patch border
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    border = np.zeros(n, dtype=bool)
    other = kind[edges[:, 0]] != kind[edges[:, 1]]
    border[edges[other].ravel()] = True
    inner = facing_disc & ~border
    inner[foreign.ravel()] = False
    if guard is not None and len(guard[0]):
        corners = guard[0].ravel()
        inner[corners[corners < n]] = False
    return ~facing_disc | inner


def _disc_triangles(
    raw: SurfaceMesh, discs: Sequence[SurfaceMesh | SurfaceIndex]
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
    """What the relaxation must respect of the adjacent raw discs' triangles.

    Returns ``foreign`` (k, 3) int: raw disc triangles whose three corners are all
    bit-identical to vertebra vertices but which the vertebra lacks (marching-cubes
    ambiguities resolved differently on the two sides), in vertebra vertex numbers and
    orientation; and the guard triangles of
    :func:`spineflow.smoothing.relaxation.relax_surface`: the disc triangles with one or two
    shared corners, their other corners at the raw disc positions, with raw normals (so
    a sliding patch border cannot fold the disc's wall next to it), or None.
    """
    n = len(raw.vertices)
    held = []
    if not len(raw.faces):
        return np.zeros((0, 3), dtype=np.int64), None
    key = np.array([n * n, n, 1], dtype=np.int64)
    own = np.sort(np.sort(raw.faces, axis=1).astype(np.int64) @ key)
    guard_faces, guard_points, guard_normals = [], [], []
    offset = n
    for disc in discs:
        mesh = disc.mesh if isinstance(disc, SurfaceIndex) else disc
        match = exact_matches(mesh.vertices, raw.vertices)
        triangles = match[mesh.faces]
        shared = (triangles >= 0).sum(axis=1)
        inside = triangles[shared == 3]
        if len(inside):
            keys = np.sort(inside, axis=1).astype(np.int64) @ key
            where = np.minimum(np.searchsorted(own, keys), len(own) - 1)
            held.append(inside[own[where] != keys][:, ::-1])
        border = np.flatnonzero((shared == 1) | (shared == 2))
        if len(border):
            corners = mesh.faces[border]
            used = np.unique(corners[match[corners] < 0])
            renumber = np.full(len(mesh.vertices), -1, dtype=np.int64)
            renumber[used] = offset + np.arange(len(used))
            guard_faces.append(np.where(match[corners] >= 0, match[corners], renumber[corners]))
            guard_points.append(mesh.vertices[used])
            guard_normals.append(face_normals(mesh.vertices, corners))
            offset += len(used)
    held = np.concatenate(held) if held else np.zeros((0, 3), dtype=np.int64)
    if not guard_faces:
        return held, None
    return held, (np.concatenate(guard_faces), np.concatenate(guard_points), np.concatenate(guard_normals))


def _selective_laplace(
    raw: SurfaceMesh, endplate: np.ndarray, params: VertebraParams, record: dict[str, Any]
) -> np.ndarray:
    average = uniform_laplacian(vertex_adjacency(raw.faces, len(raw.vertices)))
    vertices = raw.vertices
    order = ("taubin", "endplate") if params.order == "taubin_first" else ("endplate", "taubin")
    record["order"] = params.order
    for name in order:
        if name == "taubin":
            vertices = taubin_smooth(
                vertices, average, params.taubin_lambda, params.taubin_mu, params.taubin_iterations
            )
            record["passes"].append(
                {
                    "name": "taubin",
                    "vertices": "all",
                    "lambda": params.taubin_lambda,
                    "mu": params.taubin_mu,
                    "iterations": params.taubin_iterations,
                }
            )
        elif endplate.any():
            vertices = laplace_smooth(
                vertices, average, params.endplate_lambda, params.endplate_iterations, movable=endplate
            )
            record["passes"].append(
                {
                    "name": "endplate_laplace",
                    "vertices": int(endplate.sum()),
                    "lambda": params.endplate_lambda,
                    "iterations": params.endplate_iterations,
                }
            )
    return vertices


def _bounded_fairing(
    raw: SurfaceMesh, params: VertebraParams, affine: np.ndarray, record: dict[str, Any]
) -> np.ndarray:
    for needed in ("outside_label", "edge_axis"):
        if needed not in raw.vertex_data:
            raise ValueError(
                f"bounded_fairing needs the raw mesh's vertex property {needed!r} "
                "(from spineflow.meshing.surfaces.structure_surfaces)"
            )
    kind = np.asarray(raw.vertex_data["outside_label"], dtype=np.int64)
    adjacency = vertex_adjacency(raw.faces, len(raw.vertices))
    average, rim = kind_averaging(adjacency, kind)
    weights = np.where(rim, params.rim_weight, 1.0)
    directions = edge_directions(raw.vertex_data["edge_axis"], affine)
    on_edge = np.asarray(raw.vertex_data["edge_axis"]) < 3
    # On the disc-facing patch only the normal part of the Laplacian is faired (the
    # lattice fixes the tangential spacing); normals from a Taubin-smoothed copy.
    # Each further pass takes the patch normals from the previous pass's result.
    contact = np.isin(kind, sorted(DISC_LABELS)) & ~rim
    # Fairing the walls can swell or shrink the vertebra (it flattens within the bounds):
    # their linearised volume change is held within the tolerance.
    wall_gradient = np.where(contact | rim, 0.0, volume_gradient(raw.vertices, raw.faces, directions))
    raw_volume = abs(signed_volume(raw.vertices, raw.faces))
    limit = params.volume_tolerance * raw_volume
    normals = np.zeros_like(raw.vertices)
    vertices, step = raw.vertices, None
    iterations = []
    passes = max(1, params.fairing_passes) if contact.any() else 1
    # only the patch rows change between passes (with the normals): the rest is built once
    fixed_hessian, fixed_rhs = fairing_system(raw.vertices, directions, average, weights, rows=~contact)
    patch_faces = raw.faces[contact[raw.faces].any(axis=1)]  # all faces at a patch vertex
    for number in range(passes):
        hessian, rhs = fixed_hessian, fixed_rhs
        if contact.any():
            reference = (
                taubin_smooth(
                    raw.vertices,
                    uniform_laplacian(adjacency),
                    params.normals_taubin_lambda,
                    params.normals_taubin_mu,
                    params.normals_taubin_iterations,
                )
                if step is None
                else vertices
            )
            normals[contact] = vertex_normals(reference, patch_faces)[contact]
            patch_hessian, patch_rhs = fairing_system(
                raw.vertices, directions, average, weights, normals, rows=contact
            )
            hessian, rhs = fixed_hessian + patch_hessian, fixed_rhs + patch_rhs
        problem = FairingProblem(
            raw.vertices,
            directions,
            average,
            params.bound_voxels,
            data_weight=(
                patch_data_weights(params.data_weight, directions, affine, normals, contact)
                if params.patch_data_units == "voxel"
                else params.data_weight
            ),
            row_weights=weights,
            movable=on_edge,
            normals=normals,
            volume_gradient=wall_gradient,
            volume_limit=limit,
        )
        stop = SolverStop(
            max_iterations=params.solver_max_iterations,
            tolerance=(
                params.solver_tolerance_voxels
                if number == passes - 1
                else params.normals_pass_tolerance_voxels
            ),
        )
        vertices, step, used = bounded_edge_fairing(problem, stop, start=step, system=(hessian, rhs))
        iterations.append(used)
    step, parted = part_coincident_edge_ends(raw.vertices, directions, step, params.bound_voxels)
    if parted:
        vertices = raw.vertices + step[:, None] * directions
    change = math.fsum(wall_gradient * step)  # exactly rounded: the same on any BLAS
    vertices, repaired = repair_flips(
        raw.vertices, vertices, raw.faces, params.flip_repair_area_ratio, params.flip_repair_rounds
    )
    record["passes"].append(
        {
            "name": "bounded_fairing",
            "vertices": "all",
            "flip_repaired_vertices": repaired,
            "parted_edge_ends": parted,
            "kinds": sorted(set(np.unique(kind).tolist())),
            "rim_vertices": int(rim.sum()),
            "normal_faired_vertices": int(contact.sum()),
            "fairing_passes": passes,
            "bound_voxels": params.bound_voxels,
            "solver_iterations": iterations,
            "solver_converged": max(iterations) <= params.solver_max_iterations,
            "wall_volume_change": change / raw_volume if raw_volume else 0.0,
            "wall_volume_clamped": bool(abs(change) >= limit * (1 - 1e-6)),
            "rim_weight": params.rim_weight,
            "data_weight": params.data_weight,
            "patch_data_units": params.patch_data_units,
        }
    )
    return vertices
