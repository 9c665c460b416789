"""Segmentation sources: TotalSpineSeg (current and earlier release), TotalSegmentator MR,
binary masks; and the issue's two silent failures now failing loudly."""

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage

from spineflow.io.labels import (
    LEVEL_NAMES,
    TOTALSEGMENTATOR_VERTEBRAE_MR,
    TOTALSPINESEG,
    TOTALSPINESEG_LEGACY,
    SubjectInputError,
    load_label_map,
    parse_level,
)
from spineflow.testing.phantom import make_spine_phantom, spine_levels
from spineflow.pipeline import mesh_subject
from spineflow.config import default_config
from spineflow.io.samples import read_sample_sheet


def save(path: Path, labels: np.ndarray, affine: np.ndarray) -> Path:
    nib.save(nib.Nifti1Image(labels.astype(np.int16), affine), str(path))
    return path


def relabel(labels: np.ndarray, table: dict[int, int]) -> np.ndarray:
    """``labels`` in canonical numbering -> a source scheme's numbering (inverse of table)."""
    inverse = {canonical: source for source, canonical in table.items()}
    out = np.zeros_like(labels)
    for canonical in np.unique(labels[labels > 0]):
        out[labels == canonical] = inverse[int(canonical)]
    return out


def name_of(label: int) -> str:
    if label < 100:
        return LEVEL_NAMES[label]
    return {
        102: "C2-C3",
        106: "C6-C7",
        107: "C7-T1",
        108: "T1-T2",
        118: "T11-T12",
        119: "T12-L1",
        120: "L1-L2",
        123: "L4-L5",
        124: "L5-S",
    }[label]


@pytest.mark.parametrize(
    "source, canonical",
    [
        (11, 1),
        (17, 7),
        (21, 8),
        (32, 19),
        (41, 20),
        (45, 24),
        (50, 26),
        (63, 102),
        (67, 106),
        (71, 107),
        (72, 108),
        (82, 118),
        (91, 119),
        (92, 120),
        (95, 123),
        (100, 124),
    ],
)
def test_totalspineseg_table(source, canonical):
    assert TOTALSPINESEG[source] == canonical


@pytest.mark.parametrize(
    "source, canonical",
    [
        (18, 24),
        (22, 20),
        (23, 19),
        (34, 8),
        (35, 7),
        (41, 1),
        (92, 26),
        (202, 124),
        (207, 119),
        (208, 118),
        (219, 107),
        (220, 106),
        (224, 102),
    ],
)
def test_totalspineseg_legacy_table(source, canonical):
    assert TOTALSPINESEG_LEGACY[source] == canonical


def test_tables_are_one_to_one_and_complete():
    for table, count in (
        (TOTALSPINESEG, 25 + 23),
        (TOTALSPINESEG_LEGACY, 25 + 23),
        (TOTALSEGMENTATOR_VERTEBRAE_MR, 25),
    ):
        assert len(table) == count and len(set(table.values())) == count
    assert TOTALSEGMENTATOR_VERTEBRAE_MR[1] == 26 and TOTALSEGMENTATOR_VERTEBRAE_MR[2] == 24
    assert TOTALSEGMENTATOR_VERTEBRAE_MR[7] == 19 and TOTALSEGMENTATOR_VERTEBRAE_MR[25] == 1
    # every disc sits below the vertebra its canonical label names (100 + X below X)
    assert set(TOTALSPINESEG.values()) == set(range(1, 25)) | {26} | set(range(102, 125))


