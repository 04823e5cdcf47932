"""Read and write medical volumes (DICOM series, NIfTI, NRRD) with their geometry.

SimpleITK keeps spacing, origin and direction, so meshes built from the
voxel grid land in the plan (patient, LPS) frame.  Arrays are indexed
``[z, y, x]`` (slice, row, column), as SimpleITK returns them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")


class ImageError(ValueError):
    """A volume that cannot be read or written (missing, corrupt, unsupported)."""


@dataclass(frozen=True)
class Volume:
    """A scalar volume on a grid placed in the patient frame.

    Attributes
    ----------
    array : (nz, ny, nx) ndarray
        Voxel values, slice-major as SimpleITK gives them.
    spacing_mm : (3,) tuple
        Voxel size along x, y, z (columns, rows, slices), mm.
    origin_mm : (3,) tuple
        Physical position of voxel (0, 0, 0), mm.
    direction : (3, 3) ndarray
        Columns are the physical directions of the x, y, z index axes.
    """

    array: np.ndarray
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float]
    direction: np.ndarray

    def __post_init__(self) -> None:
        if self.array.ndim != 3:
            raise ImageError(f"a volume must be 3-D, got an array of shape {self.array.shape}")
        d = np.asarray(self.direction, dtype=float)
        if d.shape != (3, 3) or not np.allclose(d @ d.T, np.eye(3), atol=1e-4):
            raise ImageError(f"direction must be an orthonormal 3 x 3 matrix, got {d.tolist()}")
        if len(self.spacing_mm) != 3 or not all(np.isfinite(s) and s > 0 for s in self.spacing_mm):
            raise ImageError(f"spacing must be 3 positive finite values in mm, got {self.spacing_mm}")

    def with_array(self, array: np.ndarray) -> "Volume":
        """The same grid with other voxel values (shape must match)."""
        if array.shape != self.array.shape:
            raise ImageError(f"array shape {array.shape} does not match the grid {self.array.shape}")
        return Volume(array, self.spacing_mm, self.origin_mm, self.direction)

    @property
    def voxel_ml(self) -> float:
        """Volume of one voxel in millilitres."""
        return float(np.prod(self.spacing_mm)) / 1000.0

    def index_to_physical(self, ijk_xyz: np.ndarray) -> np.ndarray:
        """Continuous indices (n, 3) in x, y, z order -> physical points (n, 3), mm."""
        ijk = np.asarray(ijk_xyz, dtype=float)
        return np.asarray(self.origin_mm) + (ijk * np.asarray(self.spacing_mm)) @ np.asarray(self.direction).T


def _to_sitk(volume: Volume):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(np.ascontiguousarray(volume.array))
    img.SetSpacing(tuple(float(s) for s in volume.spacing_mm))
    img.SetOrigin(tuple(float(o) for o in volume.origin_mm))
    img.SetDirection(tuple(float(v) for v in np.asarray(volume.direction).ravel()))
    return img


def _from_sitk(img) -> Volume:
    import SimpleITK as sitk

    if img.GetDimension() != 3:
        raise ImageError(f"expected a 3-D image, got {img.GetDimension()}-D")
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise ImageError(
            f"expected a scalar image, got {img.GetNumberOfComponentsPerPixel()} components per voxel"
        )
    arr = sitk.GetArrayFromImage(img)
    return Volume(
        arr, tuple(img.GetSpacing()), tuple(img.GetOrigin()), np.asarray(img.GetDirection()).reshape(3, 3)
    )


def read_volume(path: str | Path) -> Volume:
    """Read a NIfTI/NRRD/MetaImage file or a directory holding one DICOM series.

    Raises
    ------
    ImageError
        The path does not exist, is not a supported format, is corrupt, or a
        directory without (exactly one readable) DICOM series.
    """
    import SimpleITK as sitk

    path = Path(path)
    if not path.exists():
        raise ImageError(f"{path}: no such file or directory")
    try:
        if path.is_dir():
            reader = sitk.ImageSeriesReader()
            series = reader.GetGDCMSeriesIDs(str(path))
            if not series:
                raise ImageError(f"{path}: directory holds no DICOM series")
            if len(series) > 1:
                log.warning("%s holds %d DICOM series; reading the first (%s)", path, len(series), series[0])
            files = reader.GetGDCMSeriesFileNames(str(path), series[0])
            reader.SetFileNames(files)
            img = reader.Execute()
        else:
            name = path.name.lower()
            if not (name.endswith(SUFFIXES) or name.endswith(".dcm")):
                raise ImageError(
                    f"{path}: unsupported format (use {', '.join(SUFFIXES)}, .dcm or a DICOM directory)"
                )
            img = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
        raise ImageError(f"{path}: cannot read the volume ({first})") from None
    vol = _from_sitk(img)
    if np.issubdtype(vol.array.dtype, np.floating) and not np.isfinite(vol.array).all():
        raise ImageError(f"{path}: volume holds NaN or infinite voxel values")
    return vol


def write_volume(volume: Volume, path: str | Path) -> Path:
    """Write ``volume`` (NIfTI, NRRD or MetaImage by suffix), keeping its geometry."""
    import SimpleITK as sitk

    path = Path(path)
    if not path.name.lower().endswith(SUFFIXES):
        raise ImageError(f"{path}: unsupported output format (use {', '.join(SUFFIXES)})")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        sitk.WriteImage(_to_sitk(volume), str(path), useCompression=True)
    except RuntimeError as exc:
        raise ImageError(f"{path}: cannot write the volume ({str(exc).strip().splitlines()[-1]})") from None
    return path
