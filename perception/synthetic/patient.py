"""Skin markers of a breathing (and optionally swaying) patient seen by a calibrated stereo camera.

:class:`SimulatedMarkers` renders the stereo frames the simulator, the demo, the tests and the
benchmarks track; :func:`simulated_pairs` streams them as :class:`perception.cameras.StereoPair`
items, paced like a camera, for :func:`perception.tracking.run_stereo`.

Frames: camera = left camera (OpenCV: x right, y down, z forward), mm.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from perception.cameras import Frame, StereoPair
from perception.stereo import StereoCalibration
from perception.synthetic.markers import PrintedMarkerRenderer, facing_frames
from perception.tracking import rigid


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


class SimulatedMarkers:
    """Skin markers of a breathing patient seen by a stereo camera.

    The plan -> base transform of the simulated patient and the camera -> base
    extrinsic come from [perception.tracking]; breathing translates the
    markers along ``breathing_axis`` by ``A sin(2 pi t / T)``.  Each marker is
    drawn as an anti-aliased disc at its projection (with the distortion of
    the camera model) displaced by Gaussian pixel noise, or, with
    ``tracking.fiducial = "aruco"``, as a printed ArUco marker of its ID
    (:mod:`perception.synthetic.markers`) facing the camera, with grey-level image noise.

    ``sway_deg`` adds a slow roll of the patient about the base x axis through
    the markers' centroid (``sway_deg * sin(2 pi t / sway_period_s)``): the
    phantom moves as well as breathes.
    """

    def __init__(
        self,
        calib: StereoCalibration,
        tracking,
        seed: int = 0,
        sway_deg: float = 0.0,
        sway_period_s: float = 11.0,
        noise_grey: float = 2.0,
    ):
        self.calib = calib
        self.settings = tracking
        self.plan = np.asarray(tracking.markers_plan_mm, dtype=float)
        self.plan_to_base = rigid(
            tracking.sim_plan_to_base_rotvec_rad, tracking.sim_plan_to_base_translation_mm
        )
        self.camera_to_base = rigid(
            tracking.camera_to_base_rotvec_rad, tracking.camera_to_base_translation_mm
        )
        self.base_to_camera = np.linalg.inv(self.camera_to_base)
        axis = np.asarray(tracking.breathing_axis, float)
        self.axis = axis / max(np.linalg.norm(axis), 1e-12)
        self.rng = np.random.default_rng(seed)
        self.sway_deg, self.sway_period_s, self.noise_grey = float(sway_deg), float(sway_period_s), noise_grey
        self._printed = None
        if getattr(tracking, "fiducial", "disc") == "aruco":
            self.marker_ids = tracking.plan_marker_ids()
            self._printed = [
                PrintedMarkerRenderer(cam, tracking.aruco_dictionary, tracking.marker_size_mm)
                for cam in (calib.left, calib.right)
            ]
            base = _apply(self.plan_to_base, self.plan)
            frames_base = facing_frames(base, self.camera_to_base[:3, 3])
            self.marker_rotation_plan = np.einsum("ji,njk->nik", self.plan_to_base[:3, :3], frames_base)

    def breathing_mm(self, t_s: float) -> np.ndarray:
        """Breathing displacement (3,) mm in the base frame at time ``t_s``."""
        s = self.settings
        return s.breathing_amplitude_mm * math.sin(2 * math.pi * t_s / s.breathing_period_s) * self.axis

    def true_plan_to_base(self, t_s: float) -> np.ndarray:
        m = self.plan_to_base.copy()
        if self.sway_deg:
            from scipy.spatial.transform import Rotation

            ang = math.radians(self.sway_deg) * math.sin(2 * math.pi * t_s / self.sway_period_s)
            sway = np.eye(4)
            sway[:3, :3] = Rotation.from_rotvec([ang, 0.0, 0.0]).as_matrix()
            c = _apply(self.plan_to_base, self.plan).mean(axis=0)
            sway[:3, 3] = c - sway[:3, :3] @ c
            m = sway @ m
        m[:3, 3] += self.breathing_mm(t_s)
        return m

    def markers_camera_mm(self, t_s: float) -> np.ndarray:
        """True marker centres (n, 3) in the left-camera frame, mm."""
        return _apply(self.base_to_camera, _apply(self.true_plan_to_base(t_s), self.plan))

    def project(self, pts_cam: np.ndarray, noise_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Noisy distorted pixel positions (n, 2) in the left and right images."""
        import cv2

        noise = self.settings.pixel_noise_px if noise_px is None else noise_px
        c = self.calib
        out = []
        for cam, rot, t in ((c.left, np.eye(3), np.zeros(3)), (c.right, c.rotation, c.translation_mm)):
            p, _ = cv2.projectPoints(pts_cam, cv2.Rodrigues(rot)[0], t, cam.matrix, cam.distortion)
            p = p.reshape(-1, 2)
            out.append(p + self.rng.normal(0.0, noise, p.shape) if noise > 0 else p)
        return out[0], out[1]

    def render(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Grey (h, w) uint8 left and right frames at time ``t_s``."""
        import cv2

        if self._printed is not None:
            return self._render_printed(t_s)
        pts = self.markers_camera_mm(t_s)
        lp, rp = self.project(pts)
        frames = []
        shift = 4  # cv2 sub-pixel drawing: coordinates in 1/16 px
        for cam, px, z in ((self.calib.left, lp, pts[:, 2]), (self.calib.right, rp, pts[:, 2])):
            w, h = cam.size
            img = np.full((h, w), 20, np.uint8)
            for (u, v), depth in zip(px, z, strict=True):
                r = 0.5 * self.settings.marker_diameter_mm * cam.matrix[0, 0] / depth
                cv2.circle(
                    img,
                    (int(round(u * 16)), int(round(v * 16))),
                    int(round(r * 16)),
                    230,
                    -1,
                    cv2.LINE_AA,
                    shift,
                )
            frames.append(img)
        return frames[0], frames[1]

    def marker_poses_camera(self, t_s: float) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(id, R, t_mm) of every printed marker in the left-camera frame at ``t_s``."""
        to_cam = self.base_to_camera @ self.true_plan_to_base(t_s)
        centres = self.markers_camera_mm(t_s)
        return [
            (mid, to_cam[:3, :3] @ r, c)
            for mid, r, c in zip(self.marker_ids, self.marker_rotation_plan, centres, strict=True)
        ]

    def _render_printed(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        poses = self.marker_poses_camera(t_s)
        c = self.calib
        right = [(mid, c.rotation @ r, c.rotation @ t + c.translation_mm) for mid, r, t in poses]
        return (
            self._printed[0].render(poses, noise_grey=self.noise_grey, rng=self.rng),
            self._printed[1].render(right, noise_grey=self.noise_grey, rng=self.rng),
        )


def simulated_pairs(camera: SimulatedMarkers, rate_hz: float, stop: threading.Event, start_wall_s=None):
    """StereoPair items rendered by the simulated camera at ``rate_hz`` (missed frames are skipped).

    Capture time is the wall clock of the render; the simulated patient's time is the time since start.
    """
    period = 1.0 / rate_hz
    t_start = time.monotonic()
    wall0 = time.time() if start_wall_s is None else start_wall_s
    nxt = t_start
    k = 0
    while not stop.is_set():
        now = time.monotonic()
        if now < nxt and stop.wait(nxt - now):
            break
        nxt += period
        if time.monotonic() > nxt:  # overran: skip the missed frames
            nxt += period * math.floor((time.monotonic() - nxt) / period + 1)
        t_sim = time.monotonic() - t_start
        left, right = camera.render(t_sim)
        t_cap = wall0 + t_sim
        yield StereoPair(Frame("left", k, t_cap, left), Frame("right", k, t_cap, right))
        k += 1
