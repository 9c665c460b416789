"""Label maps in, structures out: every scheme mapped to the SPINEPS/VerSe numbering.

The canonical label volume that leaves this module holds vertebra ``X`` as label
``X`` (C1-C7 = 1-7, T1-T12 = 8-19, L1-L6 = 20-25, S1 = 26, coccyx = 27, T13 = 28)
and the intervertebral disc below vertebra ``X`` as label ``100 + X``. Endplate
voxels (SPINEPS ``200 + X``) are already resolved by the endplate policy.
The affine maps voxel indices (i, j, k) to world coordinates in millimetres.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCHEMES = (
    "spineps",
    "verse",
    "totalsegmentator",
    "totalsegmentator_vertebrae_mr",
    "totalsegmentator_total_mr",
    "totalspineseg",
    "totalspineseg_legacy",
    "binary",
)
ENDPLATE_POLICIES = ("disc", "vertebra", "ignore")

VERTEBRA_LABELS = frozenset(range(1, 29))
DISC_LABELS = frozenset(100 + x for x in VERTEBRA_LABELS)
ENDPLATE_LABELS = frozenset(200 + x for x in VERTEBRA_LABELS)

# Cranial-to-caudal order of the SPINEPS/VerSe vertebra labels (T13 = 28 after T12,
# L6 = 25 after L5, coccyx last).
CRANIOCAUDAL_ORDER = tuple(list(range(1, 20)) + [28] + list(range(20, 28)))
TRANSITIONAL_LABELS = frozenset({25, 28})  # L6 and T13: most spines have neither

LEVEL_NAMES = {
    **{i: f"C{i}" for i in range(1, 8)},
    **{i + 7: f"T{i}" for i in range(1, 13)},
    **{i + 19: f"L{i}" for i in range(1, 7)},
    26: "S1",
    27: "Co",
    28: "T13",
}

# TotalSegmentator v2 "total" task class ids -> SPINEPS/VerSe vertebra labels.
TOTALSEGMENTATOR_VERTEBRAE = {
    25: 26,
    26: 26,
    27: 24,
    28: 23,
    29: 22,
    30: 21,
    31: 20,
    **{32 + i: 19 - i for i in range(12)},  # T12..T1 -> 19..8
    **{44 + i: 7 - i for i in range(7)},
}  # C7..C1 -> 7..1
TOTALSEGMENTATOR_DISC_CLASS = 2  # "vertebrae_body" task: 1 = body, 2 = disc

# TotalSegmentator "vertebrae_mr" task (totalsegmentator/map_to_binary.py): 1 sacrum,
# 2 L5 .. 6 L1, 7 T12 .. 18 T1, 19 C7 .. 25 C1. No discs: the "total_mr" task's merged
# disc class (20 "intervertebral_discs") may be given as the discs file.
TOTALSEGMENTATOR_VERTEBRAE_MR = {1: 26, **{2 + i: 24 - i for i in range(24)}}
TOTALSEGMENTATOR_TOTAL_MR_DISC_CLASS = 20

# TotalSpineSeg (neuropoly/totalspineseg README, "List of Classes"): vertebrae 11-17 C1-C7,
# 21-32 T1-T12, 41-45 L1-L5, 50 sacrum; discs 63-67 C2-C3..C6-C7, 71 C7-T1, 72-82
# T1-T2..T11-T12, 91 T12-L1, 92-95 L1-L2..L4-L5, 100 L5-S; 1 spinal cord, 2 canal.
TOTALSPINESEG = {
    **{11 + i: 1 + i for i in range(7)},
    **{21 + i: 8 + i for i in range(12)},
    **{41 + i: 20 + i for i in range(5)},
    50: 26,
    **{63 + i: 102 + i for i in range(5)},
    71: 107,
    **{72 + i: 108 + i for i in range(11)},
    91: 119,
    **{92 + i: 120 + i for i in range(4)},
    100: 124,
}
TOTALSPINESEG_IGNORED = frozenset({1, 2})
# The earlier TotalSpineSeg release (TotalSegmentator v1 vertebra numbering): vertebrae
# 18 L5 .. 41 C1, 92 sacrum, 200 cord, 201 canal, discs 202 L5-S .. 224 C2-C3.
TOTALSPINESEG_LEGACY = {
    **{18 + i: 24 - i for i in range(24)},
    92: 26,
    **{202 + i: 124 - i for i in range(23)},
}
TOTALSPINESEG_LEGACY_IGNORED = frozenset({200, 201})

LEVEL_LABELS = {name.upper(): label for label, name in LEVEL_NAMES.items()}


def parse_level(text: str | int) -> int:
    """A vertebra level name (``'T11'``, ``'l5'``, ``'S1'``) or label number (``'18'``) ->
    SPINEPS/VerSe label. Raises ValueError for anything else."""
    value = str(text).strip().upper()
    if value.isdigit() and int(value) in VERTEBRA_LABELS:
        return int(value)
    if value in LEVEL_LABELS:
        return LEVEL_LABELS[value]
    raise ValueError(f"{str(text)!r} is not a vertebra level (C1-C7, T1-T13, L1-L6, S1, Co or a label 1-28)")


# Header sanity: voxel edge lengths (mm) from the affine must lie in this range and agree
# with the header's pixdim within this relative tolerance.
VOXEL_SIZE_RANGE_MM = (0.01, 50.0)
VOXEL_SIZE_TOLERANCE = 0.01
# OSError numbers that mean the machine, not the file, failed: re-raised, never blamed on
# the input (see spineflow.stage's failure classes).
ENVIRONMENT_ERRNOS = frozenset(
    {
        errno.EIO,
        errno.ENOSPC,
        errno.EDQUOT,
        errno.ENOMEM,
        errno.ESTALE,
        errno.ETIMEDOUT,
        errno.EAGAIN,
        errno.EINTR,
        errno.ENFILE,
        errno.EMFILE,
        errno.ENOLCK,
        errno.ECONNRESET,
        errno.EREMOTEIO,
        errno.ENOTCONN,
        errno.EHOSTDOWN,
    }
)


class SubjectInputError(ValueError):
    """A subject's input cannot be used. The message names subject, file and problem."""

    def __init__(self, subject: str | None, path: str | os.PathLike | None, problem: str):
        self.subject = subject
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"subject {subject or '?'}: {self.path or '?'}: {problem}")


