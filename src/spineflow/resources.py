"""Memory (MB) and run-time (minutes) requests of the per-subject stages, from input size.

The workflow calls these from each rule's ``resources:`` (``mem_mb=lambda wc, input: ...``),
so a workstation never runs more jobs than fit in ``--resources mem_mb=...`` and SLURM gets
``--mem``/``--time`` per job. Every function is cheap (a NIfTI header read, a folder listing)
and never raises: unreadable or missing input falls back to the smallest request, and the
stage itself reports the bad input.

Fitted to peak RSS measured with ``/usr/bin/time -v``, one fresh process per stage importing
what the workflow's scripts import (``.venv/bin/python benchmarks/stage_memory.py --big``;
2-core machine shared with other work, 2026-12-12, after commit f86a612):

=====================================  ==========  =====  =====  ======  ======  =====
input                                  voxels      bytes  mesh   raw     smooth  qc
                                                   /vox   MB     PLY MB  MB      MB
=====================================  ==========  =====  =====  ======  ======  =====
TPTBox MRI (spineps, 1.5 mm)           236,912     1      81     1.2     324     359
TPTBox CT (spineps, 1.5 mm)            250,463     1      77     1.2     319     361
VerSe 014 (verse, 1 x 1 x 2 mm)        1,383,840   1      88     3.8     339     397
VerSe 004 (verse, float64 storage)     3,319,498   8      125    5.2     336     393
TotalSegmentator example (3 mm)        1,380,064   1      73     0.8     311     345
TPTBox MRI upsampled x4 (0.375 mm)     15,162,368  1      879    19.2    566     761
VerSe 004 upsampled x2, uint8          26,555,984  1      194    20.9    867     587
VerSe 004 upsampled x2, float64        26,555,984  8      498    20.9    867     589
=====================================  ==========  =====  =====  ======  ======  =====

Longest wall times there: mesh 8 s, smooth 187 s, qc 28 s. The fit: mesh = 80 MB +
(2 x stored bytes + 4) B per voxel for VerSe and TotalSegmentator input, + 56 B per voxel for
SPINEPS input (its endplates without a disc in the image go through a full-volume distance
transform in ``labels._assign_to_nearest_vertebra``: 690 MB of the 879 MB above); smooth =
330 MB + 26 MB per MB of raw PLY; qc = 360 MB + 8 MB per MB of the three mesh folders it reads
(raw + smoothed + conventional is ~2.8 x raw). Requests add 25 % and round up to 256 MB.
"""

from __future__ import annotations

import gzip
import math
import zlib
import os
import struct
from pathlib import Path
from typing import Iterable

MIN_MEM_MB = 512
SAFETY = 1.25
MESH_BASE_MB = 80.0
# mesh stage bytes per voxel on top of twice the stored bytes (see the table above)
MESH_EXTRA_BYTES_PER_VOXEL = {"spineps": 56.0, "verse": 4.0, "totalsegmentator": 4.0}
SMOOTH_BASE_MB, SMOOTH_MB_PER_INPUT_MB = 330.0, 26.0
QC_BASE_MB, QC_MB_PER_INPUT_MB = 360.0, 8.0

_NIFTI_DTYPE_BYTES = {2: 1, 4: 2, 8: 4, 16: 4, 64: 8, 256: 1, 512: 2, 768: 4, 1024: 8,
                      1280: 8, 32: 8, 128: 3, 1536: 16, 1792: 16, 2048: 32, 2304: 4}


def _paths(paths: str | os.PathLike | Iterable) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        return [Path(paths)]
    return [Path(p) for p in paths if p is not None]