@pytest.mark.parametrize(
    "levels, spacing, orientation",
    [
        (spine_levels(5, 9), (1.5, 1.5, 1.5), "LPI"),  # C5-T2: cervicothoracic discs
        (spine_levels(18, 26), (2.0, 2.0, 2.0), "RAS"),  # T11-S1: thoracolumbar, L5-S
    ],
)
def test_totalspineseg_phantom_meshes_byte_identical_to_spineps_twin(tmp_path, levels, spacing, orientation):
    phantom = make_spine_phantom(levels, spacing, orientation, seed=3)
    spineps = save(tmp_path / "spineps.nii.gz", phantom.labels, phantom.affine)
    reference = mesh_subject("twin", spineps, tmp_path / "spineps")
    assert reference["status"] == "ok", reference.get("error")
    names = sorted(p.name for p in (tmp_path / "spineps").glob("*.ply"))
    assert len(names) == 2 * len(levels) - 1
    for scheme, table in (("totalspineseg", TOTALSPINESEG), ("totalspineseg_legacy", TOTALSPINESEG_LEGACY)):
        source = relabel(phantom.labels, table)
        source[(phantom.labels == 0) & (np.arange(phantom.labels.shape[0]) < 3)[:, None, None]] = (
            1 if scheme == "totalspineseg" else 200
        )  # spinal cord class: ignored
        path = save(tmp_path / f"{scheme}.nii.gz", source, phantom.affine)
        manifest = mesh_subject("twin", path, tmp_path / scheme, scheme=scheme)
        assert manifest["status"] == "ok", manifest.get("error")
        assert sorted(p.name for p in (tmp_path / scheme).glob("*.ply")) == names
        for name in names:
            assert (tmp_path / scheme / name).read_bytes() == (tmp_path / "spineps" / name).read_bytes()


def test_totalspineseg_rejects_labels_outside_its_table(tmp_path):
    phantom = make_spine_phantom((20, 21), (2.0, 2.0, 2.0), "RAS", seed=0)
    source = relabel(phantom.labels, TOTALSPINESEG)
    source[0, 0, 0] = 60  # not a TotalSpineSeg class
    path = save(tmp_path / "t.nii.gz", source, phantom.affine)
    with pytest.raises(
        SubjectInputError,
        match=r"subject s: .*t\.nii\.gz: labels \[60\] are "
        r"outside the totalspineseg scheme",
    ):
        load_label_map(path, "totalspineseg", subject="s")


def test_vertebrae_mr_with_total_mr_discs_equals_the_phantom(tmp_path):
    phantom = make_spine_phantom(spine_levels(19, 26), (2.0, 2.0, 2.0), "PIR", seed=2)
    vertebrae = relabel(np.where(phantom.labels < 100, phantom.labels, 0), TOTALSEGMENTATOR_VERTEBRAE_MR)
    total_mr = np.where(phantom.labels >= 100, 20, np.where(phantom.labels > 0, 19, 0))
    path = save(tmp_path / "vertebrae_mr.nii.gz", vertebrae, phantom.affine)
    discs = save(tmp_path / "total_mr.nii.gz", total_mr, phantom.affine)
    label_map = load_label_map(path, "totalsegmentator_vertebrae_mr", discs)
    assert np.array_equal(label_map.labels, phantom.labels)
    assert load_label_map(path, "totalsegmentator_vertebrae_mr").labels.max() == 26


def test_total_mr_merged_labels_clear_error(tmp_path):
    phantom = make_spine_phantom((20, 21, 22), (2.0, 2.0, 2.0), "RAS", seed=0)
    total_mr = np.where(phantom.labels >= 100, 20, np.where(phantom.labels > 0, 19, 0))
    path = save(tmp_path / "total_mr.nii.gz", total_mr, phantom.affine)
    with pytest.raises(SubjectInputError) as error:
        load_label_map(path, "totalsegmentator_total_mr", subject="mr-1")
    message = str(error.value)
    assert message.startswith("subject mr-1: ") and "\n" not in message
    assert "all vertebrae as one class (19 'vertebrae')" in message
    assert "all discs as one (20 'intervertebral_discs')" in message
    # the advice works: class 19 through scheme binary gives the levels
    label_map = load_label_map(path, "binary", first_level="L1", foreground_label=19)
    assert np.array_equal(label_map.labels, np.where(phantom.labels < 100, phantom.labels, 0))


