"""Pre-solver conformity check of a tetrahedral model.

What a solver does not tell: CalculiX solves a model whose disc shares no nodes with its
vertebrae, finishes normally and reports a reaction of 0. This check runs before any
solver and fails on

- disc-vertebra contacts whose area is not made of shared triangles: a boundary triangle
  of one lying on the other's boundary (centroid and corners within ``tol_mm``) but not
  one of its triangles is unshared contact; a contact with less than
  ``min_shared_fraction`` of its area shared fails;
- two distinct nodes at one place (within ``tol_mm``) where one of them belongs to a disc;
- a bonded disc-vertebra pair with no shared triangle at all.

It also measures, per pair, the contact area made of shared triangles.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .tetra import MAX_FACE_KEY_NODES, TetMesh, _face_key

_TET_FACES = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))


class InterfaceError(ValueError):
    """A model whose disc-vertebra interfaces are not conforming (message lists why)."""


def boundary_faces(mesh: TetMesh, label: int) -> tuple[np.ndarray, np.ndarray]:
    """Boundary triangles of one structure's tets: (faces (m, 3) outward corner node ids,
    element index (m,) and local face number 0..3 stacked as (m, 2))."""
    index = np.flatnonzero(mesh.labels == label)
    tets = mesh.elements[index, :4]
    faces = np.concatenate([tets[:, list(f)] for f in _TET_FACES])
    owner = np.concatenate([np.stack([index, np.full(len(index), k)], 1) for k in range(4)])
    _, inverse, counts = np.unique(_face_key(faces), return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    return faces[once], owner[once]


def _area(nodes: np.ndarray, faces: np.ndarray) -> np.ndarray:
    t = nodes[faces]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _distance_to_surface(nodes: np.ndarray, faces: np.ndarray):
    """A function of points (k, 3) giving their distances (k,) (mm) to the triangles
    ``faces`` over ``nodes`` (open3d, float32; the surface's search tree built once)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(nodes.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))

    def distance(points: np.ndarray) -> np.ndarray:
        query = o3d.core.Tensor(points.astype(np.float32))
        return scene.compute_distance(query).numpy().astype(np.float64)

    return distance


def _on_surface(nodes: np.ndarray, faces: np.ndarray, other: np.ndarray, tol_mm: float) -> np.ndarray:
    """(m,) bool: triangles ``faces`` lying on the surface ``other`` (centroid and all three
    corners within ``tol_mm``). A triangle that only crosses or grazes it is not contact."""
    on = np.zeros(len(faces), dtype=bool)
    if len(faces) == 0 or len(other) == 0:
        return on
    centres = nodes[faces].mean(1)
    # only a centroid within tol_mm of the other surface's bounding box can be on it
    other_nodes = nodes[other.ravel()]
    low, high = other_nodes.min(0) - 2 * tol_mm, other_nodes.max(0) + 2 * tol_mm
    near = np.flatnonzero(((centres >= low) & (centres <= high)).all(axis=1))
    if len(near) == 0:
        return on
    distance = _distance_to_surface(nodes, other)
    on[near] = distance(centres[near]) <= tol_mm
    index = np.flatnonzero(on)
    if len(index):
        corners = distance(nodes[faces[index]].reshape(-1, 3))
        on[index] = (corners.reshape(-1, 3) <= tol_mm).all(axis=1)
    return on


def interface_report(mesh: TetMesh, tol_mm: float = 1e-3) -> dict:
    """Per disc-vertebra pair: shared triangles and their area, unshared contact triangles
    (boundary triangles of one within ``tol_mm`` of the other's boundary but not shared)
    and the shared fraction of the contact area; plus the coincident distinct node pairs
    touching a disc. Pairs are every disc with every vertebra whose bounding boxes meet.

    Returns ``{"pairs": {"DISC_VERT": {...}}, "coincident_disc_nodes": int}``.
    """
    if len(mesh.elements) and int(mesh.elements[:, :4].max()) >= MAX_FACE_KEY_NODES:
        # only corner nodes make faces: a C3D10 model's midside nodes come after them
        raise ValueError(f"interface check supports up to {MAX_FACE_KEY_NODES} corner nodes")
    corner = mesh.elements[:, :4]
    boundary = {label: boundary_faces(mesh, label)[0] for label in mesh.names}
    discs = [label for label in mesh.names if label >= 100]
    vertebrae = [label for label in mesh.names if label < 100]
    report: dict = {"pairs": {}}
    for d in discs:
        fd = boundary[d]
        box_d = mesh.nodes[fd.ravel()].min(0) - tol_mm, mesh.nodes[fd.ravel()].max(0) + tol_mm
        for v in vertebrae:
            fv = boundary[v]
            lo, hi = mesh.nodes[fv.ravel()].min(0), mesh.nodes[fv.ravel()].max(0)
            if np.any(lo > box_d[1]) or np.any(hi < box_d[0]):
                continue
            kd, kv = _face_key(fd), _face_key(fv)
            shared_d, shared_v = np.isin(kd, kv), np.isin(kv, kd)
            cand_d, cand_v = fd[~shared_d], fv[~shared_v]
            near_d, near_v = (
                _on_surface(mesh.nodes, cand_d, fv, tol_mm),
                _on_surface(mesh.nodes, cand_v, fd, tol_mm),
            )
            shared_area = float(_area(mesh.nodes, fd[shared_d]).sum())
            unshared_area = 0.5 * float(
                _area(mesh.nodes, cand_d[near_d]).sum() + _area(mesh.nodes, cand_v[near_v]).sum()
            )
            if not shared_d.any() and not near_d.any() and not near_v.any():
                if (d, v) not in mesh.pairs:
                    continue
            total = shared_area + unshared_area
            report["pairs"][f"{d}_{v}"] = {
                "disc": d,
                "vertebra": v,
                "bonded": (d, v) in mesh.pairs,
                "shared_faces": int(shared_d.sum()),
                "shared_area_mm2": shared_area,
                "unshared_contact_faces": int(near_d.sum() + near_v.sum()),
                "unshared_contact_area_mm2": unshared_area,
                "shared_fraction": shared_area / total if total > 0 else 0.0,
                "interface_nodes": int(len(np.unique(fd[shared_d]))),
            }
    disc_nodes = np.unique(corner[mesh.labels >= 100])
    used = np.unique(corner)
    tree = cKDTree(mesh.nodes[used])
    close = tree.query_pairs(tol_mm, output_type="ndarray")
    is_disc = np.isin(used, disc_nodes)
    report["coincident_disc_nodes"] = (
        int((is_disc[close[:, 0]] | is_disc[close[:, 1]]).sum()) if len(close) else 0
    )
    return report


def check_conforming(
    mesh: TetMesh, tol_mm: float = 1e-3, subject: str = "", min_shared_fraction: float = 0.999
) -> dict:
    """Run :func:`interface_report` and raise :class:`InterfaceError` when a contact's
    shared fraction of area is below ``min_shared_fraction``, distinct nodes coincide on a
    disc, or a bonded pair has no shared triangle. Returns the report otherwise (its
    ``unshared_contact_faces`` may then list a few rim triangles, see the README)."""
    report = interface_report(mesh, tol_mm)
    problems = []
    for key, pair in report["pairs"].items():
        name = f"disc {pair['disc']} / vertebra {pair['vertebra']}"
        if pair["shared_fraction"] < min_shared_fraction:
            problems.append(
                f"{name}: {pair['unshared_contact_faces']} contact triangles "
                f"not shared ({pair['unshared_contact_area_mm2']:.1f} mm2)"
            )
        if pair["bonded"] and pair["shared_faces"] == 0:
            problems.append(f"{name}: no shared triangle")
    if report["coincident_disc_nodes"]:
        problems.append(f"{report['coincident_disc_nodes']} pairs of distinct nodes at one place on a disc")
    if problems:
        prefix = f"subject {subject}: " if subject else ""
        raise InterfaceError(prefix + "unshared interface: " + "; ".join(problems))
    return report
