"""Memory (MB) and run-time (minutes) requests of the per-subject stages, from input size.

The workflow calls these from each rule's ``resources:`` (``mem_mb=lambda wc, input: ...``),
so a workstation never runs more jobs than fit in ``--resources mem_mb=...`` and SLURM gets
``--mem``/``--time`` per job. Every function is cheap (a NIfTI header read and a streamed scan
of the label data for the bounding boxes, a folder listing) and never raises: unreadable or
missing input falls back to the smallest request, and the stage itself reports the bad input.

Mesh stage (re-measured 2026-12-16 after commit 9a08ed3, 2-core machine shared with other
work, load average ~15 (RSS, not time, is what counts here);
``.venv/bin/python benchmarks/stage_memory.py --big --sparse --stages mesh``; peak RSS of one
fresh process per input, and the request of this module):

=================================================  ===========  =====  =========  ====  =======
input                                              voxels       bytes  largest    peak  request
                                                                /vox   box (vox)  MB    MB
=================================================  ===========  =====  =========  ====  =======
TPTBox MRI (spineps, 1.5 mm)                       236,912      1      95,472     65    96
TPTBox CT (spineps, 1.5 mm)                        250,463      1      146,853    66    96
VerSe 014 (verse, 1 x 1 x 2 mm)                    1,383,840    1      177,480    74    128
VerSe 004 (verse, float64 storage)                 3,319,498    8      190,512    118   192
TotalSegmentator example (3 mm)                    1,380,064    1      15,300     67    128
TPTBox MRI upsampled x4 (0.375 mm)                 15,162,368   1      6,110,208  189   352
VerSe 004 upsampled x2, uint8                      26,555,984   1      1,524,096  168   224
VerSe 004 upsampled x2, float64                    26,555,984   8      1,524,096  491   704
TPTBox MRI in a corner of 512 x 512 x 300          78,643,200   1      95,472     518   672
VerSe 014 in a corner of 768 x 768 x 400           235,929,600  1      177,480    743   960
TPTBox MRI in a corner of 1024 x 1024 x 600        629,145,600  1      95,472     3669  4608
=================================================  ===========  =====  =========  ====  =======

The mesh stage reads the whole label map into memory (nibabel) and converts it to int16, so
each voxel of the volume costs its stored bytes (twice that for float storage, rounded in a
copy) + 2 B, SPINEPS input 3 B more (the endplate masks), TotalSegmentator input 2 B more
(the class-to-label lookup) and its discs file 7 B; everything else works on one
structure's padded bounding box at a time (about 16 B per voxel of the largest box) and, for
SPINEPS endplates that go to the nearest vertebra, on their bounding box grown by 8 voxels
(a distance transform with indices, about 40 B per voxel). The model:

    mesh MB = 72 + voxels x (stored [x 2 if float] + 2 [+ 3 spineps, + 2 totalsegmentator]) B
                 + 16 B x largest structure box + 40 B x endplate crop (spineps)

with the boxes from :func:`structure_boxes` (the label data streamed slab by slab, no
volume in memory; about 10 ms per million voxels). So a huge mostly empty volume is charged
its real whole-volume arrays and not a per-voxel cost of structures it does not hold: the
1024 x 1024 x 600 volume above requests 4608 MB for its 3669 MB peak (the earlier
whole-volume model asked 43776 MB), and every input above is requested between 1.26 and
1.91 x its peak.

Smooth and qc (fitted to the 2026-12-12 measurements, ``--big``, after commit f86a612:
smooth 311-867 MB, qc 345-761 MB): smooth = 330 MB + 26 MB per MB of raw PLY; qc = 360 MB +
8 MB per MB of the three mesh folders it reads (raw + smoothed + conventional is ~2.8 x raw).
Longest wall times there: mesh 8 s, smooth 187 s, qc 28 s.

FE (measured 2026-12-16, ``/usr/bin/time -f %M`` of one ``spineflow.fe.stage.fe_subject``
process at element size 2.0 mm): TPTBox MRI (1.25 MB of smoothed PLY) 462 MB, 1 mm C3-L5
phantom (12.0 MB) 693 MB; at the default 2.25 mm ``benchmarks/speed.py --inputs phantom-1mm``
measured 662 MB and 58 s on one core. fe = 435 MB + 22 MB per MB of smoothed PLY.

Requests add 25 % and round up to 32 MB (at least 96 MB).
"""

from __future__ import annotations

import gzip
import math
import zlib
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

if TYPE_CHECKING:
    import numpy as np

MIN_MEM_MB = 96
ROUND_MB = 32
SAFETY = 1.25
MESH_BASE_MB = 72.0
# whole-volume bytes per voxel on top of the stored bytes (x 2 for float storage)
MESH_VOLUME_BYTES = {"spineps": 5.0, "verse": 2.0, "totalsegmentator": 4.0}
MESH_DISCS_FILE_BYTES = 7.0  # a TotalSegmentator vertebrae_body file: int16 + mask + labels
MESH_BOX_BYTES = 16.0  # per voxel of the largest structure's padded bounding box
MESH_ENDPLATE_CROP_BYTES = 40.0  # per voxel of the endplate distance-transform crop
ENDPLATE_MARGIN_VOXELS = 8  # as spineflow.io.labels._assign_to_nearest_vertebra

