"""Stereo camera calibration from checkerboard pairs (the paper's binocular camera, Figures 8 and 9).

Checkerboard corners are found with OpenCV and refined to sub-pixel; each
camera is calibrated alone (``calibrateCamera``), then the pair
(``stereoCalibrate``, intrinsics fixed) and rectified (``stereoRectify``).
The per-image reprojection error of both cameras is kept for the paper's
Figure 9 bar chart.  A calibration is saved as JSON and checked on load.

Units: pixels for image quantities, mm for the board and the baseline.  The
OpenCV convention holds: ``X_right = R @ X_left + T``.

Synthetic board views of a known rig, to compare a recovered calibration with the truth, are in
:mod:`perception.synthetic.board`.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

CALIBRATION_VERSION = 1


class CalibrationError(ValueError):
    """Calibration input or file that cannot be used (too few pairs, corrupt file, bad RMS)."""


@dataclass(frozen=True)
class Board:
    """A checkerboard: ``columns`` x ``rows`` inner corners, squares of ``square_mm``."""

    columns: int = 9
    rows: int = 6
    square_mm: float = 25.0

    @property
    def pattern(self) -> tuple[int, int]:
        return (self.columns, self.rows)

    def object_points(self) -> np.ndarray:
        """(columns*rows, 3) float32 inner-corner positions on the board plane (z = 0), mm, row-major."""
        j, i = np.mgrid[0 : self.rows, 0 : self.columns]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_mm
        return pts.astype(np.float32)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera: ``matrix`` (3, 3) px, ``distortion`` (5,) OpenCV k1 k2 p1 p2 k3, size (w, h) px."""

    matrix: np.ndarray
    distortion: np.ndarray
    size: tuple[int, int]


@dataclass
class StereoCalibration:
    """A calibrated stereo rig.

    Attributes
    ----------
    left, right : CameraModel
    rotation : (3, 3)   left -> right
    translation_mm : (3,)  left -> right (X_r = R X_l + T); |T| is the baseline
    rms_px : float      stereo reprojection RMS over all pairs
    left_errors_px, right_errors_px : (n,) per-image RMS reprojection error
    rectification : dict of R1, R2, P1, P2, Q (OpenCV stereoRectify)
    """

    left: CameraModel
    right: CameraModel
    rotation: np.ndarray
    translation_mm: np.ndarray
    rms_px: float
    left_errors_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    right_errors_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rectification: dict[str, np.ndarray] = field(default_factory=dict)
    left_rms_px: float = float("nan")  # single-camera calibration RMS (calibrateCamera)
    right_rms_px: float = float("nan")
    warnings: list = field(default_factory=list)  # sentences for the user (too few pairs ...); not saved

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.translation_mm))

    def projection_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Unrectified 3 x 4 projection matrices (left frame, mm) for undistorted pixel coordinates."""
        p1 = self.left.matrix @ np.hstack([np.eye(3), np.zeros((3, 1))])
        p2 = self.right.matrix @ np.hstack([self.rotation, self.translation_mm.reshape(3, 1)])
        return p1, p2

    def to_json(self) -> dict:
        def cam(c: CameraModel) -> dict:
            dist = c.distortion.ravel().tolist()
            return {"matrix": c.matrix.tolist(), "distortion": dist, "size": list(c.size)}

        return {
            "version": CALIBRATION_VERSION,
            "left": cam(self.left),
            "right": cam(self.right),
            "rotation": self.rotation.tolist(),
            "translation_mm": self.translation_mm.ravel().tolist(),
            "rms_px": self.rms_px,
            "left_rms_px": self.left_rms_px,
            "right_rms_px": self.right_rms_px,
            "left_errors_px": np.asarray(self.left_errors_px).tolist(),
            "right_errors_px": np.asarray(self.right_errors_px).tolist(),
            "rectification": {k: np.asarray(v).tolist() for k, v in self.rectification.items()},
        }


def save_calibration(calib: StereoCalibration, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(calib.to_json(), indent=1) + "\n")
    return path


def _array(d: dict, key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        a = np.asarray(d[key], dtype=float)
    except KeyError:
        raise CalibrationError(f"{where}: missing {key!r}") from None
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: {key!r} is not numeric") from None
    if a.shape != shape:
        raise CalibrationError(f"{where}: {key!r} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise CalibrationError(f"{where}: {key!r} holds NaN or infinite values")
    return a


def load_calibration(path: str | Path) -> StereoCalibration:
    """Read a calibration written by :func:`save_calibration`; any malformed field is a CalibrationError."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such calibration file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not a JSON calibration ({exc})") from None
    if not isinstance(d, dict) or d.get("version") != CALIBRATION_VERSION:
        raise CalibrationError(f"{path}: not a version-{CALIBRATION_VERSION} stereo calibration")

    def cam(name: str) -> CameraModel:
        c = d.get(name)
        if not isinstance(c, dict):
            raise CalibrationError(f"{path}: missing camera {name!r}")
        m = _array(c, "matrix", (3, 3), f"{path} {name}")
        dist = _array(c, "distortion", (5,), f"{path} {name}")
        size = _array(c, "size", (2,), f"{path} {name}")
        if m[0, 0] <= 0 or m[1, 1] <= 0 or (size <= 0).any():
            raise CalibrationError(f"{path} {name}: focal lengths and image size must be positive")
        return CameraModel(m, dist, (int(size[0]), int(size[1])))

    rot = _array(d, "rotation", (3, 3), str(path))
    if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
        raise CalibrationError(f"{path}: rotation is not a proper rotation matrix")
    rect = {}
    for k, shape in (("R1", (3, 3)), ("R2", (3, 3)), ("P1", (3, 4)), ("P2", (3, 4)), ("Q", (4, 4))):
        if k in d.get("rectification", {}):
            rect[k] = _array(d["rectification"], k, shape, f"{path} rectification")
    return StereoCalibration(
        left=cam("left"),
        right=cam("right"),
        rotation=rot,
        translation_mm=_array(d, "translation_mm", (3,), str(path)),
        rms_px=float(d.get("rms_px", float("nan"))),
        left_errors_px=np.asarray(d.get("left_errors_px", []), dtype=float),
        right_errors_px=np.asarray(d.get("right_errors_px", []), dtype=float),
        rectification=rect,
        left_rms_px=float(d.get("left_rms_px", float("nan"))),
        right_rms_px=float(d.get("right_rms_px", float("nan"))),
    )


