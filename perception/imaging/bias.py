"""Bias-field correction (N4, SimpleITK) before the automatic thresholds.

Receive-coil sensitivity multiplies a T2 image by a smooth gain field, so one
tissue spans a range of intensities and the histogram's peaks smear into each
other.  N4 estimates that field as a B-spline on a shrunken copy of the image
(the field is smooth: ~32 voxels along the longest side resolve it) and
divides it out at full resolution.
"""

from __future__ import annotations

import numpy as np

from perception.imaging.io import Volume

SHRUNK_VOXELS = 32  # along the image's longest side, for the field estimate
N4_ITERATIONS = (20, 20)  # per fitting level
N4_CONVERGENCE = 1e-4


def n4_correct(volume: Volume) -> tuple[Volume, np.ndarray]:
    """The volume divided by its N4 gain field; returns it and the field (nz, ny, nx, mean ~1)."""
    import SimpleITK as sitk

    from perception.imaging.io import _to_sitk

    img = _to_sitk(volume.with_array(np.asarray(volume.array, np.float32)))
    mask = sitk.OtsuThreshold(img, 0, 1, 200)
    size_mm = np.asarray(img.GetSize()) * np.asarray(img.GetSpacing())
    step_mm = float(size_mm.max()) / SHRUNK_VOXELS
    factors = [int(max(1, round(step_mm / s))) for s in img.GetSpacing()]
    n4 = sitk.N4BiasFieldCorrectionImageFilter()
    n4.SetMaximumNumberOfIterations(list(N4_ITERATIONS))
    n4.SetConvergenceThreshold(N4_CONVERGENCE)
    n4.Execute(sitk.Shrink(img, factors), sitk.Shrink(mask, factors))
    field = sitk.GetArrayFromImage(sitk.Exp(n4.GetLogBiasFieldAsImage(img))).astype(np.float32)
    inside = sitk.GetArrayFromImage(mask) > 0
    field /= float(np.mean(field[inside])) if inside.any() else 1.0  # keep the image's intensity scale
    return volume.with_array((np.asarray(volume.array, np.float32) / field).astype(np.float32)), field
