"""Widen the worst triangle of a vertex's fan by moving that one vertex on a surface.

Moving one vertex changes only the triangles of its fan, so raising the fan's smallest angle
never lowers any other triangle. Used after the quality step of the vertebra and disc
smoothing, for the vertices that step could not widen (:mod:`spineflow.smoothing.vertebra`,
:mod:`spineflow.discs.conforming`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable

import numpy as np

from ..geometry.distance import SurfaceIndex, closest_points, inside_depth
from ..geometry.intersection import faces_cross_surface, faces_intersect
from ..geometry.measures import coplanar_fold_mask, face_normals, smallest_angles, turned_or_degenerate_mask
from ..geometry.topology import edge_neighbour_faces

# the pattern search's steps, in units of the step length: the 26 directions to the
# neighbours of a cube's centre at lengths 1, 1/2 and 1/4 (their closest surface points
# are the candidates, so no surface normal is needed)
_DIRECTIONS = np.array([d for d in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(d)], dtype=np.float64)
SEARCH_STEPS = np.concatenate(
    [_DIRECTIONS / np.linalg.norm(_DIRECTIONS, axis=1)[:, None] * f for f in (1.0, 0.5, 0.25)]
)
# a fan's (faces turned over, of zero area, crossing or folded flat; faces below the angle;
# smallest angle)
_Score = tuple[int, int, float]


def _better(new: _Score, old: _Score) -> bool:
    """Fewer bad faces; or as many, and no more faces below the angle and no smaller
    smallest angle, one of the two strictly better."""
    if new[0] != old[0]:
        return new[0] < old[0]
    return new[1] <= old[1] and new[2] >= old[2] and (new[1] < old[1] or new[2] > old[2])


def widen_fans(
    vertices: np.ndarray,
    faces: np.ndarray,
    movable: np.ndarray,
    raw_vertices: np.ndarray,
    below_deg: float,
    project: Callable[[int, np.ndarray], np.ndarray],
    allowed: Callable[[np.ndarray], np.ndarray] | None = None,
    rounds: int = 6,
    count_below: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Move each ``movable`` vertex, one after the other, to widen its fan's smallest angle.

    A pattern search: the candidates are ``project``-ed steps in 26 directions, of one, a half
    and a quarter of the vertex's mean edge length (all halved whenever no candidate helps),
    ``rounds`` times; it moves to a candidate whose fan has fewer faces turned over against
    ``raw_vertices``, of zero area, crossing another face of the mesh or folded flat onto a
    neighbour (:func:`spineflow.geometry.measures.coplanar_fold_mask`), or as many and a
    smallest angle no smaller and (with ``count_below``) no more faces below ``below_deg``,
    one of them better (the first such candidate that beats the ones before it, in
    :data:`SEARCH_STEPS` order). A vertex whose fan already has its smallest angle at least
    ``below_deg`` and no such face is left alone; one whose new fan crosses a face of the
    mesh (where the old one did not) goes back.

    Parameters
    ----------
    vertices : (n, 3) float64 world mm.
    faces : (m, 3) int triangles.
    movable : (k,) int the vertices to try, in this order.
    raw_vertices : (n, 3) float64 world mm: the positions whose face normals say which way
        each face must keep facing.
    below_deg : the fans to widen have a triangle below this (degrees).
    project : ``project(vertex, points (p, 3)) -> (p, 3)``: where candidate points of that
        vertex land (e.g. their closest points on a surface), world mm.
    allowed : ``allowed(points (p, 3)) -> (p,) bool``: candidates it refuses are skipped
        (e.g. points inside another structure); None: every candidate.
    rounds : search steps per vertex.
    count_below : a candidate must not have more fan faces below ``below_deg`` either (so
        that widening the worst face never takes another one below it).

    Returns
    -------
    (n, 3) vertices (``vertices`` itself when none moved) and the (j,) int64 vertices moved.
    """
    current = vertices.copy()
    moved = []
    neighbours = edge_neighbour_faces(faces)
    for vertex in np.asarray(movable, dtype=np.int64).tolist():
        rows = np.flatnonzero((faces == vertex).any(axis=1))
        fan = faces[rows]
        raw_normals = face_normals(raw_vertices, fan)
        ring = np.unique(fan[fan != vertex])
        step = float(np.linalg.norm(current[ring] - current[vertex], axis=1).mean())
        # the faces a fan face could cross: the vertex moves at most rounds x step
        corners = current[faces]
        low = current[fan].reshape(-1, 3).min(axis=0) - 2.0 * rounds * step
        high = current[fan].reshape(-1, 3).max(axis=0) + 2.0 * rounds * step
        near = np.flatnonzero(
            np.all(corners.max(axis=1) >= low, axis=1) & np.all(corners.min(axis=1) <= high, axis=1)
        )
        # pairs (fan face, near face) as positions in rows and near; the fan faces are near
        pair_fan = np.repeat(np.arange(len(rows)), len(near))
        pair_near = np.tile(np.arange(len(near)), len(rows))
        distinct = rows[pair_fan] != near[pair_near]
        pair_fan, pair_near = pair_fan[distinct], pair_near[distinct]
        first, second = rows[pair_fan], near[pair_near]
        near_low, near_high = corners[near].min(axis=1), corners[near].max(axis=1)
        fan_in_near = np.searchsorted(near, rows)

        def score(point: np.ndarray, to_beat: _Score | None = None) -> _Score:
            """The fan at ``point``: its bad faces (folds and crossings tested only if it can
            still beat ``to_beat``: more bad faces never make it better), faces below
            ``below_deg`` (with ``count_below``), smallest angle."""
            current[vertex] = point
            normals = face_normals(current, fan)
            bad = turned_or_degenerate_mask(raw_vertices, current, fan, raw_normals, normals)
            angles = smallest_angles(current, fan, normals)
            below = int((angles < below_deg).sum()) if count_below else 0
            smallest = float(angles.min(initial=180.0))

            def may_beat() -> bool:
                return to_beat is None or _better((int(bad.sum()), below, smallest), to_beat)

            if may_beat():
                bad |= coplanar_fold_mask(current, faces, rows, neighbours)
            if may_beat():
                # only pairs whose bounding boxes meet can cross
                fan_corners = current[fan]
                fan_low, fan_high = fan_corners.min(axis=1), fan_corners.max(axis=1)
                near_low[fan_in_near], near_high[fan_in_near] = fan_low, fan_high
                meet = np.all(fan_low[pair_fan] <= near_high[pair_near], axis=1)
                meet &= np.all(fan_high[pair_fan] >= near_low[pair_near], axis=1)
                crossing = faces_intersect(current, faces, first[meet], second[meet])
                bad[pair_fan[meet][crossing]] = True
            return int(bad.sum()), below, smallest

        position = current[vertex].copy()
        before = best = score(position)
        if before[0] == 0 and before[2] >= below_deg:
            continue
        for _ in range(rounds):
            trial = project(vertex, position + step * SEARCH_STEPS)
            keep = np.ones(len(trial), dtype=bool) if allowed is None else allowed(trial)
            found = None
            for point, ok in zip(trial, keep):
                if ok:
                    value = score(point, best)
                    if _better(value, best):
                        best, found = value, point
            if found is not None:
                position = found
            else:
                step /= 2
        current[vertex] = vertices[vertex]
        crossed_before = faces_cross_surface(current, faces, rows)
        current[vertex] = position
        if best != before and (crossed_before or not faces_cross_surface(current, faces, rows)):
            moved.append(vertex)
        else:
            current[vertex] = vertices[vertex]
    return (current if moved else vertices), np.asarray(moved, dtype=np.int64)


