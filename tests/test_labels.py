import nibabel as nib
import numpy as np
import pytest

from conftest import CT, MRI, TOTALSEG, TOTALSEG_DISCS, VERSE004
from spineflow.io.labels import (
    TOTALSEGMENTATOR_VERTEBRAE,
    SubjectInputError,
    disc_neighbours,
    label_regions,
    load_label_map,
    structure_name,
    vertebra_above,
    vertebra_below,
)


def test_spineps_endplates_join_their_disc():
    raw = np.asanyarray(nib.load(MRI).dataobj)
    label_map = load_label_map(MRI, "spineps")
    assert label_map.structure_labels() == [5, 6, 7, 105, 106]
    # every 205 voxel is now disc 105, every 206 voxel disc 106
    assert np.all(label_map.labels[raw == 205] == 105)
    assert np.all(label_map.labels[raw == 206] == 106)
    # 207 has no disc 107 in the image: it joins the nearest vertebra, which is 7
    assert set(np.unique(label_map.labels[raw == 207])) == {7}
    assert (label_map.labels == 105).sum() == (raw == 105).sum() + (raw == 205).sum()


@pytest.mark.parametrize("policy", ["vertebra", "ignore"])
def test_endplate_policies(policy):
    raw = np.asanyarray(nib.load(MRI).dataobj)
    label_map = load_label_map(MRI, "spineps", endplates=policy)
    values = set(np.unique(label_map.labels[raw >= 200]).tolist())
    assert values <= ({5, 6, 7} if policy == "vertebra" else {0})
    assert (label_map.labels == 105).sum() == (raw == 105).sum()


def test_totalsegmentator_levels_and_discs():
    label_map = load_label_map(TOTALSEG, "totalsegmentator", TOTALSEG_DISCS)
    vertebrae = [l for l in label_map.structure_labels() if l < 100]
    discs = [l for l in label_map.structure_labels() if l > 100]
    assert vertebrae == [18, 19, 20, 21, 22, 23, 24, 26]  # T11..L5, S1
    assert discs == [119, 120, 121, 122, 123, 124]  # T12/L1 .. L5/S1
    # each disc touches the vertebra it is named after
    from scipy import ndimage

    for disc in discs:
        grown = ndimage.binary_dilation(label_map.labels == disc)
        assert np.any(label_map.labels[grown] == disc - 100)


def test_verse_float_labels_accepted():
    label_map = load_label_map(VERSE004, "verse")
    assert label_map.structure_labels() == list(range(16, 25))
    assert label_map.labels.dtype == np.int16


def _write(tmp_path, data, affine=None, name="x.nii.gz"):
    affine = np.eye(4) if affine is None else affine
    path = tmp_path / name
    nib.save(nib.Nifti1Image(data, affine), path)
    return path


def test_bad_inputs_are_named(tmp_path):
    good = np.zeros((8, 8, 8), np.uint8)
    good[2:6, 2:6, 2:6] = 20
    cases = {
        "non_integral": (good.astype(np.float32) + 0.5, "not integral"),
        "empty": (np.zeros((8, 8, 8), np.uint8), "empty mask"),
        "four_d": (np.stack([good, good], axis=-1), "4-D"),
        "outside_scheme": (np.where(good > 0, 77, 0).astype(np.uint8), "outside the spineps"),
    }
    for name, (data, message) in cases.items():
        path = _write(tmp_path, data, name=f"{name}.nii.gz")
        with pytest.raises(SubjectInputError) as error:
            load_label_map(path, subject="s-1")
        assert "s-1" in str(error.value) and path.name in str(error.value)
        assert message in str(error.value)
    text = tmp_path / "text.nii.gz"
    text.write_text("not an image")
    with pytest.raises(SubjectInputError, match="not a readable NIfTI"):
        load_label_map(text, subject="s-2")
    with pytest.raises(SubjectInputError, match="does not exist"):
        load_label_map(tmp_path / "missing.nii.gz", subject="s-3")


