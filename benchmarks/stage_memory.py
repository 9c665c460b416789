"""Peak memory (max RSS) and wall time of each per-subject stage, to size its resources.

    .venv/bin/python benchmarks/stage_memory.py [--big] [--sparse] [--out stage_memory.csv]

Runs the mesh, smooth and qc stages (``spineflow.pipeline``) on each bundled real sample,
and with ``--big`` on label maps made by nearest-neighbour upsampling of the real ones
(uint8 and float64 storage), and with ``--sparse`` on huge mostly empty volumes holding a
real sample in one corner (1024 x 1024 x 600 and smaller), each stage in a fresh process
under ``/usr/bin/time -v``. Prints voxels, bytes per stored voxel, the structures' largest
bounding box, raw mesh size, max RSS and wall time per stage and the memory the workflow
requests (``spineflow.resources``, which is fitted to these numbers).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import nibabel as nib
import numpy as np

from spineflow.config import workflow_config
from spineflow.resources import mesh_mem_mb, structure_boxes

REPO = Path(__file__).resolve().parents[1]
REAL = REPO / "tests" / "data" / "real"
SAMPLES = {
    "mri": (REAL / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz", "spineps"),
    "ct": (REAL / "tptbox_ct" / "sub-ct_seg-vert_label-22_msk.nii.gz", "spineps"),
    "verse014": (REAL / "verse" / "sub-verse014_seg-vert_msk.nii.gz", "verse"),
    "verse004": (REAL / "verse" / "sub-verse004_seg-vert_msk.nii.gz", "verse"),
    "totalseg": (REAL / "totalseg_ct" / "example_ct_totalseg.nii.gz", "totalsegmentator"),
}
STAGES = {
    "mesh": "m = P.mesh_subject('bench', a[1], f'{a[2]}/meshes/raw', a[3], None, c)",
    "smooth": "m = P.smooth_subject('bench', f'{a[2]}/meshes/raw', f'{a[2]}/meshes/smoothed', "
    "f'{a[2]}/meshes/conventional', f'{a[2]}/interfaces', c)",
    "qc": "m = P.qc_subject('bench', *(f'{a[2]}/meshes/{v}' for v in "
    "('raw', 'smoothed', 'conventional')), f'{a[2]}/qc', f'{a[2]}/status.json', c)",
}
# as the workflow's scripts do: import the pipeline module, config arrives ready-made
PRELUDE = "import json, sys; import spineflow.pipeline as P; a = sys.argv; c = json.loads(a[4]); "


def upsampled(source: Path, factor: int, dtype: str, folder: Path) -> Path:
    """``source`` with every voxel repeated ``factor`` times per axis, stored as ``dtype``."""
    image = nib.load(str(source))
    data = np.asarray(image.dataobj)
    for axis in range(3):
        data = np.repeat(data, factor, axis=axis)
    affine = image.affine.copy()
    affine[:3, :3] /= factor
    out = folder / f"{source.name.split('.')[0]}_x{factor}_{dtype}.nii"
    nib.save(nib.Nifti1Image(data.astype(dtype), affine), str(out))
    return out


def sparse(source: Path, shape: tuple[int, int, int], folder: Path) -> Path:
    """``source`` (uint8) in the corner of a zero volume of ``shape``, same spacing."""
    image = nib.load(str(source))
    data = np.asarray(image.dataobj).astype(np.uint8)
    volume = np.zeros(shape, dtype=np.uint8)
    volume[: data.shape[0], : data.shape[1], : data.shape[2]] = data
    out = folder / f"{source.name.split('.')[0]}_in_{'x'.join(map(str, shape))}.nii.gz"
    nib.save(nib.Nifti1Image(volume, image.affine), str(out))
    return out


def timed(code: str, *args: str) -> tuple[int | str, float | str]:
    """(max RSS in MB, wall seconds) of ``python -c code args`` in a fresh process."""
    result = subprocess.run(
        ["/usr/bin/time", "-v", sys.executable, "-c", code, *args], capture_output=True, text=True
    )
    if result.returncode != 0:
        lines = [l for l in result.stderr.splitlines() if l and not l.startswith("\t")]
        print(f"  failed: {' | '.join(lines[-3:])}", file=sys.stderr)
        return "failed", "failed"
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", result.stderr)[1])
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", result.stderr)[1]
    seconds = sum(float(p) * 60**i for i, p in enumerate(reversed(wall.split(":"))))
    return round(rss_kb / 1024), round(seconds, 1)


def measure(path: Path, scheme: str, folder: Path, stages: list[str], config: str) -> dict:
    subject = folder / f"out-{path.name.split('.')[0]}"
    header = nib.load(str(path)).header
    boxes = structure_boxes(path, scheme)
    row = {
        "input": path.name,
        "voxels": int(np.prod(header.get_data_shape()[:3])),
        "stored_bytes": header.get_data_dtype().itemsize,
        "largest_box_voxels": max(int(np.prod(high - low)) for low, high in boxes[1].values())
        if boxes
        else "?",
        "mesh_request_mb": mesh_mem_mb([path], scheme),
    }
    for stage in stages:
        check = "assert m['status'] == 'ok', m"
        row[f"{stage}_rss_mb"], row[f"{stage}_wall_s"] = timed(
            PRELUDE + STAGES[stage] + "; " + check, str(path), str(subject), scheme, config
        )
        if stage == "mesh":
            row["raw_mb"] = round(
                sum(p.stat().st_size for p in (subject / "meshes" / "raw").glob("*.ply")) / 2**20, 2
            )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--big", action="store_true", help="also upsampled large label maps")
    parser.add_argument(
        "--sparse", action="store_true", help="also huge sparse volumes (a sample in one corner; needs ~5 GB)"
    )
    parser.add_argument(
        "--only-extra", action="store_true", help="skip the bundled samples (with --big / --sparse)"
    )
    parser.add_argument("--out", type=Path, help="CSV to write")
    parser.add_argument("--stages", default="mesh,smooth,qc", help="comma-separated stages")
    args = parser.parse_args()
    rows = []
    config = json.dumps(workflow_config({"samples": "none.tsv"}, REPO))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        inputs = [] if args.only_extra else [(p, scheme) for p, scheme in SAMPLES.values()]
        if args.big:
            verse004 = SAMPLES["verse004"][0]
            inputs += [
                (upsampled(SAMPLES["mri"][0], 4, "uint8", folder), "spineps"),
                (upsampled(verse004, 2, "uint8", folder), "verse"),
                (upsampled(verse004, 2, "float64", folder), "verse"),
            ]
        if args.sparse:
            inputs += [
                (sparse(SAMPLES["mri"][0], (512, 512, 300), folder), "spineps"),
                (sparse(SAMPLES["verse014"][0], (768, 768, 400), folder), "verse"),
                (sparse(SAMPLES["mri"][0], (1024, 1024, 600), folder), "spineps"),
            ]
        for path, scheme in inputs:
            rows.append(measure(path, scheme, folder, args.stages.split(","), config))
            print(rows[-1], flush=True)
    if args.out:
        with open(args.out, "w", newline="") as stream:
            writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
