"""Each job imports only what it uses: checked on the modules a fresh process has loaded."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = (
    "open3d",
    "open3d.visualization",
    "dash",
    "plotly",
    "pymeshlab",
    "numba",
    "pandas",
    "skimage",
    "nibabel",
    "scipy.ndimage",
)


def _loaded(code: str) -> set[str]:
    script = code + f"\nimport json, sys\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    result = subprocess.run(
        [sys.executable, "-c", script], check=True, capture_output=True, text=True, timeout=300
    )
    return set(json.loads(result.stdout.strip().splitlines()[-1]))


def test_job_scripts_import_no_heavy_library_before_their_stage_runs():
    # what every workflow script imports at its top
    loaded = _loaded(
        "from spineflow.pipeline import mesh_subject, smooth_subject, qc_subject, "
        "cohort_report\nfrom spineflow.stage import run_isolated\n"
        "from spineflow.workflow_support import logged"
    )
    assert loaded == set(), loaded
    # the QC modules bring pandas (their tables), not the libraries their functions import
    loaded = _loaded(
        "import spineflow.qc.metrics\nimport spineflow.qc.curvature\nimport spineflow.geometry.distance"
    )
    assert loaded == {"pandas"}, loaded


def test_report_modules_need_neither_meshing_nor_numba():
    assert _loaded("import spineflow.report") <= {"pandas"}


def test_open3d_comes_without_its_visualisation_package():
    code = (
        "import numpy as np\nfrom spineflow.geometry.distance import surface_distance\n"
        "from spineflow.io.ply import SurfaceMesh\n"
        "mesh = SurfaceMesh(np.eye(3), np.array([[0, 1, 2]]))\n"
        "d = surface_distance(np.zeros((1, 3)), mesh)\n"
        "assert abs(d[0] - 3 ** -0.5) < 1e-6, d"
    )
    loaded = _loaded(code)
    assert "open3d" in loaded
    assert not loaded & {"open3d.visualization", "dash", "plotly"}, loaded
    # and anyone may still import the real visualisation package afterwards
    later = _loaded(
        code + "\nimport open3d.visualization\nassert hasattr(open3d.visualization, 'draw_plotly')"
    )
    assert "open3d.visualization" in later


def test_report_imports_no_qc_computation_module():
    # the report reads QC outputs: it needs the metrics table's definitions, not the QC code
    code = (
        "import sys\nimport spineflow.report\n"
        "print(sorted(m for m in sys.modules if m.startswith('spineflow.qc')))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, timeout=300
    )
    assert result.stdout.strip().splitlines()[-1] == "['spineflow.qc', 'spineflow.qc.table']"
