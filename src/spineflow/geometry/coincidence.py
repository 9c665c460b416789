"""Vertices at exactly the same coordinates: within one mesh and across two meshes.

Marching cubes of two touching masks puts their contact vertices at bit-identical world
positions; these functions find them (float64 bit patterns, -0.0 read as 0.0).
"""

from __future__ import annotations

import numpy as np


def coordinate_groups(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices with equal coordinates, as ``np.unique(vertices, axis=0)`` groups them.

    Returns
    -------
    group : (n,) int64, the group of each vertex, groups numbered in lexicographic order.
    counts : (g,) int64, vertices per group.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.lexsort(vertices.T[::-1])
    ordered = vertices[order]
    new_group = np.r_[True, np.any(ordered[1:] != ordered[:-1], axis=1)]
    group = np.empty(len(vertices), dtype=np.int64)
    group[order] = np.cumsum(new_group) - 1
    return group, np.diff(np.r_[np.flatnonzero(new_group), len(vertices)])


def _in_box(rows: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Indices of ``rows`` (k, 3) not outside the bounding box of ``box`` (j, 3) along any
    axis (a NaN coordinate on either side keeps the row)."""
    keep = np.ones(len(rows), dtype=bool)
    for axis in range(3):  # column by column: numpy reduces (k, 3) along axis 0 slowly
        column, bounds = rows[:, axis], box[:, axis]
        keep &= ~((column < bounds.min()) | (column > bounds.max()))
    return np.flatnonzero(keep)


def exact_matches(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Int (n,): index of the row of ``targets`` with exactly equal coordinates, or -1.

    ``points`` (n, 3) and ``targets`` (m, 3) in any float dtype, compared as float64 bit
    patterns with -0.0 read as 0.0; among equal target rows the last one is returned.
    """
    points = np.asarray(points, np.float64) + 0.0
    targets = np.asarray(targets, np.float64) + 0.0
    result = np.full(len(points), -1, dtype=np.int64)
    if len(points) == 0 or len(targets) == 0:
        return result
    # only rows inside the other side's bounding box can match
    candidates = _in_box(targets, points)
    if len(candidates) == 0:
        return result
    asked = _in_box(points, targets[candidates])
    # one 24-byte key per row; candidates reversed so a stable sort puts the last of equal
    # rows first, where searchsorted finds it
    row_key = np.dtype((np.void, 3 * 8))
    candidates = candidates[::-1]
    keys = np.ascontiguousarray(targets[candidates]).view(row_key).ravel()
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    wanted = np.ascontiguousarray(points[asked]).view(row_key).ravel()
    found = np.minimum(np.searchsorted(keys, wanted), len(keys) - 1)
    hit = keys[found] == wanted
    result[asked[hit]] = candidates[order[found[hit]]]
    return result
