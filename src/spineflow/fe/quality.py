"""Tetrahedron quality: dihedral angles, inverted elements, per-structure FE QC rows."""

from __future__ import annotations

import numpy as np

from .tetra import TetMesh, signed_volumes

# faces opposite corner 0..3, outward for a positively oriented tet
_FACES = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))


def min_dihedral_deg(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E,) smallest of the six dihedral angles (degrees) of each tet (corners (E, >=4))."""
    corners = nodes[tets[:, :4]]
    normals = []
    for a, b, c in _FACES:
        n = np.cross(corners[:, b] - corners[:, a], corners[:, c] - corners[:, a])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        normals.append(n / np.where(length > 0, length, 1.0))
    smallest = np.full(len(tets), 180.0)
    for i in range(4):
        for j in range(i + 1, 4):
            cosine = np.clip(-np.einsum("ij,ij->i", normals[i], normals[j]), -1.0, 1.0)
            smallest = np.minimum(smallest, np.degrees(np.arccos(cosine)))
    return smallest


def tet_edge_lengths_mm(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E, 6) lengths (mm) of the six corner edges of each tet (corners (E, >=4))."""
    corners = nodes[tets[:, :4]]
    pairs = ((0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3))
    return np.stack([np.linalg.norm(corners[:, a] - corners[:, b], axis=1) for a, b in pairs], axis=1)


def quality_rows(mesh: TetMesh, subject: str = "") -> list[dict]:
    """One FE QC row per structure: ``tets``, ``fe_edge_mean_mm`` / ``fe_edge_max_mm`` (mean
    and longest corner-to-corner edge of its tets, mm), ``fe_min_dihedral_deg``,
    ``fe_pct_below_10deg``, ``fe_pct_below_5deg``, ``fe_inverted`` (signed volume <= 0 in
    the written order), plus a ``structure == 'all'`` row for the whole mesh."""
    angles = min_dihedral_deg(mesh.nodes, mesh.elements)
    lengths = tet_edge_lengths_mm(mesh.nodes, mesh.elements)
    volumes = signed_volumes(mesh.nodes, mesh.elements)
    rows = []
    groups = [(mesh.names[label], mesh.labels == label) for label in sorted(mesh.names)]
    groups.append(("all", np.ones(len(mesh.labels), dtype=bool)))
    for name, mask in groups:
        count = int(mask.sum())
        rows.append(
            {
                "subject": subject,
                "structure": name,
                "fe_element_type": mesh.element_type,
                "fe_tets": count,
                "fe_nodes": int(len(np.unique(mesh.elements[mask]))),
                "fe_min_dihedral_deg": float(angles[mask].min()) if count else float("nan"),
                "fe_pct_below_10deg": 100.0 * float((angles[mask] < 10.0).mean()) if count else 0.0,
                "fe_pct_below_5deg": 100.0 * float((angles[mask] < 5.0).mean()) if count else 0.0,
                "fe_inverted": int((volumes[mask] <= 0).sum()),
                "fe_volume_mm3": float(volumes[mask].sum()),
                "fe_edge_mean_mm": float(lengths[mask].mean()) if count else float("nan"),
                "fe_edge_max_mm": float(lengths[mask].max()) if count else float("nan"),
            }
        )
    return rows
