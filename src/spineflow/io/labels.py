"""Label maps in, structures out: every scheme mapped to the SPINEPS/VerSe numbering.

The canonical label volume that leaves this module holds vertebra ``X`` as label
``X`` (C1-C7 = 1-7, T1-T12 = 8-19, L1-L6 = 20-25, S1 = 26, coccyx = 27, T13 = 28)
and the intervertebral disc below vertebra ``X`` as label ``100 + X``. Endplate
voxels (SPINEPS ``200 + X``) are already resolved by the endplate policy.
The affine maps voxel indices (i, j, k) to world coordinates in millimetres.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCHEMES = ("spineps", "verse", "totalsegmentator")
ENDPLATE_POLICIES = ("disc", "vertebra", "ignore")

VERTEBRA_LABELS = frozenset(range(1, 29))
DISC_LABELS = frozenset(100 + x for x in VERTEBRA_LABELS)
ENDPLATE_LABELS = frozenset(200 + x for x in VERTEBRA_LABELS)

# Cranial-to-caudal order of the SPINEPS/VerSe vertebra labels (T13 = 28 after T12,
# L6 = 25 after L5, coccyx last).
CRANIOCAUDAL_ORDER = tuple(list(range(1, 20)) + [28] + list(range(20, 28)))
TRANSITIONAL_LABELS = frozenset({25, 28})  # L6 and T13: most spines have neither

LEVEL_NAMES = {**{i: f"C{i}" for i in range(1, 8)}, **{i + 7: f"T{i}" for i in range(1, 13)},
               **{i + 19: f"L{i}" for i in range(1, 7)}, 26: "S1", 27: "Co", 28: "T13"}

# TotalSegmentator v2 "total" task class ids -> SPINEPS/VerSe vertebra labels.
TOTALSEGMENTATOR_VERTEBRAE = {25: 26, 26: 26, 27: 24, 28: 23, 29: 22, 30: 21, 31: 20,
                              **{32 + i: 19 - i for i in range(12)},   # T12..T1 -> 19..8
                              **{44 + i: 7 - i for i in range(7)}}     # C7..C1 -> 7..1
TOTALSEGMENTATOR_DISC_CLASS = 2  # "vertebrae_body" task: 1 = body, 2 = disc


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
    _regions: list[tuple[slice, ...] | None] | None = field(default=None, repr=False,
                                                             compare=False)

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
        return [None if region is None else region[::-1]
                for region in ndimage.find_objects(labels.T)]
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


def disc_neighbours(disc_label: int, present: Collection[int] | None = None
                    ) -> tuple[int, int | None]:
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
    if not path.is_file():
        raise SubjectInputError(subject, path, "file does not exist")
    try:
        image = nib.load(str(path))
    except Exception as error:  # nibabel raises many types for non-NIfTI input
        raise SubjectInputError(subject, path, f"not a readable NIfTI image ({error})") from None
    if not isinstance(image, (nib.Nifti1Image, nib.Nifti2Image)):
        raise SubjectInputError(subject, path, f"not a NIfTI image ({type(image).__name__})")
    shape = image.shape
    if len(shape) > 3 and all(s == 1 for s in shape[3:]):
        shape = shape[:3]
    if len(shape) != 3:
        raise SubjectInputError(subject, path, f"image is {len(image.shape)}-D {image.shape}, "
                                               "expected a 3-D label map")
    zooms = _stored_spacing(path, image)
    if not np.all(np.isfinite(zooms)) or np.any(zooms <= 0):
        raise SubjectInputError(subject, path, f"voxel spacing {zooms.tolist()} is not positive "
                                               "and finite")
    affine = np.asarray(image.affine, dtype=np.float64)
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise SubjectInputError(subject, path, "affine is singular or not finite")
    try:
        data = np.asanyarray(image.dataobj).reshape(shape)
    except Exception as error:  # truncated gzip streams surface here
        raise SubjectInputError(subject, path, f"image data cannot be read ({error})") from None
    if data.dtype.kind == "f":
        if not np.all(np.isfinite(data)):
            raise SubjectInputError(subject, path, "labels contain NaN or infinite values")
        rounded = np.rint(data)
        bad = rounded != data
        if bad.any():
            examples = np.unique(data[bad])[:5].tolist()
            raise SubjectInputError(subject, path, f"labels are not integral ({int(bad.sum())} "
                                                   f"voxels, e.g. {examples})")
        data = rounded
    elif data.dtype.kind not in "iub":
        raise SubjectInputError(subject, path, f"unsupported voxel type {data.dtype}")
    if data.size and (data.min() < 0 or data.max() > 32767):
        raise SubjectInputError(subject, path, f"labels outside 0..32767 "
                                               f"(min {data.min()}, max {data.max()})")
    return data.astype(np.int16), affine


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


def load_label_map(path: str | os.PathLike, scheme: str = "spineps",
                   discs_path: str | os.PathLike | None = None, endplates: str = "disc",
                   subject: str | None = None) -> LabelMap:
    """Read one subject's segmentation in any supported scheme into a canonical :class:`LabelMap`.

    Parameters
    ----------
    path : the instance label map (SPINEPS ``seg-vert``, VerSe mask, or TotalSegmentator
        ``total`` task file).
    scheme : ``'spineps'`` (default), ``'verse'`` or ``'totalsegmentator'``.
    discs_path : TotalSegmentator ``vertebrae_body`` file (optional, only for that scheme).
    endplates : SPINEPS endplate voxels (200 + X) join the disc (``'disc'``, default), the
        nearest vertebra (``'vertebra'``), or are dropped (``'ignore'``).
    subject : subject id, for error messages.
    """
    if scheme not in SCHEMES:
        raise SubjectInputError(subject, path, f"unknown scheme {scheme!r} (known: {', '.join(SCHEMES)})")
    if endplates not in ENDPLATE_POLICIES:
        raise ValueError(f"endplates must be one of {ENDPLATE_POLICIES}, got {endplates!r}")
    data, affine = read_nifti(path, subject)
    if discs_path is not None and scheme != "totalsegmentator":
        raise SubjectInputError(subject, discs_path, "a discs file is only used with scheme "
                                                     "'totalsegmentator'")
    if scheme == "spineps":
        label_map = _from_spineps(data, affine, endplates, subject, path)
    elif scheme == "verse":
        label_map = _from_verse(data, affine, subject, path)
    else:
        discs = None
        if discs_path is not None:
            discs, discs_affine = read_nifti(discs_path, subject)
            if discs.shape != data.shape or not np.allclose(discs_affine, affine, atol=1e-3):
                raise SubjectInputError(subject, discs_path, "discs file is not on the same grid "
                                                             f"as {Path(path).name}")
        label_map = _from_totalsegmentator(data, affine, discs, subject, path)
    if not label_map.structure_labels():
        raise SubjectInputError(subject, path, "no vertebra or disc label in the image (empty mask)")
    return label_map


def _check_known(data: np.ndarray, known: frozenset[int], scheme: str, subject,
                 path) -> list[tuple[slice, ...] | None]:
    """Raise unless every label of ``data`` is ``known``; return :func:`label_regions`."""
    regions = label_regions(data) if data.size else []
    unknown = sorted(_present(regions) - known)
    if unknown:
        raise SubjectInputError(subject, path, f"labels {unknown[:10]} are outside the {scheme} "
                                               "scheme")
    return regions


def _from_spineps(data, affine, endplates, subject, path) -> LabelMap:
    regions = _check_known(data, VERTEBRA_LABELS | DISC_LABELS | ENDPLATE_LABELS, "spineps",
                           subject, path)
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
            notes.append(f"{int(np.count_nonzero(has_disc))} endplate voxels (200+X) merged into "
                         "their disc (100+X)")
            if orphans.any():
                _assign_to_nearest_vertebra(labels, orphans, affine)
                notes.append(f"{int(np.count_nonzero(orphans))} endplate voxels whose disc is not "
                             "in the image assigned to the nearest vertebra")
                regions = None
            else:
                for label in merged:
                    regions[label - 101] = tuple(
                        slice(min(a.start, b.start), max(a.stop, b.stop))
                        for a, b in zip(regions[label - 101], regions[label - 1]))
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


def _assign_to_nearest_vertebra(labels: np.ndarray, voxels: np.ndarray, affine: np.ndarray,
                                margin_voxels: int = 8) -> None:
    """Relabel ``voxels`` (bool mask) in place with the label of the nearest vertebra voxel (mm).

    The distance transform runs on the voxels' bounding box grown by ``margin_voxels``; a
    vertebra voxel outside it is at least that margin away, so the crop's answer is exact
    wherever it is nearer than the margin, and the full volume is used otherwise.
    """
    from scipy import ndimage  # imported by the stages that read or label volumes

    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    region = ndimage.find_objects(voxels.astype(np.uint8))[0]
    crop = tuple(slice(max(s.start - margin_voxels, 0), min(s.stop + margin_voxels, n))
                 for s, n in zip(region, labels.shape))
    for window in (crop, tuple(slice(0, n) for n in labels.shape)):
        window_labels, window_voxels = labels[window], voxels[window]
        vertebra = (window_labels > 0) & (window_labels < 100) & ~window_voxels
        if not vertebra.any():
            continue
        distance, nearest = ndimage.distance_transform_edt(~vertebra, sampling=spacing,
                                                           return_indices=True)
        if window is crop and distance[window_voxels].max() > margin_voxels * spacing.min():
            continue
        window_labels[window_voxels] = window_labels[tuple(i[window_voxels] for i in nearest)]
        return
    labels[voxels] = 0


def _from_verse(data, affine, subject, path) -> LabelMap:
    regions = _check_known(data, VERTEBRA_LABELS, "verse", subject, path)
    return LabelMap(data, affine, "verse", ["VerSe masks have no discs: no endplate selection"],
                    regions)


def _from_totalsegmentator(data, affine, discs, subject, path) -> LabelMap:
    from scipy import ndimage  # imported by the stages that read or label volumes

    vertebra_of_class = np.zeros(max(int(data.max(initial=0)), *TOTALSEGMENTATOR_VERTEBRAE) + 1,
                                 dtype=np.int16)
    vertebra_of_class[list(TOTALSEGMENTATOR_VERTEBRAE)] = list(TOTALSEGMENTATOR_VERTEBRAE.values())
    labels = vertebra_of_class[data]
    notes = ["TotalSegmentator v2 class ids mapped to SPINEPS/VerSe vertebra labels; "
             "other classes ignored"]
    if discs is None:
        notes.append("no vertebrae_body file: no discs")
        return LabelMap(labels, affine, "totalsegmentator", notes)
    disc_mask = discs == TOTALSEGMENTATOR_DISC_CLASS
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
            notes.append(f"disc component {index} ({int(component.sum())} voxels) touches no "
                         "vertebra: dropped")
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
    notes.append(f"{count} disc components from the vertebrae_body file, each named after the "
                 "vertebra above it")
    return LabelMap(labels, affine, "totalsegmentator", notes)


def _centroid_world(mask: np.ndarray, region: tuple[slice, ...], affine: np.ndarray) -> np.ndarray:
    index = np.argwhere(mask).mean(axis=0) + np.array([s.start for s in region])
    return affine[:3, :3] @ index + affine[:3, 3]
