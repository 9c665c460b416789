"""Speed benchmark: per-stage wall time, CPU time and peak memory, against a one-pass reference.

Run on demand from the repository root (not part of the tests)::

    .venv/bin/python benchmarks/speed.py [--repeats 3] [--inputs phantom-1mm,mri,...]
        [--presets default,paper] [--out benchmarks/results/speed.csv]
        [--compare benchmarks/baseline_speed.csv] [--write-baseline] [--profile]
        [--nice -20] [--cpu 1]

Inputs (``--inputs``, default all): synthetic full spines C3-L5 (22 vertebrae, 21 discs)
from :func:`spineflow.testing.phantom.make_spine_phantom` at 1 mm and 0.5 mm isotropic (PIR,
seed 0; generated once into ``--cache``, not timed), and the bundled real samples of
``tests/data/real`` in their schemes (``mri``, ``ct``, ``totalseg``, ``verse004``,
``verse014``).

Every measured run is a fresh child process of this script, pinned to one core
(``taskset -c CPU`` when available) with ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``,
``MKL_NUM_THREADS``, ``NUMEXPR_NUM_THREADS`` = 1 and VTK's SMP backend set to
``Sequential``; imports are timed apart from the stages. ``--nice -20`` (root) runs each
child in its own session at the highest priority (process and scheduler autogroup), so
that on a shared machine the pinned core is nearly its own and wall time approaches CPU
time. Per repeat it runs:

``spineflow`` chain
    the workflow's own stage functions (:mod:`spineflow.pipeline`: ``mesh_subject``,
    ``smooth_subject``, ``qc_subject``, ``cohort_report``) on the subject, with the
    package functions they call wrapped by timers, giving the rows
    ``load`` (``load_label_map``), ``mesh`` (rest of ``mesh_subject``: marching cubes,
    fragment policy, writing the raw PLYs), ``vertebra`` (``smooth_vertebra`` and the
    disc raycasting scenes it queries), ``conventional`` (HC Laplace baseline and writing
    it), ``disc`` (``smooth_disc`` + interface CSVs), ``smooth_io`` (rest of
    ``smooth_subject``: reading raw PLYs, writing smoothed PLYs and manifests), ``qc``,
    ``report`` (cohort report of this one subject), ``total`` (all of them) and
    ``mesh_smooth_snap`` = load + mesh + vertebra + disc + smooth_io: NIfTI in, smoothed
    vertebrae and snapped discs on disk (everything but the conventional baseline, QC and
    report), the quantity compared with the reference. ``--presets`` runs the chain with
    each named smoothing and disc preset of ``config/config.yaml`` (``default``, ``paper``;
    column ``preset``).
``reference`` (one pass, VTK)
    nibabel load of the same canonical label map, ``vtkSurfaceNets3D`` on all labels at
    once (triangles, its own smoothing off), ``vtkWindowedSincPolyDataFilter`` (as 3D
    Slicer exports models: 20 iterations, pass band 10^(-4 x 0.5), boundary and feature-
    edge smoothing off, non-manifold smoothing on, normalised coordinates), then split per
    label with numpy on the ``BoundaryLabels`` cell data (faces whose second label is the
    structure are flipped, so every mesh is closed and outward) and one binary PLY per
    label (:func:`spineflow.io.ply.write_ply`). Rows ``load``, ``surface_nets``,
    ``windowed_sinc``, ``split_write``, ``total``.

Times: wall (``time.perf_counter``) and CPU (``time.process_time``: user + system of
the whole child process), medians over ``--repeats``. Memory: ``peak_rss_mb`` is the
peak resident set size of the child process during that stage, read from Linux's
``VmHWM`` (reset before each stage via ``/proc/self/clear_refs``), maximum over the
repeats; the ``process`` row has the child's peak RSS over its whole life (the maximum
of every VmHWM reading, imports included; not ``ru_maxrss``, which Linux carries over from
the parent across fork and exec), its CPU time (``getrusage``) and, as ``wall_s``, its
import time. RSS counts the imported libraries (numpy,
scipy, open3d, pymeshlab, VTK: 100-350 MB) as well as the data.

The CSV has one row per input, pipeline and stage; every row also describes the machine
(CPU model, cores, RAM, Python, numpy/scipy/VTK versions, BLAS, thread variables, load
average before and after that input) and the git commit measured. ``--compare BASELINE``
prints the ratio of each stage's median wall and CPU time to the baseline's and flags stages slower than
``--threshold`` (1.5) times the baseline by more than ``--min-seconds`` (0.1 s) on
``--clock`` (``cpu``, the default: a single-threaded process's CPU time barely moves
when other work shares the machine, its wall time does: 4x here at load average 7); the
exit status is 1 when a stage is flagged. ``--write-baseline`` writes the results to
``benchmarks/baseline_speed.csv`` too. ``--profile`` also runs each spineflow chain
once under cProfile and writes the top functions to ``<out folder>/profile-<input>.txt``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Iterator

REPO = Path(__file__).resolve().parents[1]
REAL = REPO / "tests" / "data" / "real"
BASELINE = REPO / "benchmarks" / "baseline_speed.csv"
DEFAULT_OUT = REPO / "benchmarks" / "results" / "speed.csv"

# name -> how to get it: a phantom (spacing in mm; seed and orientation other than the
# defaults below if given) or a real file with its scheme.
INPUTS: dict[str, dict[str, Any]] = {
    "phantom-1mm": {"phantom": 1.0},
    "phantom-0.5mm": {"phantom": 0.5},
    # heavier: about 270,000 raw vertices, like a real 1 mm full spine's 278,000 (issue 15)
    "phantom-0.9mm-ras": {"phantom": 0.9, "seed": 7, "orientation": "RAS"},
    "mri": {"path": REAL / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz", "scheme": "spineps"},
    "ct": {"path": REAL / "tptbox_ct" / "sub-ct_seg-vert_label-22_msk.nii.gz", "scheme": "spineps"},
    "totalseg": {
        "path": REAL / "totalseg_ct" / "example_ct_totalseg.nii.gz",
        "scheme": "totalsegmentator",
        "discs": REAL / "totalseg_ct" / "example_ct_totalseg_vertebrae_body.nii.gz",
    },
    "verse004": {"path": REAL / "verse" / "sub-verse004_seg-vert_msk.nii.gz", "scheme": "verse"},
    "verse014": {"path": REAL / "verse" / "sub-verse014_seg-vert_msk.nii.gz", "scheme": "verse"},
}
PHANTOM_LEVELS = (3, 24)  # C3-L5
PHANTOM_SEED = 0
PHANTOM_ORIENTATION = "PIR"

SPINEFLOW_STAGES = (
    "load",
    "mesh",
    "vertebra",
    "conventional",
    "disc",
    "smooth_io",
    "qc",
    "report",
    "total",
    "mesh_smooth_snap",
    "fe",
)
REFERENCE_STAGES = ("load", "surface_nets", "windowed_sinc", "split_write", "total")
SINC_ITERATIONS = 20
SINC_PASS_BAND = 10.0 ** (-4.0 * 0.5)  # 3D Slicer's smoothing factor 0.5

THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "VTK_SMP_MAX_THREADS",
)

COLUMNS = (
    "input",
    "preset",
    "pipeline",
    "stage",
    "wall_s",
    "cpu_s",
    "peak_rss_mb",
    "repeats",
    "wall_s_runs",
    "status",
    "ratio_to_reference",
    "cpu_ratio_to_reference",
    "voxels",
    "spacing_mm",
    "structures",
    "vertices",
    "cpu_model",
    "cores",
    "ram_gb",
    "python",
    "numpy",
    "scipy",
    "vtk",
    "blas",
    "threads",
    "pinned_cpu",
    "nice",
    "loadavg_before",
    "loadavg_after",
    "date_utc",
    "commit",
)


# ------------------------------------------------------------------ in the child process


def _vm_hwm_mb() -> float:
    """Peak resident set size of this process since the last reset (MB), Linux VmHWM."""
    try:
        with open("/proc/self/status") as stream:
            for line in stream:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _reset_hwm() -> None:
    with contextlib.suppress(OSError):
        with open("/proc/self/clear_refs", "w") as stream:
            stream.write("5")


class Meter:
    """Wall, CPU and peak RSS per named scope (scopes nest; a scope's peak covers its
    inner scopes), accumulated over repeated entries of the same name."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.peak: dict[str, float] = defaultdict(float)
        self._open: list[list] = []
        self.max_seen = 0.0  # the process's peak over every checkpoint (resets hide it)

    def _checkpoint(self) -> None:
        peak = _vm_hwm_mb()
        _reset_hwm()
        self.max_seen = max(self.max_seen, peak)
        for entry in self._open:
            entry[1] = max(entry[1], peak)

    @contextlib.contextmanager
    def scope(self, name: str) -> Iterator[None]:
        self._checkpoint()
        entry = [name, 0.0]
        self._open.append(entry)
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.wall[name] += time.perf_counter() - wall
            self.cpu[name] += time.process_time() - cpu
            self._checkpoint()
            self._open.remove(entry)
            self.peak[name] = max(self.peak[name], entry[1])

    def wrap(self, module, attribute: str, name: str, within: str | None = None) -> None:
        """Replace ``module.attribute`` by the same function timed as scope ``name``;
        with ``within``, timed only when called directly inside scope ``within``."""
        function = getattr(module, attribute)

        def timed(*args, **kwargs):
            if within is not None and (not self._open or self._open[-1][0] != within):
                return function(*args, **kwargs)
            with self.scope(name):
                return function(*args, **kwargs)

        setattr(module, attribute, timed)