@pytest.mark.parametrize("spacing, orientation", [((1.5, 1.5, 1.5), "RAS"), ((1.0, 2.0, 1.2), "ILA")])
def test_binary_mask_gives_the_named_levels(tmp_path, spacing, orientation):
    phantom = make_spine_phantom(spine_levels(18, 24), spacing, orientation, seed=1)
    vertebrae = np.where(phantom.labels < 100, phantom.labels, 0)
    binary = (vertebrae > 0).astype(np.int16)
    far = ~ndimage.binary_dilation(phantom.labels > 0, iterations=2)
    binary[np.unravel_index(np.flatnonzero(far)[::5000], binary.shape)] = 1  # isolated specks
    path = save(tmp_path / "binary.nii.gz", binary, phantom.affine)
    label_map = load_label_map(path, "binary", first_level="T11")
    kept = binary.astype(bool) & (vertebrae > 0)
    assert np.array_equal(label_map.labels[kept], vertebrae[kept])
    assert np.count_nonzero(label_map.labels[~kept]) == 0  # noise specks dropped
    assert sorted(np.unique(label_map.labels[label_map.labels > 0])) == list(range(18, 25))
    assert "named T11-L5 from first_level" in label_map.notes[0]
    manifest = mesh_subject("bin", path, tmp_path / "raw", scheme="binary", first_level=18)
    assert manifest["status"] == "ok", manifest.get("error")
    assert sorted(p.stem for p in (tmp_path / "raw").glob("*.ply")) == [
        f"vertebra-{x}" for x in range(18, 25)
    ]


def test_binary_needs_first_level_and_one_foreground(tmp_path):
    phantom = make_spine_phantom((20, 21), (2.0, 2.0, 2.0), "RAS", seed=0)
    two = np.where(phantom.labels >= 100, 3, np.where(phantom.labels > 0, 7, 0))
    path = save(tmp_path / "b.nii.gz", two, phantom.affine)
    with pytest.raises(SubjectInputError, match="needs the level of its most cranial component"):
        load_label_map(path, "binary", subject="b")
    with pytest.raises(
        SubjectInputError,
        match=r"needs one foreground label, the image has "
        r"\[3, 7\]: name it with the sample sheet's label",
    ):
        load_label_map(path, "binary", first_level="L1")
    with pytest.raises(SubjectInputError, match=r"first_level: 'X9' is not a vertebra level"):
        load_label_map(path, "binary", first_level="X9", foreground_label=7)
    label_map = load_label_map(path, "binary", first_level="L1", foreground_label=7)
    assert np.array_equal(label_map.labels, np.where(phantom.labels < 100, phantom.labels, 0))
    with pytest.raises(SubjectInputError, match="run past the coccyx"):
        load_label_map(path, "binary", first_level="Co", foreground_label=7)


def test_sample_sheet_binary_columns(tmp_path):
    (tmp_path / "s.tsv").write_text(
        "subject\tsegmentation\tscheme\tfirst_level\tlabel\n"
        "a\ta.nii.gz\tbinary\tT11\t\n"
        "b\tb.nii.gz\tbinary\t\t\n"
        "c\tc.nii.gz\tbinary\tQ2\t\n"
        "d\td.nii.gz\tspineps\tL1\t\n"
        "e\te.nii.gz\tbinary\t20\t19\n"
        "f\tf.nii.gz\ttotalspineseg\t\t\n"
    )
    samples, rejected = read_sample_sheet(tmp_path / "s.tsv")
    got = {s.subject: (s.scheme, s.first_level, s.label) for s in samples}
    assert got == {"a": ("binary", 18, None), "e": ("binary", 20, 19), "f": ("totalspineseg", None, None)}
    reasons = {r.subject: r.reason for r in rejected}
    assert reasons["b"].startswith("scheme 'binary' needs a first_level")
    assert reasons["c"].startswith("first_level: 'Q2' is not a vertebra level")
    assert reasons["d"] == "first_level and label are only used with scheme 'binary', not 'spineps'"


def test_parse_level():
    assert [parse_level(x) for x in ("C1", "t11", " L5 ", "S1", "T13", "L6", "Co", "18")] == [
        1,
        18,
        24,
        26,
        28,
        25,
        27,
        18,
    ]
    with pytest.raises(ValueError):
        parse_level("29")


def _organ(shape, affine, centre_mm, radii_mm):
    """Ellipsoid mask (world mm) on the grid."""
    index = np.indices(shape).reshape(3, -1).T
    world = index @ affine[:3, :3].T + affine[:3, 3]
    return (((world - centre_mm) / radii_mm) ** 2).sum(axis=1).reshape(shape) <= 1.0


