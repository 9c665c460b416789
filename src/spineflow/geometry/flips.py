"""Edge flips that widen a surface's poorest triangles without moving any vertex.

A flip replaces the two triangles on an edge by the two on the quad's other diagonal. It
is made only inside one region (the two triangles carry the same ``refs`` value and no
third triangle uses the edge, so lines where regions meet stay as they are), only where
the two new triangles are nearly flat with each other and with the better of the old two
(a needle's own normal is all but arbitrary; the surface moves by a fraction of the
quad's size times the sine of the bend), and only where the smaller of the two
triangles' smallest angles grows.

Vertices are float64 (n, 3) in world mm; triangles int64 (m, 3), consistently oriented.
"""

from __future__ import annotations

import numpy as np

from .measures import face_normals, smallest_angles
from .topology import face_edge_keys


def flip_poor_triangles(
    vertices: np.ndarray,
    triangles: np.ndarray,
    refs: np.ndarray,
    below_deg: float = 10.0,
    max_bend_deg: float = 10.0,
    rounds: int = 3,
) -> tuple[np.ndarray, int]:
    """Flip edges of the triangles whose smallest angle is below ``below_deg``.

    Parameters
    ----------
    vertices : (n, 3) float64 world mm.
    triangles : (m, 3) int node ids, consistently oriented.
    refs : (m,) int region of each triangle; an edge between two regions, or used by
        more than two triangles, is never flipped.
    below_deg : triangles with a smallest angle below this (degrees) are flipped where
        that helps.
    max_bend_deg : the largest angle (degrees) between the two new triangles' normals, and
        between each of them and the normal of the better old triangle.
    rounds : passes over the remaining poor triangles (a triangle is flipped at most once
        a pass).

    Returns
    -------
    triangles : (m, 3) int64, row i still in region ``refs[i]``, same orientation.
    flips : the number of edges flipped.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.array(triangles, dtype=np.int64)
    refs = np.asarray(refs)
    n, m = len(vertices), len(triangles)
    if m == 0:
        return triangles, 0
    cos_bend = np.cos(np.radians(max_bend_deg))
    flips = 0
    for _ in range(rounds):
        angles = smallest_angles(vertices, triangles)
        poor = np.flatnonzero(angles < below_deg)
        if not len(poor):
            break
        keys = face_edge_keys(triangles, n).ravel()  # edge k of row f (k to k + 1): 3 f + k
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
        existing = set(np.unique(sorted_keys).tolist())
        normals = face_normals(vertices, triangles)
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        touched = np.zeros(m, dtype=bool)
        done = 0
        for t in poor[np.argsort(angles[poor])]:
            if touched[t]:
                continue
            best = None
            for k in range(3):
                key = keys[3 * t + k]
                lo, hi = np.searchsorted(sorted_keys, [key, key + 1])
                if hi - lo != 2:
                    continue  # a border or a line where regions meet
                u = int(order[lo] // 3) if order[lo] // 3 != t else int(order[lo + 1] // 3)
                if touched[u] or refs[u] != refs[t]:
                    continue
                a, b, c = (int(x) for x in triangles[t, [k, (k + 1) % 3, (k + 2) % 3]])
                d = int(np.setdiff1d(triangles[u], (a, b))[0])
                if min(c, d) * n + max(c, d) in existing:
                    continue
                new = np.array([[a, d, c], [d, b, c]])
                new_normals = face_normals(vertices, new)
                lengths = np.linalg.norm(new_normals, axis=1)
                if (lengths <= 0).any():
                    continue
                new_normals /= lengths[:, None]
                # a needle's own normal says little: the better of the two is the reference
                reference = normals[u] if angles[u] >= angles[t] else normals[t]
                if (new_normals @ reference < cos_bend).any() or new_normals[0] @ new_normals[1] < cos_bend:
                    continue
                gain = smallest_angles(vertices, new).min() - min(angles[t], angles[u])
                if gain > 1e-6 and (best is None or gain > best[0]):
                    best = (gain, u, new, c, d)
            if best is None:
                continue
            _, u, new, c, d = best
            triangles[t], triangles[u] = new
            existing.add(min(c, d) * n + max(c, d))
            touched[t] = touched[u] = True
            done += 1
        flips += done
        if not done:
            break
    return triangles, flips