def spineflow_rows(meter: Meter) -> dict[str, dict[str, float]]:
    """Stage rows {stage: {wall_s, cpu_s, peak_rss_mb}} from a spineflow chain's scopes."""

    def row(wall, cpu, peak):
        return {"wall_s": wall, "cpu_s": cpu, "peak_rss_mb": peak}

    w, c, p = meter.wall, meter.cpu, meter.peak
    inner = ("vertebra", "conventional", "disc")
    rows = {
        "load": row(w["load"], c["load"], p["load"]),
        "mesh": row(w["mesh_subject"] - w["load"], c["mesh_subject"] - c["load"], p["mesh_subject"]),
        **{name: row(w[name], c[name], p[name]) for name in inner},
        "smooth_io": row(
            w["smooth_subject"] - sum(w[n] for n in inner),
            c["smooth_subject"] - sum(c[n] for n in inner),
            p["smooth_subject"],
        ),
        "qc": row(w["qc_subject"], c["qc_subject"], p["qc_subject"]),
        "report": row(w["cohort_report"], c["cohort_report"], p["cohort_report"]),
        # the FE stage (spineflow.fe.stage.fe_subject), timed apart: not in "total"
        "fe": row(w.get("fe_subject", 0.0), c.get("fe_subject", 0.0), p.get("fe_subject", 0.0)),
    }
    stages = ("mesh_subject", "smooth_subject", "qc_subject", "cohort_report")
    rows["total"] = row(sum(w[s] for s in stages), sum(c[s] for s in stages), max(p[s] for s in stages))
    part = ("load", "mesh", "vertebra", "disc", "smooth_io")
    rows["mesh_smooth_snap"] = row(
        sum(rows[s]["wall_s"] for s in part),
        sum(rows[s]["cpu_s"] for s in part),
        max(p["mesh_subject"], p["smooth_subject"]),
    )
    return rows


