"""Compile and cache every numba kernel of spineflow once (setup, benchmarks).

numba compiles a kernel at its first call and caches it (``cache=True``); a fresh clone's
first cohort would otherwise pay that in its first jobs. :func:`compile_kernels` calls the
QC kernels on a tetrahedron and meshes and smooths a two-vertebra phantom (2 mm voxels),
which runs the fairing and relaxation kernels.
"""

from __future__ import annotations

import tempfile
from pathlib import Path


def compile_kernels() -> None:
    """Run each numba kernel once on small inputs, so that its compiled code is cached."""
    import numpy as np

    from .pipeline import mesh_subject, smooth_subject
    from .qc.metrics import mean_curvature, self_intersecting_faces
    from .testing.phantom import make_spine_phantom

    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    mean_curvature(vertices, faces)
    self_intersecting_faces(vertices, faces)
    with tempfile.TemporaryDirectory(prefix="spineflow-warm-up-") as folder:
        work = Path(folder)
        phantom = make_spine_phantom(levels=(23, 24), spacing_mm=(2.0, 2.0, 2.0), seed=1)
        phantom.save(work / "src", truth=False)
        mesh_subject("warm-up", work / "src" / "labels.nii.gz", work / "raw")
        smooth_subject("warm-up", work / "raw", work / "smoothed", work / "conv", work / "ifaces")


if __name__ == "__main__":
    compile_kernels()