_NIFTI_DTYPE_BYTES = {
    2: 1,
    4: 2,
    8: 4,
    16: 4,
    64: 8,
    256: 1,
    512: 2,
    768: 4,
    1024: 8,
    1280: 8,
    32: 8,
    128: 3,
    1536: 16,
    1792: 16,
    2048: 32,
    2304: 4,
}


def _paths(paths: str | os.PathLike | Iterable) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        return [Path(paths)]
    return [Path(p) for p in paths if p is not None]


def _nifti_header(path: str | os.PathLike) -> tuple[tuple[int, ...], int] | None:
    """(dim[0..7], datatype code) from a NIfTI-1/2 header (``.nii`` or ``.nii.gz``), or None
    if the file is not a readable NIfTI."""
    try:
        opener = gzip.open if str(path).endswith(".gz") else open
        with opener(path, "rb") as stream:
            header = stream.read(540)
        for endian in "<>":
            size = struct.unpack(endian + "i", header[:4])[0]
            if size == 348:
                return (
                    struct.unpack(endian + "8h", header[40:56]),
                    struct.unpack(endian + "h", header[70:72])[0],
                )
            if size == 540:
                return (
                    struct.unpack(endian + "8q", header[16:80]),
                    struct.unpack(endian + "h", header[12:14])[0],
                )
    except (OSError, EOFError, struct.error, ValueError):
        pass
    return None


def nifti_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(voxels in the first three dimensions, bytes per stored voxel) from a NIfTI-1/2
    header (``.nii`` or ``.nii.gz``), or None if the file is not a readable NIfTI."""
    header = _nifti_header(path)
    if header is None:
        return None
    dims, datatype = header
    voxels = math.prod(max(int(d), 1) for d in dims[1:4])
    return voxels, _NIFTI_DTYPE_BYTES.get(datatype, 8)


_NIFTI_NUMPY = {
    2: "u1",
    4: "i2",
    8: "i4",
    16: "f4",
    64: "f8",
    256: "i1",
    512: "u2",
    768: "u4",
    1024: "i8",
    1280: "u8",
}


def _structure_table(scheme: str, discs_file: bool):
    """Raw label -> structure number (0: not a structure) as the mesh stage will see them."""
    import numpy as np

    from .io.labels import TOTALSEGMENTATOR_DISC_CLASS, TOTALSEGMENTATOR_VERTEBRAE

    table = np.zeros(32768, dtype=np.int16)
    if scheme == "totalsegmentator":
        if discs_file:
            table[TOTALSEGMENTATOR_DISC_CLASS] = 1  # all discs as one box: an upper bound
        else:
            for raw, label in TOTALSEGMENTATOR_VERTEBRAE.items():
                table[raw] = label
        return table
    table[1:29] = np.arange(1, 29)
    if scheme != "verse":
        table[101:129] = np.arange(101, 129)
        table[201:229] = np.arange(201, 229)  # endplates: merged into boxes by the model
    return table


def structure_boxes(
    path: str | os.PathLike, scheme: str = "spineps", discs_file: bool = False, slab_voxels: int = 2**24
) -> tuple[tuple[int, int, int], dict[int, tuple[np.ndarray, np.ndarray]]] | None:
    """(volume shape (3,), {label: (low (3,), high (3,)) voxel bounding box, high exclusive})
    of a NIfTI label map, for the labels the mesh stage uses (SPINEPS endplates 201-228
    separately).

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
                if dtype.kind == "f":  # integral labels (the stage rejects others)
                    values = np.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)
                if dtype.itemsize > 1 or dtype.kind != "u":
                    values = np.clip(values, 0, len(table) - 1).astype(np.int32)
                values = table[values]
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
        return shape, {label: (lows[label], highs[label]) for label in lows}
    except (OSError, EOFError, struct.error, ValueError, zlib.error):
        return None


def _request(mb: float) -> int:
    """A memory request: the estimate plus the safety margin, rounded up to 32 MB."""
    return max(MIN_MEM_MB, int(math.ceil(mb * SAFETY / ROUND_MB)) * ROUND_MB)


def _box_voxels(low, high, margin: int, shape=None) -> int:
    """Voxels of the box ``low``..``high`` grown by ``margin`` (clipped to ``shape`` if given)."""
    size = 1
    for axis, (lo, hi) in enumerate(zip(low, high)):
        lo, hi = int(lo) - margin, int(hi) + margin
        if shape is not None:
            lo, hi = max(lo, 0), min(hi, shape[axis])
        size *= hi - lo
    return size