def detect_corners(image: np.ndarray, board: Board, subpixel_window_px: int = 5) -> np.ndarray | None:
    """Inner corners (n, 1, 2) float32 px of ``board`` in a grey or BGR image, or None if not found."""
    import cv2

    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise ValueError(f"images must be 8-bit, got {image.dtype}")
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(image, board.pattern, flags=flags)
    if not found:
        return None
    w = int(subpixel_window_px)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    return cv2.cornerSubPix(image, corners, (w, w), (-1, -1), crit)


def _view_errors(obj, img_pts, rvecs, tvecs, cam: CameraModel) -> np.ndarray:
    import cv2

    errs = []
    for o, p, r, t in zip(obj, img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, cam.matrix, cam.distortion)
        errs.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2, axis=1)))))
    return np.asarray(errs)


# Below this many views a planar-target calibration is not determined with any redundancy: each
# view's homography gives 2 constraints on the intrinsics (Zhang 2000, section 3.1); fx, fy, cx, cy
# (zero skew) need 2 views exactly, and a third is the least that over-determines them so that the
# reprojection RMS means something.  Between this floor and min_pairs the calibration is made, with a warning.
MIN_PAIRS_FLOOR = 3


def pair_count_warning(n_pairs: int, min_pairs: int) -> str | None:
    """The sentence for a pair count below ``min_pairs``; a CalibrationError below the hard floor."""
    if n_pairs < MIN_PAIRS_FLOOR:
        raise CalibrationError(
            f"{n_pairs} usable pairs; at least {MIN_PAIRS_FLOOR} are needed to calibrate at all "
            f"(each view constrains the intrinsics twice; 3 views over-determine them)"
        )
    if n_pairs < min_pairs:
        return (
            f"{n_pairs} usable pairs, fewer than min_pairs = {min_pairs}: calibrated anyway; check the RMS "
            f"and the error chart, and add views covering the image corners and depth range"
        )
    return None


