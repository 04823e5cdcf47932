"""Median denoising: per slice (the paper's 2-D filter) or in 3-D.

A median removes salt-and-pepper impulses without blurring edges the way a
mean does, which is why the paper uses it before thresholding.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

MODES = ("slice", "3d")


def median_denoise(array: np.ndarray, size_vox: int = 3, mode: str = "slice") -> np.ndarray:
    """Median-filter a volume.

    Parameters
    ----------
    array : (nz, ny, nx) ndarray
        Voxel values (slice-major).
    size_vox : int
        Odd window width in voxels.
    mode : {"slice", "3d"}
        "slice" filters each slice with a size x size window; "3d" uses a cube.

    Returns
    -------
    (nz, ny, nx) ndarray of the input dtype.
    """
    if array.ndim != 3:
        raise ValueError(f"median_denoise needs a 3-D array, got shape {array.shape}")
    if size_vox < 1 or size_vox % 2 == 0:
        raise ValueError(f"median window must be an odd number of voxels >= 1, got {size_vox}")
    if mode not in MODES:
        raise ValueError(f"median mode must be one of {MODES}, got {mode!r}")
    if size_vox == 1:
        return array.copy()
    if mode == "slice" and size_vox in (3, 5):
        # OpenCV's median is ~50x faster than ndimage's for the small windows it supports on float32;
        # both replicate the border
        import cv2

        src = np.ascontiguousarray(array, dtype=np.float32)
        out = np.empty_like(src)
        for k in range(src.shape[0]):
            out[k] = cv2.medianBlur(src[k], size_vox)
        return out.astype(array.dtype, copy=False)
    size = (1, size_vox, size_vox) if mode == "slice" else (size_vox,) * 3
    return ndimage.median_filter(array, size=size, mode="nearest")