def child_spineflow(spec: dict) -> dict:
    """One spineflow chain on ``spec`` (segmentation, scheme, discs, work folder)."""
    wall, cpu = time.perf_counter(), time.process_time()
    from spineflow.geometry._open3d import open3d  # as the smooth and QC stages import it

    open3d()
    import spineflow.geometry._kernels  # noqa: F401  (numba and its cached kernels, by the QC stage)
    import spineflow.discs.conforming as discs
    import spineflow.pipeline as pipeline
    import spineflow.report  # noqa: F401  (imported by the QC and report stages)
    import spineflow.smoothing.vertebra as vertebra
    from spineflow.config import workflow_config

    import_wall, import_cpu = time.perf_counter() - wall, time.process_time() - cpu

    # Every module is imported before wrapping, so only the stage functions' own calls
    # (looked up in these modules at call time) are timed, never a module's inner calls.
    meter = Meter()
    meter.wrap(pipeline, "load_label_map", "load", within="mesh_subject")
    for module, attribute, name in (
        (vertebra, "smooth_vertebra", "vertebra"),
        (vertebra, "conventional_vertebra", "conventional"),
        (discs, "smooth_disc", "disc"),
        (discs, "write_interface", "disc"),
    ):
        meter.wrap(module, attribute, name, within="smooth_subject")
    write_ply = pipeline.write_ply

    def attributed_write(path, mesh, *args, **kwargs):
        if (
            "conventional" in Path(path).parent.name
            and meter._open
            and meter._open[-1][0] == "smooth_subject"
        ):
            with meter.scope("conventional"):
                return write_ply(path, mesh, *args, **kwargs)
        return write_ply(path, mesh, *args, **kwargs)

    pipeline.write_ply = attributed_write

    config = workflow_config({"samples": "unused.tsv"}, REPO)
    preset = spec.get("preset", "default")
    for section in ("smoothing", "discs"):
        if preset in config[section]["presets"]:
            config[section]["preset"] = preset
    work = Path(spec["work"])
    subject = work / "results" / "bench"
    status: dict[str, str] = {}
    with meter.scope("mesh_subject"):
        manifest = pipeline.mesh_subject(
            "bench",
            spec["segmentation"],
            subject / "meshes" / "raw",
            spec["scheme"],
            spec.get("discs"),
            config,
        )
    status["mesh"] = manifest.get("error") or manifest["status"]
    with meter.scope("smooth_subject"):
        manifest = pipeline.smooth_subject(
            "bench",
            subject / "meshes" / "raw",
            subject / "meshes" / "smoothed",
            subject / "meshes" / "conventional",
            subject / "interfaces",
            config,
        )
    status["smooth"] = manifest.get("error") or manifest["status"]
    if config["fe"]["enabled"]:
        from spineflow.fe.stage import fe_subject

        with meter.scope("fe_subject"):
            manifest = fe_subject("bench", subject / "meshes" / "smoothed", subject / "fe", config["fe"])
        status["fe"] = manifest.get("error") or manifest["status"]
    with meter.scope("qc_subject"):
        manifest = pipeline.qc_subject(
            "bench",
            subject / "meshes" / "raw",
            subject / "meshes" / "smoothed",
            subject / "meshes" / "conventional",
            subject / "qc",
            subject / "status.json",
            config,
        )
    status["qc"] = manifest.get("error") or manifest["status"]
    with meter.scope("cohort_report"):
        pipeline.cohort_report(
            ["bench"],
            [subject / "status.json"],
            [subject / "qc" / "metrics.csv"],
            [subject / "qc" / "view.json"],
            work / "report.html",
            work / "report.csv",
            [],
            config,
            work / "results",
        )
    raw = pipeline.read_meshes(subject / "meshes" / "raw")
    meter._checkpoint()
    return {
        "rows": spineflow_rows(meter),
        "peak_seen_mb": meter.max_seen,
        "import_wall_s": import_wall,
        "import_cpu_s": import_cpu,
        "status": status,
        "structures": len(raw),
        "vertices": int(sum(len(m.vertices) for m in raw.values())),
    }


