"""Shared fixtures: the bundled real samples (tests/data/real, see its README for provenance)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data" / "real"
MRI = DATA / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz"
CT = DATA / "tptbox_ct" / "sub-ct_seg-vert_label-22_msk.nii.gz"
TOTALSEG = DATA / "totalseg_ct" / "example_ct_totalseg.nii.gz"
TOTALSEG_DISCS = DATA / "totalseg_ct" / "example_ct_totalseg_vertebrae_body.nii.gz"
VERSE004 = DATA / "verse" / "sub-verse004_seg-vert_msk.nii.gz"
VERSE014 = DATA / "verse" / "sub-verse014_seg-vert_msk.nii.gz"


def edge_counts(faces: np.ndarray) -> tuple[int, int, int]:
    """(boundary edges, non-manifold edges, directed edges used twice) of a triangle mesh."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    _, directed_counts = np.unique(directed, axis=0, return_counts=True)
    return int((counts == 1).sum()), int((counts > 2).sum()), int((directed_counts > 1).sum())


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (mm^3), positive for outward faces."""
    triangles = vertices[faces]
    return float(
        np.einsum("ij,ij->i", triangles[:, 0], np.cross(triangles[:, 1], triangles[:, 2])).sum() / 6.0
    )


def tilted_plane_grid():
    """A 30 x 30 x 20 grid of 1 x 1 x 2 mm voxels and the plane tilted 12 degrees through it.

    Returns (spacing mm (3,), shape, voxel indices (30, 30, 20, 3), unit plane normal (3,),
    height of each voxel centre along the normal in mm (30, 30, 20)).
    """
    spacing = np.array([1.0, 1.0, 2.0])
    shape = (30, 30, 20)
    index = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
    normal = np.array([np.sin(np.radians(12.0)), 0.1, 1.0])
    normal /= np.linalg.norm(normal)
    return spacing, shape, index, normal, (index * spacing) @ normal


@pytest.fixture(scope="session")
def real_samples():
    return {
        "mri": MRI,
        "ct": CT,
        "totalseg": TOTALSEG,
        "totalseg_discs": TOTALSEG_DISCS,
        "verse004": VERSE004,
        "verse014": VERSE014,
    }


def stored_case_mesh(case, key: str, vertices: str = "raw"):
    """The mesh ``key`` (e.g. ``disc110``) of a stored case (``tests/data/*/*/case.npz``,
    loaded): its ``{key}_{vertices}_vertices`` (world mm), ``{key}_faces`` and vertex
    properties ``outside_label`` and ``edge_axis``."""
    from spineflow.io.ply import SurfaceMesh

    data = {k: case[f"{key}_{k}"] for k in ("outside_label", "edge_axis")}
    return SurfaceMesh(case[f"{key}_{vertices}_vertices"], case[f"{key}_faces"].astype(np.int64), data)