def test_issue_total_mr_map_given_the_ct_scheme_fails(tmp_path):
    """A total_mr-like map (19 vertebrae, 20 discs merged, organs) read with the CT ``total``
    table names organs as vertebrae (49 iliopsoas_right -> C2, 48 iliopsoas_left -> C3,
    25 portal vein -> S1): the subject now fails instead of meshing them."""
    phantom = make_spine_phantom(spine_levels(18, 24), (2.0, 2.0, 2.0), "RAS", seed=0, margin_mm=90)
    labels, affine = phantom.labels, phantom.affine
    total_mr = np.where(labels >= 100, 20, np.where(labels > 0, 19, 0)).astype(np.int16)
    spine = np.argwhere(labels > 0) @ affine[:3, :3].T + affine[:3, 3]
    centre = spine.mean(axis=0)
    for klass, offset, radii in (
        (49, (60, 0, -40), (25, 25, 60)),
        (48, (-60, 0, -40), (25, 25, 60)),
        (25, (0, 60, 60), (8, 8, 30)),
    ):
        mask = _organ(labels.shape, affine, centre + offset, radii) & (total_mr == 0)
        total_mr[mask] = klass
    path = save(tmp_path / "total_mr.nii.gz", total_mr, affine)
    manifest = mesh_subject("mr-total", path, tmp_path / "raw", scheme="totalsegmentator")
    assert manifest["status"] == "failed"
    error = manifest["error"]
    assert error.startswith(f"subject mr-total: {path}: implausible labels: ") and "\n" not in error
    assert "vertebra-2 (C2)" in error and "vertebra-3 (C3)" in error
    assert not list((tmp_path / "raw").glob("*.ply"))
    on_disk = json.loads((tmp_path / "raw" / "manifest.json").read_text())
    assert on_disk["status"] == "failed" and len(on_disk["plausibility"]) >= 2
    # warn: the same subject meshes, with every finding as a note
    warned = mesh_subject(
        "mr-total",
        path,
        tmp_path / "warned",
        scheme="totalsegmentator",
        config={**default_config(), "plausibility": "warn"},
    )
    assert warned["status"] == "ok"
    assert [n for n in warned["notes"] if n.startswith("plausibility warning: ")] == [
        f"plausibility warning: {p}" for p in on_disk["plausibility"]
    ]


def test_issue_binary_body_mask_given_verse_fails(tmp_path):
    """Seven vertebrae T11-L5 as label 1 read as VerSe would be one C1 with seven shells."""
    phantom = make_spine_phantom(spine_levels(18, 24), (1.5, 1.5, 1.5), "PIR", seed=2)
    binary = ((phantom.labels > 0) & (phantom.labels < 100)).astype(np.int16)
    path = save(tmp_path / "bodies.nii.gz", binary, phantom.affine)
    manifest = mesh_subject("bodies", path, tmp_path / "raw", scheme="verse")
    assert manifest["status"] == "failed"
    assert (
        "components: vertebra-1 (C1) has 7 large separate parts of similar size stacked "
        "along world S" in manifest["error"]
    )
    assert "volume: vertebra-1 (C1)" in manifest["error"]
    assert not list((tmp_path / "raw").glob("*.ply"))


def test_binary_joins_body_and_arch_cut_by_the_field_of_view(tmp_path):
    """TPTBox MRI vertebra 5 is cut by the field of view into two pieces side by side
    (anterior-posterior); as a binary mask with vertebra 7 they are two levels, not three."""
    from conftest import MRI

    image = nib.load(str(MRI))
    data = np.asarray(image.dataobj)
    assert ndimage.label(data == 5, structure=np.ones((3, 3, 3)))[1] == 2
    path = save(tmp_path / "two.nii.gz", np.isin(data, (5, 7)).astype(np.int16), image.affine)
    label_map = load_label_map(path, "binary", first_level="L3")
    assert np.array_equal(label_map.labels, np.select([data == 5, data == 7], [22, 23], 0))
    assert any("joined its level" in note for note in label_map.notes)