def split_by_label(points, faces, boundary_labels, labels, flip: bool) -> dict[int, tuple[Any, Any]]:
    """Closed outward surface of each label from a multi-label SurfaceNets mesh.

    ``faces`` (m, 3) index ``points``; ``boundary_labels`` (m, 2) are the labels on the
    two sides of each face. A face belongs to both of its labels; it keeps its winding for
    the first and is reversed for the second (reversed for the first with ``flip``, for a
    mirroring voxel -> world affine). Returns {label: (vertices (k, 3), faces (f, 3))}
    with unused points dropped.
    """
    import numpy as np

    faces = np.asarray(faces, dtype=np.int64)
    reversed_faces = faces[:, ::-1]
    first, second = (reversed_faces, faces) if flip else (faces, reversed_faces)
    owner = np.concatenate([boundary_labels[:, 0], boundary_labels[:, 1]]).astype(np.int64)
    every = np.concatenate([first, second])
    order = np.argsort(owner, kind="stable")
    owner, every = owner[order], every[order]
    result = {}
    for label in labels:
        low, high = np.searchsorted(owner, [label, label + 1])
        used, inverse = np.unique(every[low:high], return_inverse=True)
        result[int(label)] = (np.asarray(points)[used], inverse.reshape(-1, 3))
    return result


def child_reference(spec: dict) -> dict:
    """The one-pass VTK reference on ``spec['canonical']``, PLYs into ``spec['work']``."""
    wall, cpu = time.perf_counter(), time.process_time()
    import nibabel as nib
    import numpy as np
    from scipy import ndimage
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkFiltersCore import vtkSurfaceNets3D, vtkWindowedSincPolyDataFilter

    from spineflow.io.ply import SurfaceMesh, write_ply

    import_wall, import_cpu = time.perf_counter() - wall, time.process_time() - cpu

    meter = Meter()
    out = Path(spec["work"]) / "reference"
    with meter.scope("total"):
        with meter.scope("load"):
            image = nib.load(spec["canonical"])
            data = np.asarray(image.dataobj, dtype=np.int16)
            affine = np.asarray(image.affine, dtype=np.float64)
            # the labels present, in one pass in memory order (the volume is Fortran-ordered)
            regions = ndimage.find_objects(data.T if data.flags.f_contiguous else data)
            labels = np.array([i + 1 for i, region in enumerate(regions) if region is not None])
            volume = vtkImageData()
            volume.SetDimensions(*data.shape)  # index space; world mm by the affine below
            scalars = numpy_to_vtk(data.ravel(order="F"), deep=False)
            volume.GetPointData().SetScalars(scalars)
        with meter.scope("surface_nets"):
            nets = vtkSurfaceNets3D()
            nets.SetInputData(volume)
            nets.SetOutputMeshTypeToTriangles()
            nets.SmoothingOff()
            nets.SetNumberOfLabels(len(labels))
            for index, label in enumerate(labels):
                nets.SetLabel(index, float(label))
            nets.Update()
        with meter.scope("windowed_sinc"):
            sinc = vtkWindowedSincPolyDataFilter()
            sinc.SetInputData(nets.GetOutput())
            sinc.SetNumberOfIterations(SINC_ITERATIONS)
            sinc.SetPassBand(SINC_PASS_BAND)
            sinc.BoundarySmoothingOff()
            sinc.FeatureEdgeSmoothingOff()
            sinc.NonManifoldSmoothingOn()
            sinc.NormalizeCoordinatesOn()
            sinc.Update()
        with meter.scope("split_write"):
            smoothed = sinc.GetOutput()
            points = vtk_to_numpy(smoothed.GetPoints().GetData()).astype(np.float64)
            points = points @ affine[:3, :3].T + affine[:3, 3]
            faces = vtk_to_numpy(smoothed.GetPolys().GetConnectivityArray()).reshape(-1, 3)
            sides = vtk_to_numpy(nets.GetOutput().GetCellData().GetArray("BoundaryLabels"))
            meshes = split_by_label(points, faces, sides, labels, flip=np.linalg.det(affine[:3, :3]) < 0)
            for label, (vertices, label_faces) in meshes.items():
                write_ply(out / f"label-{label}.ply", SurfaceMesh(vertices, label_faces))
    rows = {
        name: {"wall_s": meter.wall[name], "cpu_s": meter.cpu[name], "peak_rss_mb": meter.peak[name]}
        for name in REFERENCE_STAGES
    }
    meter._checkpoint()
    return {
        "rows": rows,
        "peak_seen_mb": meter.max_seen,
        "import_wall_s": import_wall,
        "import_cpu_s": import_cpu,
        "status": {"reference": "ok"},
        "structures": len(meshes),
        "vertices": int(sum(len(v) for v, _ in meshes.values())),
    }


