"""Resource requests: header-based sizes agree with nibabel, bad input never raises, the
mesh request follows the structures' bounding boxes and stays within 2 x the measured peak."""

from __future__ import annotations

import subprocess
import sys

import nibabel as nib
import numpy as np

from conftest import MRI, TOTALSEG, VERSE004, VERSE014
from spineflow import resources


def test_nifti_size_matches_nibabel(tmp_path):
    plain = tmp_path / "plain.nii"
    nib.save(nib.Nifti1Image(np.zeros((7, 5, 3, 2), np.int16), np.eye(4)), str(plain))
    nifti2 = tmp_path / "two.nii.gz"
    nib.save(nib.Nifti2Image(np.zeros((4, 6, 9), np.float64), np.eye(4)), str(nifti2))
    for path in (MRI, TOTALSEG, VERSE004, VERSE014, plain, nifti2):
        header = nib.load(str(path)).header
        expected = (int(np.prod(header.get_data_shape()[:3])), header.get_data_dtype().itemsize)
        assert resources.nifti_size(path) == expected, path


def test_requests_grow_with_input_and_survive_bad_input(tmp_path):
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"not an image")
    assert resources.nifti_size(bad) is None and resources.nifti_size(tmp_path / "no") is None
    assert resources.mesh_mem_mb([bad, tmp_path / "missing.nii"]) == resources.MIN_MEM_MB
    assert resources.mesh_mem_mb([]) == resources.MIN_MEM_MB
    big = tmp_path / "big.nii"
    nib.save(nib.Nifti1Image(np.zeros((300, 300, 300), np.uint8), np.eye(4)), str(big))
    # 27 M voxels of SPINEPS uint8 input, no structure: 72 MB + 27e6 * 6 B = 226.5 MB,
    # +25 % = 283 -> 288 MB
    assert resources.mesh_mem_mb([big], "spineps") == 288
    assert resources.mesh_mem_mb([big], "verse") < resources.mesh_mem_mb([big], "spineps")
    assert resources.mesh_runtime_min([big]) == 5 + 6
    folder = tmp_path / "raw"
    folder.mkdir()
    (folder / "vertebra-20.ply").write_bytes(b"\0" * 40 * 2**20)
    assert resources.folder_mb([folder]) == 40.0
    assert resources.smooth_mem_mb([folder]) == 1728  # (330 + 26 * 40) * 1.25 = 1712.5
    assert resources.smooth_mem_mb([tmp_path / "not-yet"]) == 416  # the 330 MB base + 25 %
    assert resources.qc_mem_mb([folder]) == 864  # (360 + 8 * 40) * 1.25 = 850
    assert resources.fe_mem_mb([folder]) == 1664  # (435 + 22 * 40) * 1.25 = 1643.75
    assert resources.fe_runtime_min([folder]) == 50
    assert resources.smooth_runtime_min([folder]) == 50 and resources.qc_runtime_min([folder]) == 30


def test_structure_boxes_stream_equals_find_objects(tmp_path):
    from scipy import ndimage

    for path, scheme in ((VERSE004, "verse"), (MRI, "spineps")):
        shape, boxes = resources.structure_boxes(path, scheme, slab_voxels=5000)  # many slabs
        data = np.rint(np.asarray(nib.load(str(path)).dataobj)).astype(np.int64)
        expected = {
            index + 1: ([s.start for s in region], [s.stop for s in region])
            for index, region in enumerate(ndimage.find_objects(data))
            if region
        }
        assert shape == data.shape
        assert {k: (v[0].tolist(), v[1].tolist()) for k, v in boxes.items()} == expected


# the mesh stage in a fresh process; /usr/bin/time reports its peak RSS (the child's own
# ru_maxrss would start at the RSS of the process it was forked from: pytest's)
PEAK = """
import sys
import spineflow.pipeline as P
m = P.mesh_subject("s", sys.argv[1], sys.argv[2], sys.argv[3])
assert m["status"] == "ok", m
"""


def test_mesh_request_follows_boxes_within_2x_of_the_peak(tmp_path):
    image = nib.load(str(MRI))
    data = np.asarray(image.dataobj).astype(np.uint8)
    volume = np.zeros((400, 400, 300), np.uint8)  # 48 M voxels, the sample in one corner
    volume[: data.shape[0], : data.shape[1], : data.shape[2]] = data
    sparse = tmp_path / "sparse.nii.gz"
    nib.save(nib.Nifti1Image(volume, image.affine), str(sparse))
    del volume
    # the boxes are the sample's own: the request grows by the whole-volume arrays (and the
    # endplate crop, clipped by the small volume's border, by a few voxels)
    assert resources.structure_boxes(sparse)[1].keys() == resources.structure_boxes(MRI)[1].keys()
    extra_mb = (400 * 400 * 300 - data.size) * 6 / 2**20
    assert abs(resources.mesh_memory_mb([sparse]) - resources.mesh_memory_mb([MRI]) - extra_mb) < 1.0
    for path in (MRI, sparse):
        result = subprocess.run(
            [
                "/usr/bin/time",
                "-f",
                "peak %M",
                sys.executable,
                "-c",
                PEAK,
                str(path),
                str(tmp_path / "out" / path.name / "raw"),
                "spineps",
            ],
            capture_output=True,
            text=True,
            check=True,
        )
        peak = int(result.stderr.split("peak ")[-1].split()[0]) / 1024  # kB -> MB
        request = resources.mesh_mem_mb([path], "spineps")
        assert peak <= request <= 2 * peak, (path.name, peak, request)
