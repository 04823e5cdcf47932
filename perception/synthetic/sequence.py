"""Recorded stereo sequences of a breathing, swaying phantom with printed ArUco markers, truth known.

Written in the format of :class:`perception.cameras.StereoRecorder` (``left/``,
``right/``, ``timestamps.csv`` each, ``calibration.json``) plus ``truth.json``:
per pair the recorded time, the true plan -> base transform and the true
marker centres in the left-camera frame.  Tests and ``rtctl bench tracking``
play them back through the same path as a real rig.

Faults can be injected: ``out_of_sync`` pairs whose right image is exposed
``skew_ms`` later (and stamped so), and a ``gap`` during which the right
camera delivers nothing (a lost camera).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.cameras import TIMESTAMPS_FILE
from perception.stereo import StereoCalibration, save_calibration
from perception.synthetic.patient import SimulatedMarkers


@dataclass
class SequenceSpec:
    fps: float = 30.0
    seconds: float = 4.0
    seed: int = 0
    sway_deg: float = 1.5  # slow roll of the phantom on top of breathing
    noise_grey: float = 2.0
    start_time_s: float = 1000.0  # recorded clock of the first pair (any origin; playback re-bases it)
    out_of_sync: list = field(default_factory=list)  # pair indices whose right frame is late
    skew_ms: float = 20.0
    gap: tuple | None = None  # (first, last+1) pair indices with no right frame
    # ".png" is lossless but noisy frames compress slowly (~0.2 s per 1.2 MP image on a loaded machine);
    # ".jpg" at quality 95 writes in ~10 ms, as an MJPEG camera delivers; ".pgm" is raw grey (no
    # decoding at playback, 1.2 MB per 1280 x 960 frame)
    image_suffix: str = ".png"
    jpeg_quality: int = 95


def write_sequence(folder, calib: StereoCalibration, tracking, spec: SequenceSpec) -> dict:
    """Render and save the sequence; returns the truth dictionary also written to ``truth.json``."""
    import cv2

    folder = Path(folder)
    for cam in ("left", "right"):
        (folder / cam).mkdir(parents=True, exist_ok=False)
    save_calibration(calib, folder / "calibration.json")
    phantom = SimulatedMarkers(
        calib, tracking, seed=spec.seed, sway_deg=spec.sway_deg, noise_grey=spec.noise_grey
    )
    n = int(round(spec.seconds * spec.fps))
    if spec.out_of_sync and not 0 < spec.skew_ms < 1000.0 / spec.fps:
        raise ValueError(
            f"skew_ms must be within one frame period ({1000.0 / spec.fps:.1f} ms), got {spec.skew_ms}"
        )
    if spec.image_suffix == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    elif spec.image_suffix == ".jpg":
        params = [cv2.IMWRITE_JPEG_QUALITY, int(spec.jpeg_quality)]
    elif spec.image_suffix == ".pgm":
        params = []  # raw 8-bit grey, as a machine-vision camera (V4L2 GREY / Y8) delivers it: no decoding
    else:
        raise ValueError(f"image_suffix must be .png, .jpg or .pgm, got {spec.image_suffix!r}")
    writers, files = {}, {}
    for cam in ("left", "right"):
        files[cam] = (folder / cam / TIMESTAMPS_FILE).open("w", newline="")
        writers[cam] = csv.writer(files[cam])
        writers[cam].writerow(["file", "capture_time_s", "index"])
    truth = {
        "fps": spec.fps,
        "start_time_s": spec.start_time_s,
        "out_of_sync": list(spec.out_of_sync),
        "gap": list(spec.gap) if spec.gap else None,
        "plan_to_base_rest": phantom.plan_to_base.tolist(),
        "camera_to_base": phantom.camera_to_base.tolist(),
        "marker_ids": list(phantom.marker_ids),
        "pairs": [],
    }
    try:
        for k in range(n):
            t = k / spec.fps
            left, right = phantom.render(t)
            t_right = t
            if k in spec.out_of_sync:
                t_right = t + spec.skew_ms / 1000.0
                _l, right = phantom.render(t_right)
            name = f"{k:06d}{spec.image_suffix}"
            cv2.imwrite(str(folder / "left" / name), left, params)
            writers["left"].writerow([name, f"{spec.start_time_s + t:.6f}", k])
            if not (spec.gap and spec.gap[0] <= k < spec.gap[1]):
                cv2.imwrite(str(folder / "right" / name), right, params)
                writers["right"].writerow([name, f"{spec.start_time_s + t_right:.6f}", k])
            truth["pairs"].append(
                {
                    "index": k,
                    "time_s": spec.start_time_s + t,
                    "plan_to_base": phantom.true_plan_to_base(t).tolist(),
                    "markers_camera_mm": phantom.markers_camera_mm(t).tolist(),
                }
            )
    finally:
        for fh in files.values():
            fh.close()
    (folder / "truth.json").write_text(json.dumps(truth) + "\n")
    return truth


def load_truth(folder) -> dict:
    return json.loads((Path(folder) / "truth.json").read_text())


def truth_at(truth: dict, recorded_time_s: float) -> np.ndarray:
    """True plan -> base (4, 4) at a recorded time, linear between pairs (breathing is smooth at 30 Hz)."""
    times = np.array([p["time_s"] for p in truth["pairs"]])
    k = int(np.clip(np.searchsorted(times, recorded_time_s) - 1, 0, len(times) - 2))
    a = (recorded_time_s - times[k]) / (times[k + 1] - times[k])
    a = float(np.clip(a, 0.0, 1.0))
    m0, m1 = np.asarray(truth["pairs"][k]["plan_to_base"]), np.asarray(truth["pairs"][k + 1]["plan_to_base"])
    out = m0.copy()
    out[:3, 3] = (1 - a) * m0[:3, 3] + a * m1[:3, 3]  # rotation: the nearer pair's (sway is slow)
    if a > 0.5:
        out[:3, :3] = m1[:3, :3]
    return out