@dataclass
class LabelMap:
    """A canonical instance label volume.

    Attributes
    ----------
    labels : (I, J, K) int16, vertebra X = X, disc below X = 100 + X, background 0.
    affine : (4, 4) float64, voxel index -> world mm.
    scheme : the input scheme it was read with.
    notes : what was assumed, merged or dropped while reading.
    """

    labels: np.ndarray
    affine: np.ndarray
    scheme: str
    notes: list[str] = field(default_factory=list)
    _regions: list[tuple[slice, ...] | None] | None = field(default=None, repr=False, compare=False)

    @property
    def spacing_mm(self) -> np.ndarray:
        """Voxel edge lengths in mm along i, j, k, shape (3,)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def regions(self) -> list[tuple[slice, ...] | None]:
        """:func:`label_regions` of ``labels``, scanned once: ``labels`` must not change after
        the first call (a reader that already scanned them passes ``_regions``)."""
        if self._regions is None:
            self._regions = label_regions(self.labels)
        return self._regions

    def structure_labels(self) -> list[int]:
        """Labels present, vertebrae first, each group sorted."""
        return ordered_structures(_present(self.regions()))


def label_regions(labels: np.ndarray) -> list[tuple[slice, ...] | None]:
    """``scipy.ndimage.find_objects`` of an integer volume: bounding box of label ``i`` at
    index ``i - 1`` (None where absent), read in memory order.

    NIfTI volumes arrive Fortran-ordered; find_objects walks them in C order, ten times
    slower on a 0.5 mm spine, so such a volume is scanned through its transpose.
    """
    from scipy import ndimage  # imported by the stages that read or label volumes

    if labels.flags.f_contiguous and not labels.flags.c_contiguous:
        return [None if region is None else region[::-1] for region in ndimage.find_objects(labels.T)]
    return ndimage.find_objects(labels)


def present_labels(labels: np.ndarray) -> set[int]:
    """The positive labels that occur in an integer volume.

    One pass of :func:`label_regions`, without sorting or copying the volume
    (``np.unique`` sorts a flattened copy: seconds on a 0.5 mm spine).
    """
    if labels.size == 0:
        return set()
    if labels.dtype.kind == "b":
        return {1} if labels.any() else set()
    return _present(label_regions(labels))


def _present(regions: list[tuple[slice, ...] | None]) -> set[int]:
    """The labels of a :func:`label_regions` list that have a region."""
    return {index + 1 for index, region in enumerate(regions) if region is not None}


def ordered_structures(present: set[int]) -> list[int]:
    """Vertebra labels of ``present`` sorted, then disc labels sorted (others dropped)."""
    return sorted(present & VERTEBRA_LABELS) + sorted(present & DISC_LABELS)


def structure_name(label: int) -> str:
    """``vertebra-20`` for a vertebra label, ``disc-120`` for a disc label."""
    if label in VERTEBRA_LABELS:
        return f"vertebra-{label}"
    if label in DISC_LABELS:
        return f"disc-{label}"
    raise ValueError(f"label {label} is neither a vertebra (1-28) nor a disc (101-128)")


def parse_structure_name(name: str) -> tuple[str, int]:
    """``'disc-120'`` -> ``('disc', 120)``."""
    kind, _, number = name.partition("-")
    if kind not in ("vertebra", "disc") or not number.isdigit():
        raise ValueError(f"not a structure name: {name!r}")
    return kind, int(number)


def _step(label: int, step: int, present) -> int | None:
    index = CRANIOCAUDAL_ORDER.index(label) + step
    while 0 <= index < len(CRANIOCAUDAL_ORDER):
        candidate = CRANIOCAUDAL_ORDER[index]
        if candidate not in TRANSITIONAL_LABELS or (present is not None and candidate in present):
            return candidate
        index += step
    return None


def vertebra_above(label: int, present: Collection[int] | None = None) -> int | None:
    """The next cranial vertebra label in the anatomical order, or None above C1.

    The transitional vertebrae T13 (28) and L6 (25) count only when ``present`` (the
    vertebra labels of the subject) holds them: above L1 is T12 unless T13 is present.
    """
    return _step(label, -1, present)


def vertebra_below(label: int, present: Collection[int] | None = None) -> int | None:
    """The next caudal vertebra label in the anatomical order, or None below the coccyx.

    T13 (28) and L6 (25) count only when ``present`` holds them (see :func:`vertebra_above`).
    """
    return _step(label, +1, present)


def disc_neighbours(disc_label: int, present: Collection[int] | None = None) -> tuple[int, int | None]:
    """(vertebra above, vertebra below) of disc ``100 + X``: X and the next caudal vertebra
    (T13 and L6 only if in ``present``, the subject's vertebra labels)."""
    above = disc_label - 100
    return above, vertebra_below(above, present)


def read_nifti(path: str | os.PathLike, subject: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a 3-D integral label image; return (integer labels, affine voxel -> world mm).

    Raises
    ------
    SubjectInputError
        Missing or unreadable file, not 3-D, non-integral or non-finite values,
        a singular or non-finite affine, or zero/NaN spacing.
    """
    import nibabel as nib  # imported by the stages that read or label volumes

    path = Path(path)
    _check_regular_file(path, subject)
    try:
        image = nib.load(str(path))
    except Exception as error:  # nibabel raises many types for non-NIfTI input
        _reraise_environmental(error)
        raise SubjectInputError(subject, path, f"not a readable NIfTI image ({error})") from None
    if not isinstance(image, (nib.Nifti1Image, nib.Nifti2Image)):
        raise SubjectInputError(subject, path, f"not a NIfTI image ({type(image).__name__})")
    shape = image.shape
    if len(shape) > 3 and all(s == 1 for s in shape[3:]):
        shape = shape[:3]
    if len(shape) != 3:
        raise SubjectInputError(
            subject, path, f"image is {len(image.shape)}-D {image.shape}, expected a 3-D label map"
        )
    zooms = _stored_spacing(path, image)
    if not np.all(np.isfinite(zooms)) or np.any(zooms <= 0):
        raise SubjectInputError(subject, path, f"voxel spacing {zooms.tolist()} is not positive and finite")
    affine = np.asarray(image.affine, dtype=np.float64)
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise SubjectInputError(subject, path, "affine is singular or not finite")
    check_voxel_sizes(affine, zooms, _qform_zooms(image), subject, path)
    try:
        data = np.asanyarray(image.dataobj).reshape(shape)
    except Exception as error:  # truncated gzip streams surface here
        _reraise_environmental(error)
        raise SubjectInputError(subject, path, f"image data cannot be read ({error})") from None
    if data.dtype.kind == "f":
        if not np.all(np.isfinite(data)):
            raise SubjectInputError(subject, path, "labels contain NaN or infinite values")
        rounded = np.rint(data)
        bad = rounded != data
        if bad.any():
            examples = np.unique(data[bad])[:5].tolist()
            raise SubjectInputError(
                subject, path, f"labels are not integral ({int(bad.sum())} voxels, e.g. {examples})"
            )
        data = rounded
    elif data.dtype.kind not in "iub":
        raise SubjectInputError(subject, path, f"unsupported voxel type {data.dtype}")
    if data.size and (data.min() < 0 or data.max() > 32767):
        raise SubjectInputError(
            subject, path, f"labels outside 0..32767 (min {data.min()}, max {data.max()})"
        )
    return data.astype(np.int16), affine


def _check_regular_file(path: Path, subject: str | None) -> None:
    """Raise a precise :class:`SubjectInputError` unless ``path`` is (a link to) a regular file."""
    try:
        link = path.lstat()
    except FileNotFoundError:
        raise SubjectInputError(subject, path, "file does not exist") from None
    except NotADirectoryError:
        raise SubjectInputError(
            subject, path, "file does not exist (a parent of it is a file, not a folder)"
        ) from None
    except PermissionError:
        raise SubjectInputError(subject, path, "cannot be read: permission denied on its folder") from None
    try:
        target = path.stat()
    except FileNotFoundError:
        raise SubjectInputError(
            subject, path, f"dangling symbolic link (to {os.readlink(path)}, which does not exist)"
        ) from None
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise SubjectInputError(
                subject, path, "symbolic link loop (the link resolves to itself)"
            ) from None
        _reraise_environmental(error)
        raise SubjectInputError(subject, path, f"cannot be read ({error.strerror})") from None
    kind = target.st_mode
    if stat.S_ISREG(kind):
        if not os.access(path, os.R_OK):
            raise SubjectInputError(subject, path, "cannot be read: permission denied")
        return
    via = " (through a symbolic link)" if stat.S_ISLNK(link.st_mode) else ""
    what = (
        "a directory"
        if stat.S_ISDIR(kind)
        else "a named pipe (FIFO)"
        if stat.S_ISFIFO(kind)
        else "a socket"
        if stat.S_ISSOCK(kind)
        else "a device"
        if stat.S_ISCHR(kind) or stat.S_ISBLK(kind)
        else "not a regular file"
    )
    raise SubjectInputError(subject, path, f"is {what}{via}, not a NIfTI file")


def _reraise_environmental(error: BaseException) -> None:
    """Re-raise ``error`` if it (or its cause) is an OSError of the machine, not the file."""
    link: BaseException | None = error
    while link is not None:
        if isinstance(link, OSError) and link.errno in ENVIRONMENT_ERRNOS:
            raise error
        if isinstance(link, MemoryError):
            raise error
        link = link.__cause__ or link.__context__


def _qform_zooms(image) -> np.ndarray | None:
    """Voxel sizes (mm, (3,)) of the qform when it is set alongside an sform, else None."""
    header = image.header
    try:
        if int(header["sform_code"]) > 0 and int(header["qform_code"]) > 0:
            return np.linalg.norm(header.get_qform()[:3, :3], axis=0)
    except Exception:  # a header nibabel cannot decode a qform from is judged by pixdim alone
        return None
    return None


def check_voxel_sizes(
    affine: np.ndarray, pixdim: np.ndarray, qform: np.ndarray | None, subject: str | None, path
) -> None:
    """Raise :class:`SubjectInputError` if the voxel sizes (mm) the (4, 4) ``affine`` implies
    are outside :data:`VOXEL_SIZE_RANGE_MM` or differ from the header's ``pixdim`` (3,) (or
    the qform's, when both forms are set) by more than :data:`VOXEL_SIZE_TOLERANCE`
    (relative)."""
    sizes = np.linalg.norm(affine[:3, :3], axis=0)
    low, high = VOXEL_SIZE_RANGE_MM
    shown = [float(f"{v:.6g}") for v in sizes]
    if np.any(sizes < low) or np.any(sizes > high):
        raise SubjectInputError(
            subject,
            path,
            f"voxel size from the affine {shown} mm is outside {low:g}-{high:g} mm (corrupt sform/qform?)",
        )
    for name, other in (("pixdim", pixdim), ("qform", qform)):
        if other is None:
            continue
        other = np.asarray(other, dtype=float)
        if np.any(np.abs(sizes - other) > VOXEL_SIZE_TOLERANCE * np.maximum(sizes, other)):
            raise SubjectInputError(
                subject,
                path,
                f"voxel size from the affine {shown} mm disagrees with the "
                f"header's {name} {[float(f'{v:.6g}') for v in other]} mm "
                f"(more than {VOXEL_SIZE_TOLERANCE:.0%})",
            )


def _stored_spacing(path: Path, image) -> np.ndarray:
    """Voxel spacing (mm, shape (3,)) as stored in the header: nibabel's loader silently
    replaces a zero ``pixdim`` by 1, which would hide a corrupt header."""
    import nibabel as nib  # imported by the stages that read or label volumes

    try:
        with nib.openers.ImageOpener(str(path)) as stream:
            raw = type(image.header).from_fileobj(stream, check=False)
        return np.asarray(raw["pixdim"][1:4], dtype=float)
    except Exception:  # fall back to nibabel's (checked) view of the header
        return np.asarray(image.header.get_zooms()[:3], dtype=float)


def load_label_map(
    path: str | os.PathLike,
    scheme: str = "spineps",
    discs_path: str | os.PathLike | None = None,
    endplates: str = "disc",
    subject: str | None = None,
    first_level: int | str | None = None,
    foreground_label: int | None = None,
) -> LabelMap:
    """Read one subject's segmentation in any supported scheme into a canonical :class:`LabelMap`.

    Parameters
    ----------
    path : the instance label map (SPINEPS ``seg-vert``, VerSe mask, or TotalSegmentator
        ``total`` task file).
    scheme : one of :data:`SCHEMES` (README, "Label schemes", has their label tables).
    discs_path : TotalSegmentator ``vertebrae_body`` file for ``'totalsegmentator'``, or the
        ``total_mr`` file for ``'totalsegmentator_vertebrae_mr'`` (optional).
    endplates : SPINEPS endplate voxels (200 + X) join the disc (``'disc'``, default), the
        nearest vertebra (``'vertebra'``), or are dropped (``'ignore'``).
    subject : subject id, for error messages.
    first_level : scheme ``'binary'``: the level of the most cranial component
        (``'T11'`` or a label); required there, refused elsewhere.
    foreground_label : scheme ``'binary'``: the label that is foreground (default: the
        image's only positive label).
    """
    if scheme not in SCHEMES:
        raise SubjectInputError(subject, path, f"unknown scheme {scheme!r} (known: {', '.join(SCHEMES)})")
    if endplates not in ENDPLATE_POLICIES:
        raise ValueError(f"endplates must be one of {ENDPLATE_POLICIES}, got {endplates!r}")
    if scheme == "totalsegmentator_total_mr":
        raise SubjectInputError(subject, path, TOTAL_MR_MERGED)
    if scheme != "binary" and (first_level is not None or foreground_label is not None):
        raise SubjectInputError(subject, path, "first_level and label are only used with scheme 'binary'")
    if scheme == "binary" and first_level is None:
        raise SubjectInputError(
            subject,
            path,
            "scheme 'binary' needs the level of its most "
            "cranial component (sample sheet column "
            "first_level, e.g. T11)",
        )
    disc_schemes = ("totalsegmentator", "totalsegmentator_vertebrae_mr")
    if discs_path is not None and scheme not in disc_schemes:
        raise SubjectInputError(
            subject,
            discs_path,
            "a discs file is only used with schemes 'totalsegmentator' and 'totalsegmentator_vertebrae_mr'",
        )
    data, affine = read_nifti(path, subject)
    if scheme == "spineps":
        label_map = _from_spineps(data, affine, endplates, subject, path)
    elif scheme == "verse":
        label_map = _from_verse(data, affine, subject, path)
    elif scheme == "totalspineseg":
        label_map = _from_table(data, affine, TOTALSPINESEG, TOTALSPINESEG_IGNORED, scheme, subject, path)
    elif scheme == "totalspineseg_legacy":
        label_map = _from_table(
            data, affine, TOTALSPINESEG_LEGACY, TOTALSPINESEG_LEGACY_IGNORED, scheme, subject, path
        )
    elif scheme == "binary":
        try:
            first = parse_level(first_level)
        except ValueError as error:
            raise SubjectInputError(subject, path, f"first_level: {error}") from None
        label_map = _from_binary(data, affine, first, foreground_label, subject, path)
    else:
        discs = None
        if discs_path is not None:
            discs, discs_affine = read_nifti(discs_path, subject)
            if discs.shape != data.shape or not np.allclose(discs_affine, affine, atol=1e-3):
                raise SubjectInputError(
                    subject, discs_path, f"discs file is not on the same grid as {Path(path).name}"
                )
        if scheme == "totalsegmentator":
            label_map = _from_totalsegmentator(data, affine, discs, subject, path)
        else:
            _check_known(data, frozenset(TOTALSEGMENTATOR_VERTEBRAE_MR), scheme, subject, path)
            label_map = _from_totalsegmentator(
                data,
                affine,
                discs,
                subject,
                path,
                TOTALSEGMENTATOR_VERTEBRAE_MR,
                TOTALSEGMENTATOR_TOTAL_MR_DISC_CLASS,
                scheme,
                "TotalSegmentator vertebrae_mr class ids mapped to SPINEPS/VerSe vertebra labels",
                "total_mr",
            )
    if not label_map.structure_labels():
        raise SubjectInputError(subject, path, "no vertebra or disc label in the image (empty mask)")
    return label_map


def _check_known(
    data: np.ndarray, known: frozenset[int], scheme: str, subject, path
) -> list[tuple[slice, ...] | None]:
    """Raise unless every label of ``data`` is ``known``; return :func:`label_regions`."""
    regions = label_regions(data) if data.size else []
    unknown = sorted(_present(regions) - known)
    if unknown:
        raise SubjectInputError(subject, path, f"labels {unknown[:10]} are outside the {scheme} scheme")
    return regions


def _from_spineps(data, affine, endplates, subject, path) -> LabelMap:
    regions = _check_known(data, VERTEBRA_LABELS | DISC_LABELS | ENDPLATE_LABELS, "spineps", subject, path)
    labels = data  # read_nifti's own array: relabelled in place
    notes: list[str] = []
    present = _present(regions)
    endplate_labels = sorted(present & ENDPLATE_LABELS)
    if endplate_labels:
        endplate = labels >= 200
        count = int(np.count_nonzero(endplate))
        if endplates == "disc":
            merged = [label for label in endplate_labels if label - 100 in present]
            has_disc = np.zeros(max(present) + 1, dtype=bool)
            has_disc[merged] = True
            has_disc = has_disc[labels]
            labels[has_disc] -= 100
            orphans = endplate & ~has_disc
            notes.append(
                f"{int(np.count_nonzero(has_disc))} endplate voxels (200+X) merged into their disc (100+X)"
            )
            if orphans.any():
                _assign_to_nearest_vertebra(labels, orphans, affine)
                notes.append(
                    f"{int(np.count_nonzero(orphans))} endplate voxels whose disc is not "
                    "in the image assigned to the nearest vertebra"
                )
                regions = None
            else:
                for label in merged:
                    regions[label - 101] = tuple(
                        slice(min(a.start, b.start), max(a.stop, b.stop))
                        for a, b in zip(regions[label - 101], regions[label - 1])
                    )
                    regions[label - 1] = None
        elif endplates == "ignore":
            labels[endplate] = 0
            notes.append(f"{count} endplate voxels (200+X) dropped")
            for label in endplate_labels:
                regions[label - 1] = None
        else:
            _assign_to_nearest_vertebra(labels, endplate, affine)
            notes.append(f"{count} endplate voxels (200+X) assigned to the nearest vertebra")
            regions = None
    return LabelMap(labels, affine, "spineps", notes, regions)


def _assign_to_nearest_vertebra(
    labels: np.ndarray, voxels: np.ndarray, affine: np.ndarray, margin_voxels: int = 8
) -> None:
    """Relabel ``voxels`` (bool mask) in place with the label of the nearest vertebra voxel (mm).

    The distance transform runs on the voxels' bounding box grown by ``margin_voxels``; a
    vertebra voxel outside it is at least that margin away, so the crop's answer is exact
    wherever it is nearer than the margin, and the full volume is used otherwise.
    """
    from scipy import ndimage  # imported by the stages that read or label volumes

    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    region = ndimage.find_objects(voxels.astype(np.uint8))[0]
    crop = tuple(
        slice(max(s.start - margin_voxels, 0), min(s.stop + margin_voxels, n))
        for s, n in zip(region, labels.shape)
    )
    for window in (crop, tuple(slice(0, n) for n in labels.shape)):
        window_labels, window_voxels = labels[window], voxels[window]
        vertebra = (window_labels > 0) & (window_labels < 100) & ~window_voxels
        if not vertebra.any():
            continue
        distance, nearest = ndimage.distance_transform_edt(~vertebra, sampling=spacing, return_indices=True)
        if window is crop and distance[window_voxels].max() > margin_voxels * spacing.min():
            continue
        window_labels[window_voxels] = window_labels[tuple(i[window_voxels] for i in nearest)]
        return
    labels[voxels] = 0


def _from_verse(data, affine, subject, path) -> LabelMap:
    regions = _check_known(data, VERTEBRA_LABELS, "verse", subject, path)
    return LabelMap(data, affine, "verse", ["VerSe masks have no discs: no endplate selection"], regions)


TOTAL_MR_MERGED = (
    "TotalSegmentator total_mr labels all vertebrae as one class (19 'vertebrae') and all discs "
    "as one (20 'intervertebral_discs'), so the levels cannot be told apart: segment with the "
    "vertebrae_mr task (scheme totalsegmentator_vertebrae_mr, total_mr file as discs) or "
    "TotalSpineSeg (scheme totalspineseg), or mesh class 19 with scheme binary, label 19 and a "
    "first_level"
)


def _lookup(table: dict[int, int], data: np.ndarray) -> np.ndarray:
    """``data`` relabelled through ``table`` (labels not in it -> 0), int16."""
    lut = np.zeros(max(int(data.max(initial=0)), *table) + 1, dtype=np.int16)
    lut[list(table)] = list(table.values())
    return lut[data]


def _from_table(
    data, affine, table: dict[int, int], ignored: frozenset[int], scheme: str, subject, path
) -> LabelMap:
    """A scheme that is a fixed class table (TotalSpineSeg): unknown labels are an error."""
    _check_known(data, frozenset(table) | ignored, scheme, subject, path)
    notes = [
        f"{scheme} class ids mapped to SPINEPS/VerSe labels; classes "
        f"{sorted(ignored)} (spinal cord, canal) ignored"
    ]
    return LabelMap(_lookup(table, data), affine, scheme, notes)


def _from_binary(
    data, affine, first_level: int, foreground_label: int | None, subject, path, min_fraction: float = 0.05
) -> LabelMap:
    """One foreground label -> vertebrae from its 26-connected components, named cranial to
    caudal along world S (RAS+ +z) from ``first_level`` (T13 and L6 are never assigned).

    Components under ``min_fraction`` of the largest are noise and dropped. A component
    beside the previous level rather than below it (offset more than 60 degrees from world
    S, or under 8 mm: body and arch of a vertebra cut by the field of view) joins that
    level. Vertebrae that touch (whole-vertebra masks joined at the facets) are one
    component and so one level: binary suits masks whose vertebrae do not touch, such as
    vertebral-body masks."""
    from scipy import ndimage  # imported by the stages that read or label volumes

    present = sorted(present_labels(data))
    if foreground_label is None:
        if len(present) != 1:
            raise SubjectInputError(
                subject,
                path,
                f"scheme 'binary' needs one foreground label, "
                f"the image has {present[:10]}: name it with "
                "the sample sheet's label column",
            )
        foreground_label = present[0]
    elif foreground_label not in present:
        raise SubjectInputError(
            subject, path, f"label {foreground_label} is not in the image (labels {present[:10]})"
        )
    components, count = ndimage.label(data == foreground_label, structure=np.ones((3, 3, 3)))
    sizes = np.bincount(components.ravel())[1:]
    keep = [i + 1 for i in range(count) if sizes[i] >= min_fraction * sizes.max()]
    centres = np.asarray(ndimage.center_of_mass(components > 0, components, keep)).reshape(-1, 3)
    world = centres @ affine[:3, :3].T + affine[:3, 3]
    groups: list[list[int]] = []
    for index in np.argsort(-world[:, 2]):  # cranial first: world S is +z of RAS+
        if groups and not _stacked(world[index], groups[-1], world, sizes[np.array(keep) - 1]):
            groups[-1].append(int(index))
        else:
            groups.append([int(index)])
    names, level = {}, first_level
    for group in groups:
        if level is None:
            raise SubjectInputError(
                subject,
                path,
                f"{len(groups)} levels named from {LEVEL_NAMES[first_level]} run past the coccyx",
            )
        names.update({keep[index]: level for index in group})
        last, level = level, vertebra_below(level)
    labels = _lookup(names, components)
    notes = [
        f"binary mask (label {foreground_label}): {len(keep)} 26-connected components, "
        f"{len(groups)} levels along world S, named {LEVEL_NAMES[first_level]}-"
        f"{LEVEL_NAMES[last]} from first_level"
    ]
    if len(groups) < len(keep):
        notes.append(
            f"{len(keep) - len(groups)} components side by side with a larger one "
            "(not stacked along world S) joined its level"
        )
    if len(keep) < count:
        notes.append(
            f"{count - len(keep)} components under {min_fraction:.0%} of the largest dropped as noise"
        )
    return LabelMap(labels, affine, "binary", notes)


BINARY_STACK_ANGLE_DEG = 60.0  # offsets closer to world S than this start a new level
BINARY_STACK_MIN_MM = 8.0


def _stacked(centre: np.ndarray, group: list[int], world: np.ndarray, sizes: np.ndarray) -> bool:
    """Does a component at ``centre`` (world mm) lie cranio-caudally beyond ``group``
    (indices into ``world``, (n, 3) mm) rather than beside it (a vertebra cut by the field
    of view into body and arch)? Measured from the group's volume-weighted centroid."""
    weights = sizes[group].astype(np.float64)
    offset = centre - (world[group] * weights[:, None]).sum(axis=0) / weights.sum()
    distance = float(np.linalg.norm(offset))
    if distance < BINARY_STACK_MIN_MM:
        return False
    return abs(float(offset[2])) >= distance * np.cos(np.radians(BINARY_STACK_ANGLE_DEG))


def _from_totalsegmentator(
    data,
    affine,
    discs,
    subject,
    path,
    table: dict[int, int] = TOTALSEGMENTATOR_VERTEBRAE,
    disc_class: int = TOTALSEGMENTATOR_DISC_CLASS,
    scheme: str = "totalsegmentator",
    note: str = (
        "TotalSegmentator v2 class ids mapped to SPINEPS/VerSe vertebra labels; other classes ignored"
    ),
    discs_task: str = "vertebrae_body",
) -> LabelMap:
    from scipy import ndimage  # imported by the stages that read or label volumes

    labels = _lookup(table, data)
    notes = [note]
    if discs is None:
        notes.append(f"no {discs_task} file: no discs")
        return LabelMap(labels, affine, scheme, notes)
    disc_mask = discs == disc_class
    components, count = ndimage.label(disc_mask, structure=np.ones((3, 3, 3)))
    superior = np.array([0.0, 0.0, 1.0])  # NIfTI world space is RAS+: superior is +z
    for index, region in enumerate(ndimage.find_objects(components), start=1):
        if region is None:
            continue
        grown = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in region)
        component = components[grown] == index
        shell = ndimage.binary_dilation(component, structure=np.ones((3, 3, 3))) & ~component
        touching, contact = np.unique(labels[grown][shell], return_counts=True)
        keep = touching > 0
        touching, contact = touching[keep], contact[keep]
        if len(touching) == 0:
            notes.append(
                f"disc component {index} ({int(component.sum())} voxels) touches no vertebra: dropped"
            )
            continue
        order = np.argsort(-contact)[:2]
        pair = sorted(touching[order].tolist(), key=CRANIOCAUDAL_ORDER.index)
        if len(pair) == 2:
            above = pair[0]
        else:
            only = pair[0]
            world = _centroid_world(component, grown, affine)
            vertebra_world = _centroid_world(labels[grown] == only, grown, affine)
            is_above = (world - vertebra_world) @ superior > 0
            above = vertebra_above(only) if is_above else only
            if above is None:
                notes.append(f"disc component {index} lies above C1: dropped")
                continue
        target = component & (labels[grown] == 0)
        labels[grown][target] = 100 + above
    notes.append(
        f"{count} disc components from the {discs_task} file, each named after the vertebra above it"
    )
    return LabelMap(labels, affine, scheme, notes)


def _centroid_world(mask: np.ndarray, region: tuple[slice, ...], affine: np.ndarray) -> np.ndarray:
    index = np.argwhere(mask).mean(axis=0) + np.array([s.start for s in region])
    return affine[:3, :3] @ index + affine[:3, 3]