def child_profile(spec: dict) -> dict:
    """The spineflow chain under cProfile (CPU-time clock); top functions to a file."""
    import cProfile
    import io
    import pstats

    profiler = cProfile.Profile(time.process_time)  # CPU time: robust to a busy machine
    profiler.enable()
    result = child_spineflow(spec)
    profiler.disable()
    text = io.StringIO()
    stats = pstats.Stats(profiler, stream=text)
    stats.sort_stats("cumulative").print_stats(90)
    stats.sort_stats("tottime").print_stats(40)
    Path(spec["profile"]).write_text(text.getvalue())
    return result


def child_main(kind: str, spec_json: str) -> None:
    import resource

    spec = json.loads(spec_json)
    if os.environ.get("SPEED_AUTOGROUP_NICE"):
        # With kernel.sched_autogroup_enabled, CPU is shared between sessions first and a
        # process's own nice value only counts inside its session: set the group's too.
        with contextlib.suppress(OSError):
            Path("/proc/self/autogroup").write_text(os.environ["SPEED_AUTOGROUP_NICE"])
    result = {"spineflow": child_spineflow, "reference": child_reference, "profile": child_profile}[kind](
        spec
    )
    usage = resource.getrusage(resource.RUSAGE_SELF)
    # Not ru_maxrss: Linux carries it over from the parent across fork + exec, and the
    # VmHWM resets hide the peaks before them; the meter saw every VmHWM of this program.
    result["process"] = {"max_rss_mb": result["peak_seen_mb"], "cpu_s": usage.ru_utime + usage.ru_stime}
    Path(spec["result"]).write_text(json.dumps(result))


# ------------------------------------------------------------------- in the parent process


def machine() -> dict[str, str]:
    """Description of this machine and software, for every CSV row."""
    import numpy as np
    import scipy

    cpu_model = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as stream:
            for line in stream:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    ram_gb = ""
    with contextlib.suppress(OSError):
        with open("/proc/meminfo") as stream:
            for line in stream:
                if line.startswith("MemTotal:"):
                    ram_gb = f"{int(line.split()[1]) / 2**20:.1f}"
    try:
        import vtk

        vtk_version = vtk.vtkVersion.GetVTKVersion()
    except ImportError:
        vtk_version = "not installed"
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        blas_name = f"{blas.get('name')} {blas.get('version', '')}".strip()
    except Exception:  # numpy builds differ in what they record
        blas_name = "unknown"
    return {
        "cpu_model": cpu_model,
        "cores": str(os.cpu_count()),
        "ram_gb": ram_gb,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "vtk": vtk_version,
        "blas": blas_name,
    }


def code_version() -> str:
    """Git commit of the repository, with a note when ``src/`` has uncommitted changes."""
    commit = ""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        commit = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--", "src"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        commit += "+uncommitted src changes" if dirty else ""
    return commit


def child_environment() -> dict[str, str]:
    """The environment of every measured child: one thread everywhere."""
    env = dict(os.environ)
    for name in THREAD_VARIABLES:
        env[name] = "1"
    env["VTK_SMP_BACKEND_IN_USE"] = "Sequential"
    env["PYTHONPATH"] = os.pathsep.join(
        [str(REPO / "src")] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    )
    return env


def load_average() -> str:
    with contextlib.suppress(OSError):
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    return ""


def run_child(kind: str, spec: dict, cpu: int | None, nice: int = 0) -> dict:
    """Run this script as a child (``--child kind``) and return what it measured."""
    command = [sys.executable, str(Path(__file__).resolve()), "--child", kind, json.dumps(spec)]
    if cpu is not None and shutil.which("taskset"):
        command = ["taskset", "-c", str(cpu)] + command
    env = child_environment()
    if nice:
        command = ["nice", "-n", str(nice)] + command
        env["SPEED_AUTOGROUP_NICE"] = str(nice)
    # a new session is a new scheduler autogroup, whose nice value the child then sets
    completed = subprocess.run(command, env=env, capture_output=True, text=True, start_new_session=bool(nice))
    if completed.returncode != 0:
        tail = " | ".join(completed.stderr.strip().splitlines()[-3:])
        raise RuntimeError(f"{kind} child failed ({completed.returncode}): {tail}")
    return json.loads(Path(spec["result"]).read_text())


