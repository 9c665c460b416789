"""Plausibility checks: every check fires on its synthetic violation, names what contradicts
what, and stays silent on every bundled real sample and on varied phantoms."""

from pathlib import Path

import numpy as np
import pytest

from spineflow.io.labels import LabelMap, load_label_map
from spineflow.testing.phantom import make_spine_phantom, spine_levels
from spineflow.io.plausibility import check_plausibility, plausibility_problem, structure_stats

REAL = Path(__file__).parent / "data" / "real"
REAL_SAMPLES = {
    "tptbox_mri": (REAL / "tptbox_mri" / "sub-mri_seg-vert_label-6_msk.nii.gz", "spineps", None),
    "tptbox_ct": (REAL / "tptbox_ct" / "sub-ct_seg-vert_label-22_msk.nii.gz", "spineps", None),
    "totalseg_ct": (
        REAL / "totalseg_ct" / "example_ct_totalseg.nii.gz",
        "totalsegmentator",
        REAL / "totalseg_ct" / "example_ct_totalseg_vertebrae_body.nii.gz",
    ),
    "verse004": (REAL / "verse" / "sub-verse004_seg-vert_msk.nii.gz", "verse", None),
    "verse014": (REAL / "verse" / "sub-verse014_seg-vert_msk.nii.gz", "verse", None),
}


def kinds(problems: list[str]) -> set[str]:
    return {problem.split(":", 1)[0] for problem in problems}


@pytest.fixture(scope="module")
def lumbar():
    """L1-L5 phantom, 1.5 mm RAS: (labels int16 (I, J, K), affine)."""
    phantom = make_spine_phantom((20, 21, 22, 23, 24), (1.5, 1.5, 1.5), "RAS", seed=4)
    return phantom.labels, phantom.affine


def checked(labels, affine):
    return check_plausibility(LabelMap(labels.copy(), affine, "spineps"))


@pytest.mark.parametrize("name", sorted(REAL_SAMPLES))
def test_bundled_real_samples_are_plausible(name):
    path, scheme, discs = REAL_SAMPLES[name]
    assert check_plausibility(load_label_map(path, scheme, discs)) == []


@pytest.mark.parametrize(
    "levels, spacing, orientation, seed",
    [
        ((20, 21, 22, 23, 24), (1.0, 1.0, 3.3), "PIR", 0),
        ((20, 21, 22, 23, 24), (1.0, 1.0, 3.3), "PIR", 7),
        (tuple(range(16, 25)), (1.2, 1.2, 2.0), "LPS", 3),
        (spine_levels(3, 24), (2.0, 2.0, 2.0), "ASL", 1),
        (spine_levels(3, 24), (1.0, 1.0, 1.0), "PIR", 2),
        (spine_levels(1, 26), (1.5, 1.5, 1.5), "IPL", 5),
        ((19, 28, 20, 21, 22, 23, 24, 25, 26), (1.0, 1.0, 2.0), "RSA", 6),
    ],
)
def test_phantoms_are_plausible(levels, spacing, orientation, seed):
    phantom = make_spine_phantom(levels, spacing, orientation, seed=seed)
    assert check_plausibility(phantom.label_map()) == []


def test_order_swapped_levels(lumbar):
    labels, affine = lumbar
    swapped = labels.copy()
    swapped[labels == 22], swapped[labels == 23] = 23, 22
    problems = checked(swapped, affine)
    order = [p for p in problems if p.startswith("order:")]
    assert len(order) == 1
    assert order[0].startswith("order: vertebra-23 (L4) centroid (S ")
    assert "is not below vertebra-22 (L3) centroid (S " in order[0]
    s_l4, s_l3 = (float(x.split(" mm)")[0]) for x in order[0].split("(S ")[1:])
    assert s_l4 >= s_l3


def test_spacing_too_far_for_one_level(lumbar):
    labels, affine = lumbar
    gap = np.where(np.isin(labels, (20, 24)), labels, 0)
    gap[gap == 24] = 21  # L5 named L2: three levels' distance for one step
    problems = checked(gap, affine)
    assert kinds(problems) == {"spacing"}
    assert "vertebra-20 (L1) and vertebra-21 (L2) centroids are" in problems[0]
    assert "for 1 level step(s) (5-70 mm)" in problems[0]
    distance = float(problems[0].split("centroids are ")[1].split(" mm")[0])
    assert distance > 70.0


