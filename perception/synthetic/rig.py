"""The truth of a simulated stereo rig: two slightly different cameras, built from [perception.stereo].

OpenCV convention, as :class:`perception.stereo.StereoCalibration`: ``X_right = R @ X_left + T``, mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.stereo import CameraModel


@dataclass(frozen=True)
class SyntheticRig:
    """Truth of a simulated stereo rig."""

    left: CameraModel
    right: CameraModel
    rotation: np.ndarray
    translation_mm: np.ndarray


def synthetic_rig(stereo) -> SyntheticRig:
    """A rig from [perception.stereo]: slightly different cameras, right one ``baseline_mm`` along +x."""
    import cv2

    w, h, f = stereo.image_width_px, stereo.image_height_px, stereo.focal_px
    k1 = np.array([[f, 0, w / 2 - 3.5], [0, f * 1.001, h / 2 + 2.0], [0, 0, 1]])
    k2 = np.array([[f * 0.995, 0, w / 2 + 4.0], [0, f * 0.996, h / 2 - 1.5], [0, 0, 1]])
    d1 = np.array([stereo.radial_k1, 0.0, 0.0, 0.0, 0.0])
    d2 = np.array([stereo.radial_k1 * 0.9, 0.0, 0.0, 0.0, 0.0])
    rot, _ = cv2.Rodrigues(np.array([0.002, -0.02, 0.001]))  # slight toe-in
    trans = np.array([-stereo.baseline_mm, 0.3, -0.5])
    return SyntheticRig(CameraModel(k1, d1, (w, h)), CameraModel(k2, d2, (w, h)), rot, trans)


def ideal_pixel_maps(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y), float32 (h, w): where each pixel of the distorted image looks in the ideal
    (undistorted) one, for ``cv2.remap`` of a rendered ideal image into the camera's."""
    import cv2

    w, h = camera.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(
        pts,
        camera.matrix,
        camera.distortion,
        R=None,
        P=camera.matrix,
        criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-6),
    )
    return und[:, 0, 0].reshape(h, w).astype(np.float32), und[:, 0, 1].reshape(h, w).astype(np.float32)