def prepare_input(name: str, cache: Path) -> dict:
    """Paths for input ``name``: the segmentation, its scheme, and the canonical label map
    (SPINEPS numbering, endplates merged as spineflow does; written into ``cache``) that
    the reference meshes, so both mesh the same structures. Phantoms are generated once
    per version of ``spineflow/testing/phantom.py``."""
    import nibabel as nib
    import numpy as np

    from spineflow.io.labels import load_label_map

    entry = INPUTS[name]
    cache.mkdir(parents=True, exist_ok=True)
    if "phantom" in entry:
        import hashlib

        import spineflow.testing.phantom as phantom_module

        spacing = entry["phantom"]
        seed = entry.get("seed", PHANTOM_SEED)
        orientation = entry.get("orientation", PHANTOM_ORIENTATION)
        version = hashlib.sha1(Path(phantom_module.__file__).read_bytes()).hexdigest()[:10]
        folder = cache / f"phantom-C3-L5-{spacing}mm-seed{seed}-{orientation}-{version}"
        if orientation == PHANTOM_ORIENTATION:  # the folder name of the first phantoms
            folder = cache / f"phantom-C3-L5-{spacing}mm-seed{seed}-{version}"
        if not (folder / "labels.nii.gz").is_file():
            phantom = phantom_module.make_spine_phantom(
                levels=phantom_module.spine_levels(*PHANTOM_LEVELS),
                spacing_mm=(spacing,) * 3,
                orientation=orientation,
                seed=seed,
            )
            phantom.save(folder, truth=False)
        spec = {"segmentation": str(folder / "labels.nii.gz"), "scheme": "spineps"}
    else:
        spec = {"segmentation": str(entry["path"]), "scheme": entry["scheme"]}
        if "discs" in entry:
            spec["discs"] = str(entry["discs"])
    label_map = load_label_map(spec["segmentation"], spec["scheme"], spec.get("discs"))
    if "phantom" in entry:  # already canonical: the reference reads the very same file
        spec["canonical"] = spec["segmentation"]
    else:
        canonical = cache / f"canonical-{name}.nii.gz"
        nib.save(nib.Nifti1Image(label_map.labels.astype(np.int16), label_map.affine), str(canonical))
        spec["canonical"] = str(canonical)
    spec["voxels"] = int(label_map.labels.size)
    spec["spacing_mm"] = "x".join(f"{s:g}" for s in np.round(label_map.spacing_mm, 3))
    return spec


def summarise(runs: list[dict], stages: Iterable[str]) -> dict[str, dict[str, Any]]:
    """Median wall and CPU, maximum peak RSS per stage over repeated child runs."""
    summary = {}
    for stage in stages:
        walls = [run["rows"][stage]["wall_s"] for run in runs]
        summary[stage] = {
            "wall_s": statistics.median(walls),
            "cpu_s": statistics.median(run["rows"][stage]["cpu_s"] for run in runs),
            "peak_rss_mb": max(run["rows"][stage]["peak_rss_mb"] for run in runs),
            "wall_s_runs": ";".join(f"{w:.3f}" for w in walls),
            "repeats": len(runs),
        }
    summary["process"] = {
        "wall_s": statistics.median(run["import_wall_s"] for run in runs),
        "cpu_s": statistics.median(run["process"]["cpu_s"] for run in runs),
        "peak_rss_mb": max(run["process"]["max_rss_mb"] for run in runs),
        "wall_s_runs": ";".join(f"{run['import_wall_s']:.3f}" for run in runs),
        "repeats": len(runs),
    }
    return summary


def measure_input(
    name: str,
    repeats: int,
    cache: Path,
    cpu: int | None,
    profile_dir: Path | None,
    describe: dict[str, str],
    preset: str = "default",
    nice: int = 0,
) -> list[dict]:
    """CSV rows of both pipelines on one input, the two alternating ``repeats`` times;
    spineflow with smoothing and disc preset ``preset``."""
    spec = {**prepare_input(name, cache), "preset": preset}
    before, version = load_average(), code_version()
    runs: dict[str, list[dict]] = {"spineflow": [], "reference": []}
    with tempfile.TemporaryDirectory(prefix=f"speed-{name}-") as tmp:
        for repeat in range(repeats):
            for kind in runs:
                work = Path(tmp) / f"{kind}-{repeat}"
                work.mkdir()
                runs[kind].append(
                    run_child(
                        kind, {**spec, "work": str(work), "result": str(work / "result.json")}, cpu, nice
                    )
                )
        if profile_dir is not None:
            work = Path(tmp) / "profile"
            work.mkdir()
            profile_dir.mkdir(parents=True, exist_ok=True)
            run_child(
                "profile",
                {
                    **spec,
                    "work": str(work),
                    "result": str(work / "result.json"),
                    "profile": str(profile_dir / f"profile-{name}-{preset}.txt"),
                },
                cpu,
                nice,
            )
    after = load_average()
    if code_version() != version:
        version += " (code changed during the measurement)"
    rows = []
    threads = " ".join(f"{v}=1" for v in THREAD_VARIABLES)
    reference = None
    for kind, stages in (("reference", REFERENCE_STAGES), ("spineflow", SPINEFLOW_STAGES)):
        summary = summarise(runs[kind], stages)
        status = "; ".join(f"{k}: {v}" for k, v in runs[kind][-1]["status"].items() if v != "ok")
        if kind == "reference":
            reference = summary["total"]
        for stage, values in summary.items():
            ratio = cpu_ratio = ""
            if kind == "spineflow" and stage == "mesh_smooth_snap" and reference:
                ratio = f"{values['wall_s'] / reference['wall_s']:.3f}"
                cpu_ratio = f"{values['cpu_s'] / reference['cpu_s']:.3f}"
            rows.append(
                {
                    "input": name,
                    "preset": preset,
                    "pipeline": kind,
                    "stage": stage,
                    "wall_s": f"{values['wall_s']:.4f}",
                    "cpu_s": f"{values['cpu_s']:.4f}",
                    "peak_rss_mb": f"{values['peak_rss_mb']:.1f}",
                    "repeats": values["repeats"],
                    "wall_s_runs": values["wall_s_runs"],
                    "status": status or "ok",
                    "ratio_to_reference": ratio,
                    "cpu_ratio_to_reference": cpu_ratio,
                    "voxels": spec["voxels"],
                    "spacing_mm": spec["spacing_mm"],
                    "structures": runs[kind][-1]["structures"],
                    "vertices": runs[kind][-1]["vertices"],
                    **describe,
                    "threads": threads,
                    "pinned_cpu": "" if cpu is None else cpu,
                    "nice": nice,
                    "loadavg_before": before,
                    "loadavg_after": after,
                    "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    "commit": version,
                }
            )
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def compare(
    current: list[dict],
    baseline: list[dict],
    threshold: float = 1.5,
    min_seconds: float = 0.1,
    clock: str = "cpu",
) -> list[dict]:
    """Per (input, preset, pipeline, stage) in both: wall and CPU ratio current / baseline.

    A stage is flagged ``slower`` when its ratio on ``clock`` (``'cpu'`` or ``'wall'``)
    exceeds ``threshold`` and that time grew by more than ``min_seconds`` (so noise on
    tiny stages is not flagged).
    """
    column = {"cpu": "cpu_s", "wall": "wall_s"}[clock]

    def key(row):
        return row["input"], row.get("preset") or "default", row["pipeline"], row["stage"]

    def ratio(new: float, old: float) -> float:
        return new / old if old > 0 else float("inf") if new > 0 else 1.0

    recorded = {key(r): r for r in baseline}
    result = []
    for row in current:
        old = recorded.get(key(row))
        if old is None:
            continue
        entry = dict(zip(("input", "preset", "pipeline", "stage"), key(row)))
        entry.update(
            baseline_s=float(old["wall_s"]),
            current_s=float(row["wall_s"]),
            baseline_cpu_s=float(old["cpu_s"]),
            current_cpu_s=float(row["cpu_s"]),
            ratio=ratio(float(row["wall_s"]), float(old["wall_s"])),
            cpu_ratio=ratio(float(row["cpu_s"]), float(old["cpu_s"])),
        )
        grown = float(row[column]) - float(old[column])
        entry["slower"] = (
            entry["cpu_ratio" if clock == "cpu" else "ratio"] > threshold and grown > min_seconds
        )
        result.append(entry)
    return result


