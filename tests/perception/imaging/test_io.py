"""Volume IO: geometry survives NIfTI, NRRD and DICOM series; bad files give clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from perception.imaging.io import ImageError, Volume, read_volume, write_volume

GEOM_ATOL = 1e-4  # mm / direction cosines: float32 headers
INDEX_TO_MM_ATOL = 1e-9  # mm: the same float64 arithmetic, another order


def _volume() -> Volume:
    rng = np.random.default_rng(0)
    arr = rng.integers(0, 1000, size=(6, 10, 12)).astype(np.int16)
    direction = Rotation.from_euler("xyz", [5, -10, 20], degrees=True).as_matrix()
    return Volume(arr, (0.8, 0.9, 1.5), (-100.0, 20.5, 33.0), direction)


@pytest.mark.parametrize("suffix", [".nii.gz", ".nrrd", ".mha"])
def test_round_trip_keeps_voxels_and_geometry(tmp_path, suffix):
    vol = _volume()
    back = read_volume(write_volume(vol, tmp_path / f"v{suffix}"))
    np.testing.assert_array_equal(back.array, vol.array)
    np.testing.assert_allclose(back.spacing_mm, vol.spacing_mm, atol=GEOM_ATOL)
    np.testing.assert_allclose(back.origin_mm, vol.origin_mm, atol=GEOM_ATOL)
    np.testing.assert_allclose(back.direction, vol.direction, atol=GEOM_ATOL)


def test_dicom_series_directory_is_read_with_its_geometry(tmp_path):
    spacing, origin = (0.7, 0.7, 2.0), (-50.0, -40.0, 10.0)
    arr = (np.arange(5 * 8 * 9).reshape(5, 8, 9) % 500).astype(np.int16)
    uid = "1.2.826.0.1.3680043.2.1125.1.99"
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()  # else every slice gets its own series UID
    for k in range(arr.shape[0]):
        img = sitk.GetImageFromArray(arr[k])
        img.SetSpacing(spacing[:2])
        pos = (origin[0], origin[1], origin[2] + k * spacing[2])
        for tag, value in {
            "0008|0060": "MR",
            "0020|000d": uid + ".1",
            "0020|000e": uid + ".2",
            "0020|0013": str(k + 1),
            "0020|0032": "\\".join(f"{v:.4f}" for v in pos),
            "0020|0037": "1\\0\\0\\0\\1\\0",
            "0018|0050": f"{spacing[2]}",
            "0008|0018": f"{uid}.3.{k + 1}",
        }.items():
            img.SetMetaData(tag, value)
        writer.SetFileName(str(tmp_path / f"slice{k:03d}.dcm"))
        writer.Execute(img)
    vol = read_volume(tmp_path)
    np.testing.assert_array_equal(vol.array, arr)
    np.testing.assert_allclose(vol.spacing_mm, spacing, atol=GEOM_ATOL)
    np.testing.assert_allclose(vol.origin_mm, origin, atol=GEOM_ATOL)


def test_index_to_physical_uses_spacing_origin_and_direction():
    vol = _volume()
    p = vol.index_to_physical(np.array([[2.0, 3.0, 4.0]]))[0]
    expected = np.asarray(vol.origin_mm) + vol.direction @ (np.array([2.0, 3.0, 4.0]) * vol.spacing_mm)
    np.testing.assert_allclose(p, expected, atol=INDEX_TO_MM_ATOL)


def test_corrupt_missing_and_unsupported_files_are_refused(tmp_path):
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"not a nifti file at all")
    with pytest.raises(ImageError, match="cannot read"):
        read_volume(bad)
    with pytest.raises(ImageError, match="no such file"):
        read_volume(tmp_path / "absent.nrrd")
    other = tmp_path / "notes.txt"
    other.write_text("x")
    with pytest.raises(ImageError, match="unsupported format"):
        read_volume(other)
    with pytest.raises(ImageError, match="no DICOM series"):
        read_volume(_empty_dir(tmp_path))


def _empty_dir(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_nan_volume_and_bad_geometry_are_refused(tmp_path):
    arr = np.zeros((4, 5, 6), np.float32)
    arr[1, 2, 3] = np.nan
    path = write_volume(Volume(arr, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), np.eye(3)), tmp_path / "nan.mha")
    with pytest.raises(ImageError, match="NaN"):
        read_volume(path)
    with pytest.raises(ImageError, match="3-D"):
        Volume(np.zeros((4, 5)), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), np.eye(3))
    with pytest.raises(ImageError, match="orthonormal"):
        Volume(np.zeros((2, 2, 2)), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), np.ones((3, 3)))
    with pytest.raises(ImageError, match="spacing"):
        Volume(np.zeros((2, 2, 2)), (1.0, 0.0, 1.0), (0.0, 0.0, 0.0), np.eye(3))