def test_anatomical_order():
    # T13 (28) and L6 (25) are transitional: they count only when the subject has them
    assert vertebra_below(19) == 20 and vertebra_above(20) == 19
    assert vertebra_below(19, present={19, 20, 28}) == 28 and vertebra_above(20, {28}) == 28
    assert vertebra_below(24) == 26 and vertebra_below(24, present={24, 25, 26}) == 25
    assert vertebra_below(25, present={25}) == 26 and vertebra_above(26) == 24
    assert vertebra_above(1) is None and vertebra_below(27) is None
    assert disc_neighbours(120) == (20, 21)
    assert disc_neighbours(119) == (19, 20) and disc_neighbours(119, {19, 28}) == (19, 28)
    assert disc_neighbours(124) == (24, 26)
    assert structure_name(120) == "disc-120" and structure_name(7) == "vertebra-7"


def test_nearest_vertebra_on_a_crop_equals_the_full_volume():
    from scipy import ndimage
    from spineflow.io.labels import _assign_to_nearest_vertebra

    labels = np.zeros((80, 24, 24), np.int16)
    labels[5:10], labels[60:66] = 5, 6
    voxels = np.zeros(labels.shape, bool)
    voxels[11:13] = True  # next to vertebra 5
    voxels[34, 4, 4] = True  # far from both: the crop answer is not trusted
    voxels[58, 2, 2] = True
    affine = np.diag([1.0, 0.8, 2.5, 1.0])
    expected = labels.copy()
    vertebra = (labels > 0) & ~voxels
    _, nearest = ndimage.distance_transform_edt(~vertebra, sampling=[1.0, 0.8, 2.5], return_indices=True)
    expected[voxels] = labels[tuple(i[voxels] for i in nearest)]
    _assign_to_nearest_vertebra(labels, voxels, affine, margin_voxels=4)
    assert np.array_equal(labels, expected)
    assert labels[34, 4, 4] == 5 and labels[58, 2, 2] == 6


@pytest.mark.parametrize(
    "path, scheme, discs, endplates",
    [
        (MRI, "spineps", None, "disc"),
        (MRI, "spineps", None, "vertebra"),
        (MRI, "spineps", None, "ignore"),
        (CT, "spineps", None, "disc"),
        (TOTALSEG, "totalsegmentator", TOTALSEG_DISCS, "disc"),
        (VERSE004, "verse", None, "disc"),
    ],
)
def test_regions_kept_from_reading_equal_a_fresh_scan(path, scheme, discs, endplates):
    label_map = load_label_map(path, scheme, discs, endplates)
    fresh = label_regions(label_map.labels)
    kept = label_map.regions()
    assert kept[: len(fresh)] == fresh
    assert all(region is None for region in kept[len(fresh) :])


def test_spineps_endplate_regions_merge_into_their_disc(tmp_path):
    data = np.zeros((20, 20, 30), np.uint8)
    data[5:15, 5:15, 2:8] = 20
    data[5:15, 5:15, 8:10] = 220  # endplate of disc 120
    data[4:16, 6:14, 10:14] = 120
    data[5:15, 5:15, 14:20] = 21
    path = _write(tmp_path, data)
    label_map = load_label_map(path, "spineps")
    assert label_map.structure_labels() == [20, 21, 120]
    assert label_map.regions()[:120] == label_regions(label_map.labels)
    assert label_map.regions()[119] == (slice(4, 16), slice(5, 15), slice(8, 14))


def test_totalsegmentator_classes_map_to_vertebrae():
    raw = np.asanyarray(nib.load(TOTALSEG).dataobj)
    labels = load_label_map(TOTALSEG, "totalsegmentator").labels
    expected = np.zeros(raw.shape, np.int16)
    for class_id, vertebra in TOTALSEGMENTATOR_VERTEBRAE.items():
        expected[raw == class_id] = vertebra
    assert np.array_equal(labels, expected)
