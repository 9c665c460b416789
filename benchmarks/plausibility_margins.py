"""Margins of the plausibility checks (not a test; prints a table).

For the bundled real samples and 19 varied phantoms, prints the range of every quantity a
check of :mod:`spineflow.io.plausibility` compares with its limit, and each case's findings
(there must be none), so the README's margins can be re-measured:

    .venv/bin/python benchmarks/plausibility_margins.py [--only real|phantoms]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from spineflow.io.labels import (
    CRANIOCAUDAL_ORDER,
    DISC_LABELS,
    VERTEBRA_LABELS,
    disc_neighbours,
    load_label_map,
)
from spineflow.io.plausibility import SUPERIOR, _region_of, _steps, check_plausibility, structure_stats
from spineflow.testing.phantom import make_spine_phantom, spine_levels

REAL = Path(__file__).resolve().parents[1] / "tests" / "data" / "real"


def real_cases():
    yield "tptbox_mri", load_label_map(REAL / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz")
    yield "tptbox_ct", load_label_map(REAL / "tptbox_ct" / "sub-ct_seg-vert_label-22_msk.nii.gz")
    yield (
        "totalseg_ct",
        load_label_map(
            REAL / "totalseg_ct" / "example_ct_totalseg.nii.gz",
            "totalsegmentator",
            REAL / "totalseg_ct" / "example_ct_totalseg_vertebrae_body.nii.gz",
        ),
    )
    yield "verse004", load_label_map(REAL / "verse" / "sub-verse004_seg-vert_msk.nii.gz", "verse")
    yield "verse014", load_label_map(REAL / "verse" / "sub-verse014_seg-vert_msk.nii.gz", "verse")


PHANTOMS = [
    ((20, 21, 22, 23, 24), (1.0, 1.0, 3.3), "PIR", (0, 1, 2)),
    ((20, 21, 22, 23, 24), (1.5, 1.5, 1.5), "RAS", (0, 1, 2)),
    (tuple(range(16, 25)), (1.2, 1.2, 2.0), "LPS", (0, 1, 2)),
    (spine_levels(3, 24), (1.0, 1.0, 1.0), "PIR", (0,)),
    (spine_levels(3, 24), (2.0, 2.0, 2.0), "ASL", (0, 1, 2)),
    (spine_levels(1, 26), (1.5, 1.5, 1.5), "RAS", (0, 1, 2)),
    ((19, 28, 20, 21, 22, 23, 24, 25, 26), (1.0, 1.0, 2.0), "IPL", (0, 1, 2)),
]


def phantom_cases():
    for levels, spacing, orientation, seeds in PHANTOMS:
        for seed in seeds:
            name = f"phantom {levels[0]}-{levels[-1]} {orientation} {spacing[0]:g} mm seed {seed}"
            yield name, make_spine_phantom(levels, spacing, orientation, seed=seed).label_map()


def measure(cases) -> dict[str, tuple[float, float]]:
    ranges: dict[str, tuple[float, float]] = {}

    def update(key, value):
        low, high = ranges.get(key, (np.inf, -np.inf))
        ranges[key] = (min(low, value), max(high, value))

    for name, label_map in cases:
        stats = structure_stats(label_map)
        print(f"{name}: {check_plausibility(label_map, stats=stats) or 'no finding'}")
        vertebrae = sorted((x for x in stats if x in VERTEBRA_LABELS), key=CRANIOCAUDAL_ORDER.index)
        for upper, lower in zip(vertebrae, vertebrae[1:]):
            offset = stats[upper].centroid_mm - stats[lower].centroid_mm
            distance = float(np.linalg.norm(offset))
            update("order: S drop to the next vertebra (mm)", float(offset @ SUPERIOR))
            update(
                "spacing: centroid distance per level step (mm)",
                distance / _steps(upper, lower, set(vertebrae)),
            )
            update(
                "binary: neighbour offset angle from S (deg)",
                float(np.degrees(np.arccos(offset @ SUPERIOR / distance))),
            )
        for disc in (x for x in stats if x in DISC_LABELS):
            above, below = disc_neighbours(disc, set(vertebrae))
            update("volume: disc (ml)", stats[disc].volume_ml)
            if above in stats and below in stats:
                a, b = stats[above].centroid_mm, stats[below].centroid_mm
                t = float((stats[disc].centroid_mm - a) @ (b - a) / ((b - a) @ (b - a)))
                update("disc: t along the vertebra segment", t)
                update(
                    "disc: offset from the segment (mm)",
                    float(np.linalg.norm(stats[disc].centroid_mm - a - t * (b - a))),
                )
        for label in vertebrae:
            record = stats[label]
            update(f"volume: {_region_of(label)} (ml)", record.volume_ml)
            if len(record.components) > 1:
                (size0, centre0), (size1, centre1) = record.components[:2]
                offset = centre1 - centre0
                angle = float(np.degrees(np.arccos(abs(offset @ SUPERIOR) / np.linalg.norm(offset))))
                print(
                    f"  vertebra-{label}: 2nd component {size1 / size0:.2f} x the largest, "
                    f"{np.linalg.norm(offset):.1f} mm away, {angle:.1f} deg from S"
                )
    return ranges


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("real", "phantoms"))
    arguments = parser.parse_args()
    for kind, cases in (("real", real_cases), ("phantoms", phantom_cases)):
        if arguments.only not in (None, kind):
            continue
        print(f"== {kind}")
        for key, (low, high) in sorted(measure(cases()).items()):
            print(f"{key:52s} {low:9.3f} {high:9.3f}")


if __name__ == "__main__":
    main()
