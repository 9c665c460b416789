"""Plausibility of a canonical label map before meshing: does it look like a labelled spine?

A label map can be read without error and still be nonsense: organ classes read as
vertebrae (a TotalSegmentator ``total_mr`` map given the ``total`` CT scheme), a binary
mask read as one vertebra, two levels merged into one label. Meshes named after the
wrong level are worse than none, so :func:`check_plausibility` measures each structure
(volume, centroid, 26-connected components, all in world mm of the NIfTI RAS+ frame, so
any voxel orientation and spacing) and reports every contradiction as one line:

- ``order``: vertebra centroids must descend along world S (+z of RAS+) in the
  cranio-caudal order of their labels (the head is superior in the world frame, as
  scanners write it);
- ``spacing``: the centroid distance of two neighbouring present vertebrae must lie within
  ``[min, max]`` mm per level step between them (T13/L6 count only when present);
- ``disc``: each disc's centroid must project between its two vertebrae' centroids
  (parameter t in ``[t_min, 1 - t_min]`` along the segment), or, with one of them present,
  lie on the right side of it along world S;
- ``volume``: each structure's volume must lie within the limits of its level (the lower
  limit is skipped for a structure touching the field of view: it may be cut);
- ``components``: a vertebra label whose two largest components are of similar size
  (smaller >= ``similar_fraction`` x larger) and stacked cranio-caudally (their centroid
  offset points within ``stack_angle_deg`` of world S and is longer than
  ``stack_min_mm``): several vertebral bodies in one label (a binary mask) or two levels
  merged. A vertebra cut by the field of view into body and arch has its two parts side by
  side (anterior-posterior), not stacked, and passes.

The limits are generous on purpose (README, "Plausibility checks", gives the margins
measured on the bundled real samples and on the phantoms); they catch gross errors, not
subtle mislabelling by one level.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .labels import (
    CRANIOCAUDAL_ORDER,
    DISC_LABELS,
    LEVEL_NAMES,
    VERTEBRA_LABELS,
    LabelMap,
    disc_neighbours,
    vertebra_below,
)

PLAUSIBILITY_POLICIES = ("fail", "warn")
SUPERIOR = np.array([0.0, 0.0, 1.0])  # NIfTI world space is RAS+: superior is +z


@dataclass(frozen=True)
class PlausibilityLimits:
    """Thresholds of :func:`check_plausibility` (mm, ml = cm^3, degrees).

    ``vertebra_volume_ml`` maps a level region (``atlas`` C1, ``axis`` C2, ``cervical``
    3-7, ``thoracic`` 8-19 and T13 28, ``lumbar`` 20-25, ``sacrum`` 26, ``coccyx`` 27) to
    (min, max) volume.
    """

    step_min_mm: float = 5.0
    step_max_mm: float = 70.0
    disc_t_min: float = 0.05
    disc_offset_max_mm: float = 60.0
    vertebra_volume_ml: dict = field(
        default_factory=lambda: {
            "atlas": (0.3, 40.0),
            "axis": (0.5, 60.0),
            "cervical": (0.5, 120.0),
            "thoracic": (1.0, 160.0),
            "lumbar": (2.0, 220.0),
            "sacrum": (2.0, 600.0),
            "coccyx": (0.1, 60.0),
        }
    )
    disc_volume_ml: tuple[float, float] = (0.1, 60.0)
    similar_fraction: float = 0.3
    stack_angle_deg: float = 45.0
    stack_min_mm: float = 8.0
    min_component_voxels: int = 20


DEFAULT_LIMITS = PlausibilityLimits()


@dataclass
class StructureStats:
    """What :func:`structure_stats` measured of one label.

    Attributes
    ----------
    label : canonical label (vertebra X, disc 100 + X).
    voxels : voxel count.
    volume_ml : volume in ml (cm^3).
    centroid_mm : (3,) float64, world mm (RAS+).
    touches_field_of_view : the label reaches the first or last voxel of an axis.
    components : [(voxels, centroid_mm (3,))] of the 26-connected components with at
        least ``min_component_voxels`` voxels, largest first (vertebrae only; else []).
    """

    label: int
    voxels: int
    volume_ml: float
    centroid_mm: np.ndarray
    touches_field_of_view: bool
    components: list = field(default_factory=list)


def level_name(label: int) -> str:
    """``'vertebra-20 (L1)'``, ``'disc-120 (L1-L2)'``."""
    if label in VERTEBRA_LABELS:
        return f"vertebra-{label} ({LEVEL_NAMES[label]})"
    below = vertebra_below(label - 100)
    return f"disc-{label} ({LEVEL_NAMES[label - 100]}-{LEVEL_NAMES.get(below, '?')})"


def _region_of(label: int) -> str:
    if label <= 2:
        return "atlas" if label == 1 else "axis"
    if label <= 7:
        return "cervical"
    if label <= 19 or label == 28:
        return "thoracic"
    if label <= 25:
        return "lumbar"
    return "sacrum" if label == 26 else "coccyx"


def structure_stats(
    label_map: LabelMap, limits: PlausibilityLimits = DEFAULT_LIMITS
) -> dict[int, StructureStats]:
    """Volume, world centroid and components of every vertebra and disc label.

    Works on each label's bounding-box crop (one scan of the volume in total).
    """
    affine = label_map.affine
    voxel_ml = abs(float(np.linalg.det(affine[:3, :3]))) / 1000.0
    shape = label_map.labels.shape
    from scipy import ndimage  # imported by the stage that meshes, not by every job

    regions = label_map.regions()
    stats: dict[int, StructureStats] = {}
    for label in label_map.structure_labels():
        region = regions[label - 1]
        mask = label_map.labels[region] == label
        offset = np.array([s.start for s in region], dtype=np.float64)
        index = np.argwhere(mask)
        centroid = affine[:3, :3] @ (index.mean(axis=0) + offset) + affine[:3, 3]
        touches = any(s.start == 0 or s.stop == n for s, n in zip(region, shape))
        components = []
        if label in VERTEBRA_LABELS:
            parts, count = ndimage.label(mask, structure=np.ones((3, 3, 3)))
            if count > 1:
                sizes = np.bincount(parts.ravel())[1:]
                keep = [i + 1 for i in np.argsort(-sizes) if sizes[i] >= limits.min_component_voxels][:8]
                centres = ndimage.center_of_mass(mask, parts, keep)
                components = [
                    (int(sizes[i - 1]), affine[:3, :3] @ (np.asarray(c) + offset) + affine[:3, 3])
                    for i, c in zip(keep, centres)
                ]
        stats[label] = StructureStats(label, len(index), len(index) * voxel_ml, centroid, touches, components)
    return stats


def _steps(upper: int, lower: int, present) -> int:
    """Level steps from vertebra ``upper`` down to ``lower`` (T13/L6 only if present)."""
    steps, label = 0, upper
    while label is not None and label != lower:
        label = vertebra_below(label, present)
        steps += 1
    return steps if label == lower else CRANIOCAUDAL_ORDER.index(lower) - CRANIOCAUDAL_ORDER.index(upper)


def check_plausibility(
    label_map: LabelMap,
    limits: PlausibilityLimits = DEFAULT_LIMITS,
    stats: dict[int, StructureStats] | None = None,
) -> list[str]:
    """Every contradiction found in ``label_map``, one line each (empty: plausible).

    Each line starts with the check's name (``order``, ``spacing``, ``disc``, ``volume``,
    ``components``) and says what contradicts what, in mm / ml.
    """
    stats = structure_stats(label_map, limits) if stats is None else stats
    problems: list[str] = []
    vertebrae = sorted((label for label in stats if label in VERTEBRA_LABELS), key=CRANIOCAUDAL_ORDER.index)
    present = set(vertebrae)
    for upper, lower in zip(vertebrae, vertebrae[1:]):
        a, b = stats[upper].centroid_mm, stats[lower].centroid_mm
        drop = float((a - b) @ SUPERIOR)
        if drop <= 0.0:
            problems.append(
                f"order: {level_name(lower)} centroid (S {b[2]:.1f} mm) is not below "
                f"{level_name(upper)} centroid (S {a[2]:.1f} mm), but it is the lower "
                "level"
            )
        steps = _steps(upper, lower, present)
        distance = float(np.linalg.norm(a - b))
        low, high = steps * limits.step_min_mm, steps * limits.step_max_mm
        if not low <= distance <= high:
            problems.append(
                f"spacing: {level_name(upper)} and {level_name(lower)} centroids are "
                f"{distance:.1f} mm apart, implausible for {steps} level step(s) "
                f"({low:.0f}-{high:.0f} mm)"
            )
    for label in sorted(label for label in stats if label in DISC_LABELS):
        problems += _disc_problems(label, stats, present, limits)
    for label, record in stats.items():
        if label in VERTEBRA_LABELS:
            low, high = limits.vertebra_volume_ml[_region_of(label)]
        else:
            low, high = limits.disc_volume_ml
        if record.volume_ml > high or (record.volume_ml < low and not record.touches_field_of_view):
            problems.append(
                f"volume: {level_name(label)} is {record.volume_ml:.1f} ml, outside "
                f"{low:g}-{high:g} ml for its level"
            )
        problems += _component_problems(record, limits)
    return problems


def _disc_problems(label: int, stats, present, limits: PlausibilityLimits) -> list[str]:
    above, below = disc_neighbours(label, present)
    centre = stats[label].centroid_mm
    if above in stats and below in stats:
        a, b = stats[above].centroid_mm, stats[below].centroid_mm
        axis = b - a
        length2 = float(axis @ axis)
        if length2 == 0.0:
            return []
        t = float((centre - a) @ axis) / length2
        offset = float(np.linalg.norm(centre - a - t * axis))
        if not limits.disc_t_min <= t <= 1.0 - limits.disc_t_min:
            return [
                f"disc: {level_name(label)} centroid is not between {level_name(above)} and "
                f"{level_name(below)} (at {t:.2f} of the way from the upper to the lower "
                "centroid)"
            ]
        if offset > limits.disc_offset_max_mm:
            return [
                f"disc: {level_name(label)} centroid is {offset:.1f} mm off the line from "
                f"{level_name(above)} to {level_name(below)} (> "
                f"{limits.disc_offset_max_mm:g} mm)"
            ]
        return []
    if above in stats and float((stats[above].centroid_mm - centre) @ SUPERIOR) <= 0.0:
        return [f"disc: {level_name(label)} centroid is not below {level_name(above)} along world S"]
    if below in stats and float((centre - stats[below].centroid_mm) @ SUPERIOR) <= 0.0:
        return [f"disc: {level_name(label)} centroid is not above {level_name(below)} along world S"]
    return []


def _component_problems(record: StructureStats, limits: PlausibilityLimits) -> list[str]:
    if len(record.components) < 2:
        return []
    largest, first = record.components[0]
    stacked = []
    for size, centre in record.components[1:]:
        if size < limits.similar_fraction * largest:
            break
        offset = centre - first
        distance = float(np.linalg.norm(offset))
        if distance < limits.stack_min_mm:
            continue
        angle = np.degrees(np.arccos(min(1.0, abs(float(offset @ SUPERIOR)) / distance)))
        if angle <= limits.stack_angle_deg:
            stacked.append((size, distance))
    if not stacked:
        return []
    return [
        f"components: {level_name(record.label)} has {len(stacked) + 1} large separate "
        f"parts of similar size stacked along world S (voxels {largest}, "
        f"{', '.join(str(s) for s, _ in stacked)}; up to {max(d for _, d in stacked):.1f} mm "
        "apart): several vertebrae in one label (a binary mask, or merged levels)?"
    ]


def plausibility_problem(problems: list[str], limit: int = 3) -> str:
    """One line summarising ``problems`` (the first ``limit`` in full, then a count)."""
    text = "; ".join(problems[:limit])
    if len(problems) > limit:
        text += f"; and {len(problems) - limit} more"
    return f"implausible labels: {text}"