def mesh_memory_mb(paths, scheme: str = "spineps", endplates: str = "disc") -> float:
    """Estimated peak memory (MB) of the mesh stage for the label map(s) ``paths`` (the
    segmentation, then an optional TotalSegmentator discs file); see the module docstring."""
    import numpy as np

    total = MESH_BASE_MB
    for index, path in enumerate(_paths(paths)):
        size = nifti_size(path)
        if size is None:
            continue
        voxels, stored = size
        is_float = _nifti_is_float(path)
        per_voxel = (2 * stored if is_float else stored) + (
            MESH_DISCS_FILE_BYTES if index else MESH_VOLUME_BYTES.get(scheme, max(MESH_VOLUME_BYTES.values()))
        )
        total += voxels * per_voxel / 2**20
        scan = structure_boxes(path, scheme, discs_file=index > 0)
        if scan is None:  # unreadable this way: one box as large as the volume
            side = round(voxels ** (1 / 3))
            shape, boxes = (side, side, side), {1: (np.zeros(3), np.full(3, side))}
            if scheme == "spineps":
                boxes[201] = boxes[1]
        else:
            shape, boxes = scan
        merged: dict[int, tuple] = {}
        for label, (low, high) in boxes.items():
            key = label - 100 if label > 200 and (endplates == "disc" and label - 100 in boxes) else label
            if key in merged:
                low, high = np.minimum(merged[key][0], low), np.maximum(merged[key][1], high)
            merged[key] = (low, high)
        # the marching-cubes window: the box and one voxel around it
        largest = max(
            (_box_voxels(low, high, 1) for key, (low, high) in merged.items() if key < 200), default=0
        )
        total += largest * MESH_BOX_BYTES / 2**20
        moved = [
            boxes[label]
            for label in boxes
            if label > 200 and (endplates == "vertebra" or (endplates == "disc" and label - 100 not in boxes))
        ]
        if moved:
            low = np.min([b[0] for b in moved], axis=0)
            high = np.max([b[1] for b in moved], axis=0)
            crop = _box_voxels(low, high, ENDPLATE_MARGIN_VOXELS, shape)
            total += crop * MESH_ENDPLATE_CROP_BYTES / 2**20
    return total


def mesh_mem_mb(paths, scheme: str = "spineps", endplates: str = "disc") -> int:
    """Memory request (MB) of the mesh stage for the label map(s) ``paths``: the estimate
    of :func:`mesh_memory_mb` + 25 %, rounded up to 32 MB."""
    return _request(mesh_memory_mb(paths, scheme, endplates))


def _nifti_is_float(path: str | os.PathLike) -> bool:
    """True if the NIfTI stores floating-point voxels (datatype 16, 32, 64, 1536, 1792, 2048)."""
    header = _nifti_header(path)
    return header is not None and header[1] in (16, 32, 64, 1536, 1792, 2048)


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


@dataclass(frozen=True)
class FolderSizeModel:
    """Requests of a stage that grow linearly with the size of the mesh files it reads.

    Attributes
    ----------
    base_mb, mb_per_input_mb : memory estimate ``base_mb + mb_per_input_mb x input MB``
        (before the safety margin of :func:`_request`).
    base_min, min_per_input_mb : wall time ``base_min + ceil(min_per_input_mb x input MB)``,
        minutes.
    """

    base_mb: float
    mb_per_input_mb: float
    base_min: int
    min_per_input_mb: float

    def mem_mb(self, paths) -> int:
        """Memory request (MB) for the input folder(s) or file(s) ``paths``."""
        return _request(self.base_mb + self.mb_per_input_mb * folder_mb(paths))

    def runtime_min(self, paths) -> int:
        """Wall-time request (minutes) for the input folder(s) or file(s) ``paths``."""
        return int(self.base_min + math.ceil(self.min_per_input_mb * folder_mb(paths)))


# fitted to the measurements of the module docstring (smooth, fe and qc)
SMOOTH_MODEL = FolderSizeModel(base_mb=330.0, mb_per_input_mb=26.0, base_min=10, min_per_input_mb=1.0)
FE_MODEL = FolderSizeModel(base_mb=435.0, mb_per_input_mb=22.0, base_min=10, min_per_input_mb=1.0)
QC_MODEL = FolderSizeModel(base_mb=360.0, mb_per_input_mb=8.0, base_min=10, min_per_input_mb=0.5)


def smooth_mem_mb(paths) -> int:
    """Memory request (MB) of the smooth stage for the raw mesh folder(s) ``paths``."""
    return SMOOTH_MODEL.mem_mb(paths)


def smooth_runtime_min(paths) -> int:
    """Wall-time request (minutes) of the smooth stage: 10 min + 1 min per MB of raw PLY."""
    return SMOOTH_MODEL.runtime_min(paths)


def fe_mem_mb(paths) -> int:
    """Memory request (MB) of the fe stage for the smoothed mesh folder(s) ``paths``."""
    return FE_MODEL.mem_mb(paths)


def fe_runtime_min(paths) -> int:
    """Wall-time request (minutes) of the fe stage: 10 min + 1 min per MB of smoothed PLY."""
    return FE_MODEL.runtime_min(paths)


def qc_mem_mb(paths) -> int:
    """Memory request (MB) of the qc stage for the mesh folders (raw, smoothed, conventional)."""
    return QC_MODEL.mem_mb(paths)


def qc_runtime_min(paths) -> int:
    """Wall-time request (minutes) of the qc stage: 10 min + 0.5 min per MB of meshes."""
    return QC_MODEL.runtime_min(paths)
