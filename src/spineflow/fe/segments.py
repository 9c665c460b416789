"""Functional spinal units: one vertebra - disc - vertebra model cut from the stack.

A segment is a disc with its two bonded vertebrae: their tetrahedra, nodes and boundary
triangles taken from the subject's stack mesh unchanged (renumbered), so a segment model
and the stack agree node for node on the structures they share. Named by levels,
``segment-L4-L5`` (upper vertebra first).
"""

from __future__ import annotations

import numpy as np

from ..io.labels import LEVEL_NAMES
from .tetra import TetMesh
from .writers import craniocaudal_key


def segment_name(upper: int, lower: int) -> str:
    """``segment-L4-L5`` for vertebra labels 23 and 24."""
    return f"segment-{LEVEL_NAMES.get(upper, upper)}-{LEVEL_NAMES.get(lower, lower)}"


def submesh(mesh: TetMesh, labels: list[int]) -> TetMesh:
    """The structures ``labels`` of ``mesh`` as a mesh of their own (nodes renumbered in
    their original order; bonded pairs among them kept)."""
    keep = np.isin(mesh.labels, labels)
    used = np.unique(mesh.elements[keep])
    renumber = np.full(len(mesh.nodes), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    names = {label: mesh.names[label] for label in labels}
    surfaces = {name: renumber[mesh.surfaces[name]] for name in names.values()}
    pairs = [(d, v) for d, v in mesh.pairs if d in labels and v in labels]
    return TetMesh(mesh.nodes[used], renumber[mesh.elements[keep]], mesh.labels[keep], names, surfaces, pairs)


def segment_meshes(mesh: TetMesh) -> dict[str, TetMesh]:
    """Every disc bonded to two vertebrae, with them: ``{segment name: mesh}``, cranial first."""
    segments = {}
    for disc in sorted({d for d, _ in mesh.pairs}, key=craniocaudal_key):
        vertebrae = sorted({v for d, v in mesh.pairs if d == disc}, key=craniocaudal_key)
        if len(vertebrae) != 2:
            continue
        upper, lower = vertebrae
        segments[segment_name(upper, lower)] = submesh(mesh, [upper, disc, lower])
    return segments