def print_comparison(comparison: list[dict], threshold: float, clock: str) -> None:
    print(f"\nagainst the baseline (SLOWER: {clock} time > {threshold:g} x baseline)")
    print(
        f"{'input':<14} {'preset':<8} {'pipeline':<10} {'stage':<17} {'wall then':>9} "
        f"{'now':>8} {'ratio':>6} {'cpu then':>9} {'now':>8} {'ratio':>6}"
    )
    for c in comparison:
        flag = "  SLOWER" if c["slower"] else ""
        print(
            f"{c['input']:<14} {c['preset']:<8} {c['pipeline']:<10} {c['stage']:<17} "
            f"{c['baseline_s']:>9.3f} {c['current_s']:>8.3f} {c['ratio']:>6.2f} "
            f"{c['baseline_cpu_s']:>9.3f} {c['current_cpu_s']:>8.3f} {c['cpu_ratio']:>6.2f}"
            f"{flag}"
        )


def print_summary(rows: list[dict]) -> None:
    """Stage table per input and the issue's three targets."""
    by_input: dict[str, dict[tuple[str, str], dict]] = defaultdict(dict)
    for row in rows:
        name = row["input"] if row["preset"] == "default" else f"{row['input']} ({row['preset']})"
        by_input[name][(row["pipeline"], row["stage"])] = row
    for name, table in by_input.items():
        print(
            f"\n{name}: {next(iter(table.values()))['voxels']} voxels, "
            f"{next(iter(table.values()))['spacing_mm']} mm"
        )
        for (pipeline, stage), row in table.items():
            extra = (
                f"  ratio {row['ratio_to_reference']} (cpu {row['cpu_ratio_to_reference']})"
                if row["ratio_to_reference"]
                else ""
            )
            status = "" if row["status"] == "ok" else f"  [{row['status']}]"
            print(
                f"  {pipeline:<10} {stage:<17} wall {float(row['wall_s']):8.3f} s  cpu "
                f"{float(row['cpu_s']):8.3f} s  peak {float(row['peak_rss_mb']):7.1f} MB"
                f"{extra}{status}"
            )
    checks = []
    one = by_input.get("phantom-1mm", {})
    if ("spineflow", "mesh_smooth_snap") in one:
        row = one[("spineflow", "mesh_smooth_snap")]
        for clock in ("ratio_to_reference", "cpu_ratio_to_reference"):
            ratio = float(row[clock])
            checks.append((f"1 mm: mesh + vertebra + disc / reference <= 2.0 ({clock})", ratio, ratio <= 2.0))
        for clock in ("wall_s", "cpu_s"):
            total = float(one[("spineflow", "total")][clock])
            checks.append((f"1 mm: whole chain incl. QC < 20 s on one core ({clock})", total, total < 20.0))
    half = by_input.get("phantom-0.5mm", {})
    if ("spineflow", "process") in half:
        peak = float(half[("spineflow", "process")]["peak_rss_mb"])
        checks.append(("0.5 mm: peak memory < 2048 MB", peak, peak < 2048.0))
    if checks:
        print("\ntargets (issue 7)")
        for text, value, ok in checks:
            print(f"  {'met   ' if ok else 'MISSED'} {text}: {value:.3f}")