def calibrate_stereo(
    left_corners: list[np.ndarray],
    right_corners: list[np.ndarray],
    board: Board,
    image_size: tuple[int, int],
    min_pairs: int = 20,
    max_rms_px: float = 1.0,
    object_points: list[np.ndarray] | None = None,
) -> StereoCalibration:
    """Calibrate a stereo rig from corner detections of the same board poses in both cameras.

    Fewer than ``min_pairs`` pairs is a warning (``calib.warnings``), fewer than
    :data:`MIN_PAIRS_FLOOR` a refusal.

    Parameters
    ----------
    left_corners, right_corners : lists of (n, 1, 2) float32 px, one per pair, same order
    image_size : (width, height) px
    object_points : per pair (n, 3) float32 board points (mm) of those corners; default: every
        inner corner of ``board`` (a ChArUco view passes the corners it saw)
    """
    import cv2

    if len(left_corners) != len(right_corners):
        raise CalibrationError(f"{len(left_corners)} left views but {len(right_corners)} right views")
    warning = pair_count_warning(len(left_corners), min_pairs)
    if warning:
        log.warning("%s", warning)
    if object_points is None:
        obj = [board.object_points()] * len(left_corners)
    else:
        if len(object_points) != len(left_corners):
            raise CalibrationError(f"{len(object_points)} object point sets for {len(left_corners)} pairs")
        obj = [np.asarray(o, np.float32).reshape(-1, 3) for o in object_points]
    # k3 stays 0: with ~20 views of a flat board it only fits noise
    flags = cv2.CALIB_FIX_K3
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-9)
    rms_l, k1, d1, rv1, tv1 = cv2.calibrateCamera(
        obj, left_corners, image_size, None, None, flags=flags, criteria=crit
    )
    rms_r, k2, d2, rv2, tv2 = cv2.calibrateCamera(
        obj, right_corners, image_size, None, None, flags=flags, criteria=crit
    )
    left = CameraModel(k1, d1.ravel()[:5], tuple(image_size))
    right = CameraModel(k2, d2.ravel()[:5], tuple(image_size))
    rms, _, _, _, _, rot, trans, _e, _f = cv2.stereoCalibrate(
        obj,
        left_corners,
        right_corners,
        k1,
        d1,
        k2,
        d2,
        image_size,
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=crit,
    )
    r1, r2, p1, p2, q, _roi1, _roi2 = cv2.stereoRectify(k1, d1, k2, d2, image_size, rot, trans, alpha=0)
    calib = StereoCalibration(
        left=left,
        right=right,
        rotation=rot,
        translation_mm=trans.ravel(),
        rms_px=float(rms),
        left_errors_px=_view_errors(obj, left_corners, rv1, tv1, left),
        right_errors_px=_view_errors(obj, right_corners, rv2, tv2, right),
        rectification={"R1": r1, "R2": r2, "P1": p1, "P2": p2, "Q": q},
        left_rms_px=float(rms_l),
        right_rms_px=float(rms_r),
        warnings=[warning] if warning else [],
    )
    log.info(
        "stereo RMS %.3f px (left %.3f, right %.3f), baseline %.2f mm", rms, rms_l, rms_r, calib.baseline_mm
    )
    if not np.isfinite(rms) or rms > max_rms_px:
        raise CalibrationError(f"stereo reprojection RMS {rms:.3f} px exceeds the allowed {max_rms_px} px")
    return calib


def rectify_maps(
    calib: StereoCalibration,
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """cv2.remap maps ((map1x, map1y), (map2x, map2y)) that rectify left and right images."""
    import cv2

    if not calib.rectification:
        raise CalibrationError("calibration has no rectification")
    r = calib.rectification
    m1 = cv2.initUndistortRectifyMap(
        calib.left.matrix, calib.left.distortion, r["R1"], r["P1"], calib.left.size, cv2.CV_32FC1
    )
    m2 = cv2.initUndistortRectifyMap(
        calib.right.matrix, calib.right.distortion, r["R2"], r["P2"], calib.right.size, cv2.CV_32FC1
    )
    return m1, m2


def error_histogram_png(calib: StereoCalibration, path: str | Path) -> Path:
    """Bar chart of the mean reprojection error per image pair, both cameras (the paper's Figure 9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    n = len(calib.left_errors_px)
    x = np.arange(1, n + 1)
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.bar(x - 0.2, calib.left_errors_px, 0.4, label="camera 1 (left)", color="#3b6fb6")
    ax.bar(x + 0.2, calib.right_errors_px, 0.4, label="camera 2 (right)", color="#e0a030")
    mean = (
        float(np.mean(np.concatenate([calib.left_errors_px, calib.right_errors_px]))) if n else float("nan")
    )
    ax.axhline(mean, ls="--", color="k", lw=1, label=f"overall mean {mean:.3f} px")
    ax.set_xlabel("image pair")
    ax.set_ylabel("mean error (pixels)")
    ax.set_title(f"Calibration error per image pair (stereo RMS {calib.rms_px:.3f} px)")
    ax.set_xticks(x)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
