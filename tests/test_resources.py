"""Resource requests: header-based sizes agree with nibabel, bad input never raises."""

from __future__ import annotations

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
    # 27 M voxels of SPINEPS uint8 input: 80 MB + 27e6 * 58 B = 1573 MB, +25 % -> 2048 MB
    assert resources.mesh_mem_mb([big], "spineps") == 2048
    assert resources.mesh_mem_mb([big], "verse") < resources.mesh_mem_mb([big], "spineps")
    assert resources.mesh_runtime_min([big]) == 5 + 6
    folder = tmp_path / "raw"
    folder.mkdir()
    (folder / "vertebra-20.ply").write_bytes(b"\0" * 40 * 2**20)
    assert resources.folder_mb([folder]) == 40.0
    assert resources.smooth_mem_mb([folder]) == 1792     # (330 + 26 * 40) * 1.25 = 1712
    assert resources.smooth_mem_mb([tmp_path / "not-yet"]) == resources.MIN_MEM_MB
    assert resources.qc_mem_mb([folder]) == 1024         # (360 + 8 * 40) * 1.25 = 850
    assert resources.smooth_runtime_min([folder]) == 50 and resources.qc_runtime_min([folder]) == 30