def markdown_tables(rows: list[dict]) -> str:
    """Markdown table of a results CSV: one row per input and preset, median wall seconds
    per spineflow stage, the whole chain's CPU seconds, the reference's wall time, the
    ratio (wall; CPU) and the child process's peak RSS."""
    stages = tuple(stage for stage in SPINEFLOW_STAGES if stage != "fe")
    table = {(r["input"], r["preset"], r["pipeline"], r["stage"]): r for r in rows}
    keys = list(dict.fromkeys((r["input"], r["preset"]) for r in rows))
    lines = [
        "| input | preset | " + " | ".join(stages) + " | total CPU | reference | ratio "
        "(wall; CPU) | peak RSS MB |",
        "|---" * (len(stages) + 6) + "|",
    ]
    for name, preset in keys:

        def get(pipeline, stage, column="wall_s"):
            row = table.get((name, preset, pipeline, stage))
            digits = 0 if column == "peak_rss_mb" else 2
            return "" if row is None else f"{float(row[column]):.{digits}f}"

        snap = table.get((name, preset, "spineflow", "mesh_smooth_snap"), {})
        lines.append(
            f"| {name} | {preset} | "
            + " | ".join(get("spineflow", s) for s in stages)
            + f" | {get('spineflow', 'total', 'cpu_s')} | {get('reference', 'total')} | "
            f"{snap.get('ratio_to_reference', '')}; "
            f"{snap.get('cpu_ratio_to_reference', '')} | "
            f"{get('spineflow', 'process', 'peak_rss_mb')} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--inputs", default=",".join(INPUTS), help=f"comma-separated, from {', '.join(INPUTS)}"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--presets",
        default="default",
        help="comma-separated smoothing/disc presets to time spineflow with (default, paper)",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--compare", type=Path, metavar="BASELINE_CSV")
    parser.add_argument("--threshold", type=float, default=1.5)
    parser.add_argument("--min-seconds", type=float, default=0.1)
    parser.add_argument(
        "--clock",
        choices=("cpu", "wall"),
        default="cpu",
        help="time the regression flag uses (cpu: robust to other load)",
    )
    parser.add_argument(
        "--write-baseline",
        action="store_true",
        help=f"also write the results to {BASELINE.relative_to(REPO)}",
    )
    parser.add_argument(
        "--cpu",
        type=int,
        default=os.cpu_count() - 1 if os.cpu_count() else None,
        help="core to pin the children to (taskset -c); -1: no pinning",
    )
    parser.add_argument(
        "--cache",
        type=Path,
        default=Path(tempfile.gettempdir()) / "spineflow-speed-cache",
        help="folder for the generated phantoms and canonical label maps",
    )
    parser.add_argument(
        "--nice",
        type=int,
        default=0,
        help="run the children under nice -n NICE (negative needs root): on a "
        "shared machine, -20 gives them the pinned core nearly alone",
    )
    parser.add_argument(
        "--profile", action="store_true", help="also profile one spineflow chain per input (cProfile)"
    )
    parser.add_argument(
        "--table", type=Path, metavar="CSV", help="print the markdown tables of a results CSV and exit"
    )
    parser.add_argument("--child", nargs=2, metavar=("KIND", "SPEC"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child_main(*args.child)
        return 0
    if args.table:
        print(markdown_tables(read_csv(args.table)))
        return 0
    names = [n.strip() for n in args.inputs.split(",") if n.strip()]
    unknown = [n for n in names if n not in INPUTS]
    if unknown:
        parser.error(f"unknown inputs {unknown}; known: {', '.join(INPUTS)}")
    cpu = None if args.cpu is None or args.cpu < 0 else args.cpu
    describe = machine()
    print(
        f"machine: {describe['cpu_model']}, {describe['cores']} cores, {describe['ram_gb']} GB; "
        f"python {describe['python']}, numpy {describe['numpy']}, vtk {describe['vtk']}; "
        f"pinned to cpu {cpu}; load average {load_average()}",
        flush=True,
    )
    rows: list[dict] = []
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    for name in names:
        for preset in presets:
            started = time.perf_counter()
            rows += measure_input(
                name,
                args.repeats,
                args.cache,
                cpu,
                args.out.parent if args.profile else None,
                describe,
                preset,
                args.nice,
            )
            print(
                f"{name} ({preset}): measured in {time.perf_counter() - started:.0f} s, "
                f"load average {load_average()}",
                flush=True,
            )
            write_csv(args.out, rows)
    print_summary(rows)
    print(f"\nwrote {args.out}")
    if args.write_baseline:
        write_csv(BASELINE, rows)
        print(f"wrote {BASELINE}")
    if args.compare:
        comparison = compare(rows, read_csv(args.compare), args.threshold, args.min_seconds, args.clock)
        print_comparison(comparison, args.threshold, args.clock)
        if any(c["slower"] for c in comparison):
            print("\nregression: at least one stage is slower than the baseline allows")
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