def nifti_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(voxels in the first three dimensions, bytes per stored voxel) from a NIfTI-1/2
    header (``.nii`` or ``.nii.gz``), or None if the file is not a readable NIfTI."""
    try:
        opener = gzip.open if str(path).endswith(".gz") else open
        with opener(path, "rb") as stream:
            header = stream.read(540)
        for endian in "<>":
            size = struct.unpack(endian + "i", header[:4])[0]
            if size == 348:
                dims = struct.unpack(endian + "8h", header[40:56])
                datatype = struct.unpack(endian + "h", header[70:72])[0]
                break
            if size == 540:
                datatype = struct.unpack(endian + "h", header[12:14])[0]
                dims = struct.unpack(endian + "8q", header[16:80])
                break
        else:
            return None
        voxels = math.prod(max(int(d), 1) for d in dims[1:4])
        return voxels, _NIFTI_DTYPE_BYTES.get(datatype, 8)
    except (OSError, EOFError, struct.error, ValueError):
        return None


_NIFTI_NUMPY = {2: "u1", 4: "i2", 8: "i4", 16: "f4", 64: "f8", 256: "i1", 512: "u2",
                768: "u4", 1024: "i8", 1280: "u8"}


def _structure_table(scheme: str, discs_file: bool):
    """Raw label -> structure number (0: not a structure) as the mesh stage will see them."""
    import numpy as np

    from .labels import TOTALSEGMENTATOR_DISC_CLASS, TOTALSEGMENTATOR_VERTEBRAE

    table = np.zeros(32768, dtype=np.int16)
    if scheme == "totalsegmentator":
        if discs_file:
            table[TOTALSEGMENTATOR_DISC_CLASS] = 1   # all discs as one box: an upper bound
        else:
            for raw, label in TOTALSEGMENTATOR_VERTEBRAE.items():
                table[raw] = label
        return table
    table[1:29] = np.arange(1, 29)
    if scheme != "verse":
        table[101:129] = np.arange(101, 129)
        table[201:229] = np.arange(101, 129)   # endplates join their disc
    return table


def structure_boxes(path: str | os.PathLike, scheme: str = "spineps", discs_file: bool = False,
                    slab_voxels: int = 2**24) -> tuple[int, dict[int, int]] | None:
    """(voxels of the volume, {structure: voxels of its bounding box}) of a NIfTI label map.

    Streams the image data slab by slab (at most ``slab_voxels`` voxels in memory, a few
    milliseconds per million voxels), so a huge sparse volume is sized by what it holds.
    Structures are the ones the mesh stage meshes for ``scheme`` (SPINEPS endplates count
    with their disc); for a TotalSegmentator ``vertebrae_body`` file (``discs_file``) all
    discs count as one box. None when the file cannot be read this way (scaled data,
    unknown type, truncated): the caller then assumes one box as large as the volume.
    """
    import numpy as np
    from scipy import ndimage

    try:
        opener = gzip.open if str(path).endswith(".gz") else open
        with opener(path, "rb") as stream:
            header = stream.read(348)
            for endian in "<>":
                size = struct.unpack(endian + "i", header[:4])[0]
                if size in (348, 540):
                    break
            else:
                return None
            if size == 348:
                dims = struct.unpack(endian + "8h", header[40:56])
                datatype = struct.unpack(endian + "h", header[70:72])[0]
                offset = int(struct.unpack(endian + "f", header[108:112])[0])
                slope, inter = struct.unpack(endian + "2f", header[112:120])
                read = 348
            else:
                header += stream.read(540 - 348)
                datatype = struct.unpack(endian + "h", header[12:14])[0]
                dims = struct.unpack(endian + "8q", header[16:80])
                offset = struct.unpack(endian + "q", header[168:176])[0]
                slope, inter = struct.unpack(endian + "2d", header[176:192])
                read = 540
            if datatype not in _NIFTI_NUMPY or (slope not in (0.0, 1.0)) or inter != 0.0:
                return None
            dtype = np.dtype(_NIFTI_NUMPY[datatype]).newbyteorder(endian)
            shape = tuple(max(int(d), 1) for d in dims[1:4])
            voxels = shape[0] * shape[1] * shape[2]
            stream.read(max(offset, read) - read)
            table = _structure_table(scheme, discs_file)
            plane = shape[0] * shape[1]
            per_slab = max(1, slab_voxels // plane)
            lows: dict[int, np.ndarray] = {}
            highs: dict[int, np.ndarray] = {}
            for k0 in range(0, shape[2], per_slab):
                nk = min(per_slab, shape[2] - k0)
                data = stream.read(plane * nk * dtype.itemsize)
                if len(data) < plane * nk * dtype.itemsize:
                    return None
                values = np.frombuffer(data, dtype=dtype)
                if not values.any():
                    continue
                if dtype.kind == "f":
                    values = np.nan_to_num(np.rint(values))
                values = table[np.clip(values, 0, len(table) - 1).astype(np.intp)]
                # the slab in memory order: k slowest, i fastest (NIfTI is Fortran-ordered)
                slab = values.reshape(nk, shape[1], shape[0])
                for index, region in enumerate(ndimage.find_objects(slab)):
                    if region is None:
                        continue
                    low = np.array([region[2].start, region[1].start, region[0].start + k0])
                    high = np.array([region[2].stop, region[1].stop, region[0].stop + k0])
                    label = index + 1
                    lows[label] = np.minimum(lows.get(label, low), low)
                    highs[label] = np.maximum(highs.get(label, high), high)
        return voxels, {label: int(np.prod(highs[label] - lows[label])) for label in lows}
    except (OSError, EOFError, struct.error, ValueError, zlib.error):
        return None


def _request(mb: float) -> int:
    """A memory request: the estimate plus the safety margin, rounded up to 256 MB."""
    return max(MIN_MEM_MB, int(math.ceil(mb * SAFETY / 256.0)) * 256)


def mesh_mem_mb(paths, scheme: str = "spineps") -> int:
    """Memory request (MB) of the mesh stage for the label map(s) ``paths``."""
    extra = MESH_EXTRA_BYTES_PER_VOXEL.get(scheme, max(MESH_EXTRA_BYTES_PER_VOXEL.values()))
    total = MESH_BASE_MB
    for path in _paths(paths):
        size = nifti_size(path)
        if size is not None:
            voxels, stored = size
            total += voxels * (2 * stored + extra) / 2**20
    return _request(total)


def mesh_runtime_min(paths) -> int:
    """Wall-time request (minutes) of the mesh stage: 5 min + 1 min per 5 million voxels."""
    voxels = sum((nifti_size(p) or (0, 0))[0] for p in _paths(paths))
    return int(5 + math.ceil(voxels / 5e6))


def folder_mb(paths) -> float:
    """Total size (MB) of the files in or at ``paths`` (stage output folders or files)."""
    total = 0
    for path in _paths(paths):
        try:
            if path.is_dir():
                total += sum(entry.stat().st_size for entry in os.scandir(path) if entry.is_file())
            elif path.is_file():
                total += path.stat().st_size
        except OSError:
            continue
    return total / 2**20


def smooth_mem_mb(paths) -> int:
    """Memory request (MB) of the smooth stage for the raw mesh folder(s) ``paths``."""
    return _request(SMOOTH_BASE_MB + SMOOTH_MB_PER_INPUT_MB * folder_mb(paths))


def smooth_runtime_min(paths) -> int:
    """Wall-time request (minutes) of the smooth stage: 10 min + 1 min per MB of raw PLY."""
    return int(10 + math.ceil(folder_mb(paths)))


def qc_mem_mb(paths) -> int:
    """Memory request (MB) of the qc stage for the mesh folders (raw, smoothed, conventional)."""
    return _request(QC_BASE_MB + QC_MB_PER_INPUT_MB * folder_mb(paths))


def qc_runtime_min(paths) -> int:
    """Wall-time request (minutes) of the qc stage: 10 min + 0.5 min per MB of meshes."""
    return int(10 + math.ceil(0.5 * folder_mb(paths)))