def test_disc_not_between_its_vertebrae(lumbar):
    labels, affine = lumbar
    moved = labels.copy()
    moved[labels == 123] = 0
    moved[labels == 121] = 123  # the L2-L3 disc named L4-L5
    problems = checked(moved, affine)
    assert kinds(problems) == {"disc"}
    assert problems[0].startswith(
        "disc: disc-123 (L4-L5) centroid is not between vertebra-23 (L4) and vertebra-24 (L5)"
    )
    t = float(problems[0].split("(at ")[1].split(" of")[0])
    assert t < 0.0


def test_disc_on_the_wrong_side_of_its_only_vertebra(lumbar):
    labels, affine = lumbar
    moved = labels.copy()
    moved[np.isin(labels, (24, 123))] = 0
    moved[labels == 121] = 123
    problems = checked(moved, affine)
    assert problems == ["disc: disc-123 (L4-L5) centroid is not below vertebra-23 (L4) along world S"]


def test_volume_too_large_for_the_level(lumbar):
    labels, affine = lumbar
    merged = np.where(labels > 0, 5, 0).astype(np.int16)  # the whole lumbar spine as C5
    problems = checked(merged, affine)
    assert kinds(problems) == {"volume"}
    assert problems[0].startswith("volume: vertebra-5 (C5) is ")
    assert problems[0].endswith("ml, outside 0.5-120 ml for its level")
    volume = float(problems[0].split(" is ")[1].split(" ml")[0])
    voxel_ml = abs(np.linalg.det(affine[:3, :3])) / 1000
    assert volume == pytest.approx(np.count_nonzero(labels) * voxel_ml, abs=0.05)


def test_volume_too_small_unless_cut_by_the_field_of_view(lumbar):
    labels, affine = lumbar
    stats = structure_stats(LabelMap(labels, affine, "spineps"))
    centre = np.linalg.solve(affine[:3, :3], stats[22].centroid_mm - affine[:3, 3])
    index = np.indices(labels.shape).reshape(3, -1).T
    far = np.linalg.norm((index - centre) * 1.5, axis=1).reshape(labels.shape) > 5.0
    shrunk = labels.copy()
    shrunk[(labels == 22) & far] = 0  # L3 down to a ball of radius 5 mm: about 0.5 ml
    problems = checked(shrunk, affine)
    volume = [p for p in problems if p.startswith("volume:")]
    assert len(volume) == 1 and volume[0].startswith("volume: vertebra-22 (L3) is 0.")
    assert volume[0].endswith("ml, outside 2-220 ml for its level")
    # the same small structure at the edge of the field of view may be a cut vertebra
    stop = int(np.ceil(centre[2])) + 1
    cut = shrunk[:, :, :stop]
    assert not any(p.startswith("volume: vertebra-22") for p in checked(cut, affine))


def test_several_stacked_bodies_in_one_label(lumbar):
    labels, affine = lumbar
    binary = np.where((labels > 0) & (labels < 100), 20, 0).astype(np.int16)
    problems = checked(binary, affine)
    assert kinds(problems) == {"components"}
    assert problems[0].startswith(
        "components: vertebra-20 (L1) has 5 large separate parts of similar size stacked along world S"
    )


def test_body_and_arch_side_by_side_are_not_stacked(lumbar):
    labels, affine = lumbar
    stats = structure_stats(LabelMap(labels, affine, "spineps"))
    centre = np.linalg.solve(affine[:3, :3], stats[22].centroid_mm - affine[:3, 3])
    split = labels.copy()
    # cut L3 at its centroid along A-P (RAS: voxel axis 1 is anterior) into two parts
    j = int(round(centre[1]))
    split[:, j - 1 : j + 2, :][split[:, j - 1 : j + 2, :] == 22] = 0
    record = structure_stats(LabelMap(split, affine, "spineps"))[22]
    assert len(record.components) == 2
    assert record.components[1][0] >= 0.3 * record.components[0][0]
    assert not any(p.startswith("components:") for p in checked(split, affine))


def test_problem_line_is_one_line_with_a_count():
    line = plausibility_problem(["order: a", "spacing: b", "disc: c", "volume: d", "volume: e"])
    assert line == "implausible labels: order: a; spacing: b; disc: c; and 2 more"
    assert "\n" not in line
