"""Decimated, quantised meshes for the report's 3D viewer (the format of ``qc/view.json``).

A subject view is a JSON-ready dict: for every structure and variant a mesh decimated by
vertex clustering, its vertex positions quantised to uint16 on the subject's bounding box,
per-vertex mean curvature (computed on the full-resolution mesh, averaged per cluster)
quantised to int8, and the endplate / interface mask, each as base64 little-endian bytes
(faces as uint16 when the decimated mesh has at most 65536 vertices, else uint32: ``fi``).
The QC stage (:func:`spineflow.qc.subject.subject_qc`) computes what is encoded here
(curvature, masks, flags, areas); this module only encodes it.
"""

from __future__ import annotations

import base64
import json
import math
import os

import numpy as np

from ..geometry.measures import face_areas
from ..io import atomic
from ..io.ply import SurfaceMesh

CURVATURE_LIMIT = 1.0  # 1/mm, |H| clipped here before int8 quantisation


def cluster_decimate(
    vertices: np.ndarray, faces: np.ndarray, cell_mm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a grid of ``cell_mm`` cubes.

    Returns
    -------
    new_vertices : (k, 3) float64, mean position of each occupied cell's vertices (mm).
    new_faces : (q, 3) int64, faces whose three corners fall in three different cells,
        duplicates removed, orientation kept.
    cluster : (n,) int64, the new vertex of each input vertex (-1 for unreferenced).
    """
    cells = np.floor((vertices - vertices.min(axis=0)) / cell_mm).astype(np.int64)
    # one int64 per cell, ordered as the cells' rows lexicographically
    size = cells.max(axis=0, initial=0) + 1
    _, cluster, counts = np.unique(
        (cells[:, 0] * size[1] + cells[:, 1]) * size[2] + cells[:, 2], return_inverse=True, return_counts=True
    )
    sums = np.stack(
        [np.bincount(cluster, weights=vertices[:, k], minlength=len(counts)) for k in range(3)], axis=1
    )
    new_vertices = sums / counts[:, None]
    mapped = cluster[faces]
    keep = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    mapped = mapped[keep]
    canonical = np.sort(mapped, axis=1)
    k = len(new_vertices)
    _, first = np.unique((canonical[:, 0] * k + canonical[:, 1]) * k + canonical[:, 2], return_index=True)
    mapped = mapped[np.sort(first)]
    used = np.flatnonzero(np.bincount(mapped.reshape(-1), minlength=k))
    renumber = np.full(len(new_vertices), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    return new_vertices[used], renumber[mapped], renumber[cluster]


def cluster_mean(values: np.ndarray, cluster: np.ndarray, n_clusters: int) -> np.ndarray:
    """Mean of ``values`` (n,) per cluster id (vertices with cluster -1 or NaN ignored)."""
    ok = (cluster >= 0) & np.isfinite(values)
    sums = np.bincount(cluster[ok], weights=values[ok], minlength=n_clusters)
    counts = np.bincount(cluster[ok], minlength=n_clusters)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def mesh_view(
    mesh: SurfaceMesh,
    curvature: np.ndarray | None,
    mask: np.ndarray | None,
    origin: np.ndarray,
    scale: float,
    faces_target: int,
    area: float | None = None,
) -> dict:
    """One decimated, quantised mesh of the viewer (see the module docstring); ``area`` is
    the mesh's surface area in mm^2 when already known."""
    area = float(face_areas(mesh.vertices, mesh.faces).sum()) if area is None else area
    cell = math.sqrt(2.0 * area / max(faces_target, 4)) if area > 0 else 1.0
    vertices, faces, cluster = cluster_decimate(mesh.vertices, mesh.faces, cell)
    n = len(vertices)
    curvature = np.zeros(len(mesh.vertices)) if curvature is None else curvature
    h = cluster_mean(curvature, cluster, n)
    m = cluster_mean(np.zeros(len(mesh.vertices)) if mask is None else mask.astype(float), cluster, n)
    quantised = np.clip(np.round((vertices - origin) / scale), 0, 65535)
    return {
        "n": int(n),
        "p": _b64(quantised, "<u2"),
        "fi": "u2" if n <= 65536 else "u4",
        "f": _b64(faces, "<u2" if n <= 65536 else "<u4"),
        "h": _b64(np.round(np.clip(h / CURVATURE_LIMIT, -1, 1) * 127), "i1"),
        "m": _b64(m >= 0.5, "u1"),
    }


def subject_view(
    subject: str,
    meshes: dict[str, dict[str, SurfaceMesh]],
    curvatures: dict[str, dict[str, np.ndarray]],
    flags: dict[str, str] | None = None,
    faces_per_structure: int | None = None,
    areas: dict[str, dict[str, float]] | None = None,
    masks: dict[str, np.ndarray | None] | None = None,
) -> dict:
    """Viewer data of one subject.

    Parameters
    ----------
    subject : subject id.
    meshes : structure -> variant -> full-resolution mesh, structures in display order
        (craniocaudal from the QC stage).
    curvatures : structure -> variant -> (n,) mean curvature in 1/mm (missing: zeros).
    flags : structure -> ok / warn / fail, shown by the viewer's flag colouring.
    faces_per_structure : target triangle count of each decimated mesh (default the
        repository config's ``qc.view_faces_per_structure``).
    areas : structure -> variant -> surface area in mm^2 (the QC ``area_mm2``), computed
        here when missing.
    masks : structure -> (n,) bool endplate (vertebra) / interface (disc) mask of the
        smoothed mesh, applied to every variant with the same vertex count (missing: none).

    Returns
    -------
    dict ``{"subject", "origin" (3,) mm, "scale" mm per uint16 step, "h_limit" 1/mm,
    "faces_per_structure", "structures": [{"name", "kind", "flag", "variants": {variant:
    mesh_view}}]}``.
    """
    if faces_per_structure is None:
        from ..config import default_config

        faces_per_structure = int(default_config()["qc"]["view_faces_per_structure"])
    points = [m.vertices for variants in meshes.values() for m in variants.values() if len(m.vertices)]
    if not points:
        return {
            "subject": subject,
            "origin": [0.0, 0.0, 0.0],
            "scale": 1.0,
            "h_limit": CURVATURE_LIMIT,
            "structures": [],
        }
    stacked = np.concatenate(points)
    origin = stacked.min(axis=0)
    scale = max(float((stacked.max(axis=0) - origin).max()) / 65535.0, 1e-6)
    structures = []
    for name in meshes:
        mask = (masks or {}).get(name)
        views = {}
        for variant, mesh in meshes[name].items():
            variant_mask = mask if mask is not None and len(mask) == len(mesh.vertices) else None
            views[variant] = mesh_view(
                mesh,
                curvatures.get(name, {}).get(variant),
                variant_mask,
                origin,
                scale,
                faces_per_structure,
                (areas or {}).get(name, {}).get(variant),
            )
        structures.append(
            {
                "name": name,
                "kind": name.split("-")[0],
                "flag": (flags or {}).get(name, "ok"),
                "variants": views,
            }
        )
    return {
        "subject": subject,
        "origin": origin.tolist(),
        "scale": scale,
        "h_limit": CURVATURE_LIMIT,
        "faces_per_structure": faces_per_structure,
        "structures": structures,
    }


def write_json_atomic(data: dict, path: str | os.PathLike) -> None:
    """Write ``data`` as compact JSON through a temporary sibling and ``os.replace``."""
    atomic.write_text(path, json.dumps(data, separators=(",", ":"), allow_nan=False))