def widen_needles(
    vertices: np.ndarray,
    reference: SurfaceIndex,
    free: np.ndarray,
    raw_vertices: np.ndarray,
    needle_deg: float,
    allowed: Callable[[np.ndarray], np.ndarray] | None = None,
    to_box: Callable[[int, np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Move the ``free`` corners of the triangles below ``needle_deg``, turned over against
    raw, of zero area or folded flat onto a neighbour, to widen their fans and turn them back
    (:func:`widen_fans`, no fan face taken below the angle): first on the ``reference``
    surface (closest points), then, with ``to_box``, where a fan is still poor, anywhere
    ``to_box`` lets the vertex go.

    Parameters
    ----------
    vertices : (n, 3) float64 the mesh after its quality step, world mm.
    reference : the surface the vertices stay on (the same faces as the mesh, e.g. the
        smoothed surface before the quality step).
    free : (n,) bool the vertices that may move.
    raw_vertices : (n, 3) float64 the raw positions (which way each face must keep facing).
    needle_deg : triangles below this smallest angle are widened (degrees; 0: none).
    allowed : ``allowed(points (p, 3)) -> (p,) bool``: candidates it refuses are skipped.
    to_box : ``to_box(vertex, points (p, 3)) -> (p, 3)``: the points clipped to that
        vertex's displacement bound, world mm; None: no second pass.

    Returns
    -------
    (n, 3) vertices (``vertices`` itself when none moved) and the (j,) int64 vertices moved.
    """
    none = np.zeros(0, dtype=np.int64)
    if not needle_deg > 0:
        return vertices, none
    faces = reference.mesh.faces

    raw_normals = face_normals(raw_vertices, faces)

    def poor_free_corners(at: np.ndarray) -> np.ndarray:
        normals = face_normals(at, faces)
        poor = smallest_angles(at, faces, normals) < needle_deg
        poor |= turned_or_degenerate_mask(raw_vertices, at, faces, raw_normals, normals)
        poor |= coplanar_fold_mask(at, faces)
        corners = np.unique(faces[poor])
        return corners[free[corners]]

    movable = poor_free_corners(vertices)
    if not len(movable):
        return vertices, none

    def on_reference(vertex: int, points: np.ndarray) -> np.ndarray:
        return closest_points(points, reference)

    widened, moved = widen_fans(
        vertices, faces, movable, raw_vertices, needle_deg, on_reference, allowed, count_below=True
    )
    if to_box is not None:
        movable = poor_free_corners(widened)
        if len(movable):
            widened, boxed = widen_fans(
                widened, faces, movable, raw_vertices, needle_deg, to_box, allowed, count_below=True
            )
            moved = np.union1d(moved, boxed)
    return widened, moved


def voxel_box(
    centres: np.ndarray, affine: np.ndarray, bound_voxels: float
) -> Callable[[int, np.ndarray], np.ndarray]:
    """``to_box(vertex, points (p, 3)) -> (p, 3)``: the points clipped to the box of
    ``bound_voxels`` voxels (along each voxel axis of ``affine``, (4, 4) voxel -> world mm)
    about ``centres[vertex]`` ((n, 3) world mm, e.g. the raw positions), world mm."""
    to_voxel = np.linalg.inv(affine[:3, :3])

    def to_box(vertex: int, points: np.ndarray) -> np.ndarray:
        offset = np.clip((points - centres[vertex]) @ to_voxel.T, -bound_voxels, bound_voxels)
        return centres[vertex] + offset @ affine[:3, :3].T

    return to_box


def not_deeper_than(indexes: Iterable[SurfaceIndex], limit_mm: float) -> Callable[[np.ndarray], np.ndarray]:
    """``allowed(points (p, 3)) -> (p,) bool``: the points (world mm) no more than
    ``limit_mm`` inside any of the closed surfaces ``indexes``."""
    indexes = list(indexes)

    def allowed(points: np.ndarray) -> np.ndarray:
        keep = np.ones(len(points), dtype=bool)
        for index in indexes:
            keep &= inside_depth(points, index) <= limit_mm
        return keep

    return allowed
