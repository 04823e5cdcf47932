"""Skin-marker tracking with the stereo camera -> live registration on seed/registration/live.

Per stereo pair, with printed markers (``fiducial = "aruco"``, the default for a
new rig): detect the ArUco / AprilTag markers in both images, pair them by
their printed ID, check each against the epipolar geometry, triangulate its
centre (:mod:`perception.fiducials`), name the plan marker by the ID
(``marker_ids``), move the points into the robot base frame (camera -> base
extrinsic from config) and register plan -> base with
:func:`perception.registration.register`.  With bright discs
(``fiducial = "disc"``): intensity-weighted blob centroids, paired by the
epipolar constraint (Hungarian assignment), matched to the plan by distance
signatures or the previous registration.

Frames come from :mod:`perception.cameras` (devices, video files, image
folders, recordings; paired by capture time) or, for the simulator and the
demo, from :class:`SimulatedMarkers`, which renders the markers through the
calibrated cameras on a breathing (and optionally swaying) patient.
``rtctl track`` publishes each registration stamped with the pair's capture time.

Frames: camera = left camera (OpenCV: x right, y down, z forward), mm.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from perception.stereo import StereoCalibration

log = logging.getLogger(__name__)


class TrackingError(ValueError):
    """A frame that gives no usable registration (too few markers found or paired)."""


def rigid(rotvec_rad, translation_mm) -> np.ndarray:
    """4 x 4 homogeneous transform from a rotation vector (rad) and a translation (mm)."""
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.asarray(rotvec_rad, float)).as_matrix()
    m[:3, 3] = np.asarray(translation_mm, float)
    return m


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


# ------------------------------------------------------------------- detection
def detect_markers(image: np.ndarray, min_area_px: int = 12, threshold: int = 60) -> np.ndarray:
    """Centroids (n, 2) px of bright blobs in a grey uint8 image (intensity-weighted: sub-pixel)."""
    import cv2

    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"marker images must be grey uint8 (h, w), got {image.dtype} {image.shape}")
    _, binary = cv2.threshold(image, threshold, 255, cv2.THRESH_BINARY)
    # outer contours find the blobs ~15x faster than connectedComponentsWithStats on a 1.2 MP frame
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if w * h < min_area_px:
            continue
        x0, y0 = max(0, x - 2), max(0, y - 2)
        roi = image[y0 : y + h + 2, x0 : x + w + 2].astype(np.float64)
        roi = np.clip(roi - float(np.median(roi[[0, -1]])), 0.0, None)  # remove the background level
        m = cv2.moments(roi)
        if m["m00"] <= 0:
            continue
        out.append((x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _undistort(calib_cam, pts: np.ndarray) -> np.ndarray:
    import cv2

    if len(pts) == 0:
        return pts.reshape(0, 2)
    return cv2.undistortPoints(
        pts.reshape(-1, 1, 2), calib_cam.matrix, calib_cam.distortion, P=calib_cam.matrix
    ).reshape(-1, 2)


def fundamental_matrix(calib: StereoCalibration) -> np.ndarray:
    """F with x_r^T F x_l = 0 for undistorted pixel coordinates."""
    t = calib.translation_mm
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(calib.right.matrix).T @ tx @ calib.rotation @ np.linalg.inv(calib.left.matrix)


def pair_and_triangulate(
    calib: StereoCalibration, left_px: np.ndarray, right_px: np.ndarray, max_epipolar_error_px: float = 3.0
) -> np.ndarray:
    """Pair left/right detections and triangulate them.

    Parameters
    ----------
    left_px, right_px : (n, 2), (m, 2) distorted pixel centroids

    Returns
    -------
    (k, 3) points in the left-camera frame, mm, for the k pairs within the epipolar tolerance.
    """
    import cv2
    from scipy.optimize import linear_sum_assignment

    if len(left_px) == 0 or len(right_px) == 0:
        return np.zeros((0, 3))
    ul, ur = _undistort(calib.left, left_px), _undistort(calib.right, right_px)
    f = fundamental_matrix(calib)
    hl = np.column_stack([ul, np.ones(len(ul))])
    hr = np.column_stack([ur, np.ones(len(ur))])
    lines = hl @ f.T  # epipolar lines in the right image, (n, 3)
    dist = np.abs(lines @ hr.T) / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)  # (n, m) px
    rows, cols = linear_sum_assignment(dist)
    keep = dist[rows, cols] <= max_epipolar_error_px
    rows, cols = rows[keep], cols[keep]
    if len(rows) == 0:
        return np.zeros((0, 3))
    p1, p2 = calib.projection_matrices()
    x = cv2.triangulatePoints(p1, p2, ul[rows].T, ur[cols].T)
    pts = (x[:3] / x[3]).T
    return pts[pts[:, 2] > 0]  # in front of the camera


def match_to_plan(
    points_base_mm: np.ndarray,
    plan_mm: np.ndarray,
    predicted_base_mm: np.ndarray | None,
    gate_mm: float = 15.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Which tracked point is which planned marker.

    With a prediction (last registration applied to the plan markers): nearest
    assignment within ``gate_mm``.  Without: match the sorted distances from
    each point to the others (rigid-invariant), which needs every marker seen.

    Returns
    -------
    plan_index (k,), point_index (k,)
    """
    from scipy.optimize import linear_sum_assignment

    if predicted_base_mm is not None:
        d = np.linalg.norm(predicted_base_mm[:, None, :] - points_base_mm[None, :, :], axis=2)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] <= gate_mm
        return r[ok], c[ok]
    if len(points_base_mm) != len(plan_mm):
        return np.zeros(0, int), np.zeros(0, int)

    def signature(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        return np.sort(d, axis=1)[:, 1:]

    cost = np.linalg.norm(signature(plan_mm)[:, None] - signature(points_base_mm)[None], axis=2)
    r, c = linear_sum_assignment(cost)
    return r, c


@dataclass(frozen=True)
class LiveSample:
    """One frame's result."""

    time_s: float
    registration: object  # perception.registration.Registration
    points_base_mm: np.ndarray  # (k, 3) matched tracked markers, base frame
    plan_index: np.ndarray  # (k,) which plan marker each is
    process_s: float  # detection -> registration wall time
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # (k,) printed IDs (aruco)
    epipolar_error_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) per marker (aruco)
    points_camera_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (k, 3) left-camera frame
    detect_s: float = 0.0  # detection in both images, wall time


class MarkerTracker:
    """Stereo frames -> plan-to-base registration.

    ``tracking.fiducial`` chooses the markers: "aruco" (printed markers; the
    printed ID names the plan marker, ``tracking.plan_marker_ids()``) or
    "disc" (bright discs, paired by epipolar distance, matched by distance
    signatures).  A frame whose registration FRE exceeds
    ``tracking.max_live_fre_mm`` is a :class:`TrackingError`: it is never published.
    """

    def __init__(
        self,
        calib: StereoCalibration,
        plan_markers_mm,
        camera_to_base: np.ndarray,
        tracking,
        registration_settings=None,
    ):
        self.calib = calib
        self.plan = np.asarray(plan_markers_mm, dtype=float)
        self.camera_to_base = np.asarray(camera_to_base, dtype=float)
        self.settings = tracking
        self.registration_settings = registration_settings
        self._last = None
        self._detector = None
        self._rois: dict = {}  # camera -> (search window px, IDs seen there last frame)
        if getattr(tracking, "fiducial", "disc") == "aruco":
            from perception.fiducials import ArucoMarkerDetector

            self._detector = ArucoMarkerDetector(
                tracking.aruco_dictionary, tracking.corner_refinement_window_px
            )
            ids = tracking.plan_marker_ids()
            if len(ids) != len(self.plan):
                raise ValueError(f"{len(ids)} marker IDs for {len(self.plan)} plan markers")
            self._plan_index_of_id = {int(i): k for k, i in enumerate(ids)}

    def process(self, left: np.ndarray, right: np.ndarray, time_s: float) -> LiveSample:
        """Detect, pair, triangulate, match and register one stereo frame."""
        if self._detector is not None:
            return self._process_printed(left, right, time_s)
        from perception.registration import register

        t0 = time.perf_counter()
        lp, rp = detect_markers(left), detect_markers(right)
        t_det = time.perf_counter() - t0
        pts_cam = pair_and_triangulate(self.calib, lp, rp, self.settings.max_epipolar_error_px)
        pts = _apply(self.camera_to_base, pts_cam)
        predicted = self._last.apply(self.plan) if self._last is not None else None
        pi, ci = match_to_plan(pts, self.plan, predicted)
        if len(pi) < 3:
            self._last = None  # lost: the next frame starts again from the distance signatures
            raise TrackingError(f"only {len(pi)} of {len(self.plan)} markers tracked (3 needed)")
        reg = register(self.plan[pi], pts[ci], settings=self.registration_settings)
        self._check_fre(reg)
        self._last = reg
        return LiveSample(
            time_s, reg, pts[ci], pi, time.perf_counter() - t0, points_camera_mm=pts_cam[ci], detect_s=t_det
        )

    def _check_fre(self, reg) -> None:
        limit = getattr(self.settings, "max_live_fre_mm", math.inf)
        if not math.isfinite(reg.fre_mm) or reg.fre_mm > limit:
            raise TrackingError(f"live registration FRE {reg.fre_mm:.2f} mm above max_live_fre_mm {limit} mm")

    def _detect_tracked(self, image: np.ndarray, camera: str):
        """Detect in the window around last frame's markers; the whole image when one is missing."""
        rois = self._rois
        roi = rois.get(camera)
        det = self._detector.detect(image, roi=roi[0]) if roi is not None else None
        if det is None or len(np.intersect1d(det.ids, roi[1])) < len(roi[1]):
            det = self._detector.detect(image)
        wanted = [i for i in det.ids if int(i) in self._plan_index_of_id]
        if wanted:
            c = det.corners_px[np.isin(det.ids, wanted)].reshape(-1, 2)
            lo, hi = c.min(axis=0), c.max(axis=0)
            # margin: a marker side plus breathing motion between frames (tens of px at 0.5 m)
            side = float(np.linalg.norm(det.corners_px[0, 0] - det.corners_px[0, 1]))
            m = max(2.0 * side, 60.0)
            rois[camera] = ((lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m), np.asarray(wanted))
        else:
            rois.pop(camera, None)
        return det

    def _process_printed(self, left: np.ndarray, right: np.ndarray, time_s: float) -> LiveSample:
        from perception.fiducials import locate_markers
        from perception.registration import register

        t0 = time.perf_counter()
        dl, dr = self._detect_tracked(left, "left"), self._detect_tracked(right, "right")
        t_det = time.perf_counter() - t0
        found = locate_markers(
            self.calib, dl, dr, self.settings.max_epipolar_error_px, wanted_ids=self._plan_index_of_id
        )
        if len(found.ids) < 3:
            why = "; ".join(f"ID {i}: {r}" for i, r in sorted(found.rejected.items()))
            raise TrackingError(
                f"only {len(found.ids)} of {len(self.plan)} markers tracked (3 needed)"
                + (f" ({why})" if why else "")
            )
        pi = np.array([self._plan_index_of_id[int(i)] for i in found.ids])
        pts = _apply(self.camera_to_base, found.centres_mm)
        reg = register(self.plan[pi], pts, settings=self.registration_settings)
        self._check_fre(reg)
        return LiveSample(
            time_s,
            reg,
            pts,
            pi,
            time.perf_counter() - t0,
            marker_ids=found.ids,
            epipolar_error_px=found.epipolar_error_px,
            points_camera_mm=found.centres_mm,
            detect_s=t_det,
        )


# ------------------------------------------------------------------ simulation
class SimulatedMarkers:
    """Skin markers of a breathing patient seen by a stereo camera.

    The plan -> base transform of the simulated patient and the camera -> base
    extrinsic come from [perception.tracking]; breathing translates the
    markers along ``breathing_axis`` by ``A sin(2 pi t / T)``.  Each marker is
    drawn as an anti-aliased disc at its projection (with the distortion of
    the camera model) displaced by Gaussian pixel noise, or, with
    ``tracking.fiducial = "aruco"``, as a printed ArUco marker of its ID
    (:mod:`perception.marker_render`) facing the camera, with grey-level image noise.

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
            from perception.marker_render import PrintedMarkerRenderer, facing_frames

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


# ------------------------------------------------------------------ publisher
def run_live(
    session,
    key: str,
    tracker: MarkerTracker,
    camera: SimulatedMarkers,
    rate_hz: float,
    stop: threading.Event,
    max_frames: int | None = None,
    on_sample=None,
) -> int:
    """Render, track and publish RegistrationLiveMessage at ``rate_hz`` until ``stop`` is set.

    The pacer keeps ``next += period`` and skips frames it missed instead of
    bursting.  Returns the number of messages published.
    """
    from rtctl.messages import RegistrationLiveMessage, encode

    pub = session.declare_publisher(key)
    period = 1.0 / rate_hz
    t_start = time.monotonic()
    nxt = t_start
    sent = 0
    try:
        while not stop.is_set() and (max_frames is None or sent < max_frames):
            now = time.monotonic()
            if now < nxt:
                if stop.wait(nxt - now):
                    break
            nxt += period
            if time.monotonic() > nxt:  # overran: skip the missed frames
                nxt += period * math.floor((time.monotonic() - nxt) / period + 1)
            t_sim = time.monotonic() - t_start
            left, right = camera.render(t_sim)
            try:
                sample = tracker.process(left, right, time.time())
            except Exception as exc:  # a bad frame is skipped and logged, the stream goes on
                log.warning("frame at %.3f s dropped: %s", t_sim, exc)
                continue
            reg = sample.registration
            msg = RegistrationLiveMessage(
                time_s=sample.time_s,
                rotation=reg.rotation.tolist(),
                translation_mm=reg.translation_mm.tolist(),
                fre_mm=reg.fre_mm,
                markers_used=reg.n_used,
            )
            pub.put(encode(msg))
            sent += 1
            if on_sample:
                on_sample(sample, t_sim)
    finally:
        pub.undeclare()
    return sent


def simulated_pairs(camera: SimulatedMarkers, rate_hz: float, stop: threading.Event, start_wall_s=None):
    """StereoPair items rendered by the simulated camera at ``rate_hz`` (missed frames are skipped).

    Capture time is the wall clock of the render; the simulated patient's time is the time since start.
    """
    from perception.cameras import Frame, StereoPair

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


@dataclass
class TrackingStats:
    """What ``run_stereo`` did with the pairs it received."""

    published: int = 0
    rejected: int = 0  # pairs that gave no registration (too few markers, FRE too large, bad image)
    stale: list = field(default_factory=list)  # stale-camera messages
    reasons: dict = field(default_factory=dict)  # first words of the rejection -> count


def run_stereo(
    session,
    key: str,
    tracker: MarkerTracker,
    events,
    stop: threading.Event,
    max_frames: int | None = None,
    on_sample=None,
    on_event=None,
    recorder=None,
) -> TrackingStats:
    """Track every StereoPair of ``events`` and publish RegistrationLiveMessage stamped with its capture time.

    ``events`` is :meth:`perception.cameras.StereoStream.events` or :func:`simulated_pairs`.  A
    :class:`perception.cameras.StaleCamera` item publishes nothing (``on_event`` is told): the
    service's staleness check then sees the live registration stop.  A pair that gives no
    registration is counted and skipped.  ``on_sample(sample, pair)`` runs after each publication.
    """
    from perception.cameras import StaleCamera
    from rtctl.messages import RegistrationLiveMessage, encode

    stats = TrackingStats()
    pub = session.declare_publisher(key)
    try:
        for ev in events:
            if stop.is_set():
                break
            if isinstance(ev, StaleCamera):
                stats.stale.append(ev.message)
                if on_event:
                    on_event(ev)
                continue
            if recorder is not None:
                recorder.write(ev.left, ev.right)
            try:
                sample = tracker.process(ev.left.image, ev.right.image, ev.capture_time_s)
            except Exception as exc:  # a bad pair is skipped and counted, the stream goes on
                stats.rejected += 1
                why = str(exc).split(" (")[0]
                stats.reasons[why] = stats.reasons.get(why, 0) + 1
                log.warning("pair %d dropped: %s", ev.left.index, exc)
                if on_event:
                    on_event(exc)
                continue
            reg = sample.registration
            pub.put(
                encode(
                    RegistrationLiveMessage(
                        time_s=sample.time_s,
                        rotation=reg.rotation.tolist(),
                        translation_mm=reg.translation_mm.tolist(),
                        fre_mm=reg.fre_mm,
                        markers_used=reg.n_used,
                    )
                )
            )
            stats.published += 1
            if on_sample:
                on_sample(sample, ev)
            if max_frames is not None and stats.published >= max_frames:
                break
    finally:
        pub.undeclare()
    return stats


# ------------------------------------------------------------------ `rtctl track`
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = (
        "Stereo marker tracking -> live registration on seed/registration/live.\n\n"
        "  rtctl track --simulated                                   # rendered phantom (default)\n"
        "  rtctl track --left 0 --right 1 --calibration calib.json   # two V4L2 cameras\n"
        "  rtctl track --left l.mp4 --right r.mp4 --calibration calib.json\n"
        "  rtctl track --simulated --record rec/ --frames 300         # save timestamped pairs\n"
        "  rtctl track --replay rec/                                  # play back (rec/calibration.json)\n"
    )
    parser.add_argument(
        "--calibration", metavar="FILE", help="stereo calibration JSON (default: the simulated rig)"
    )
    parser.add_argument("--config", metavar="FILE", help="TOML override of config/default.toml")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="Zenoh connect endpoint (repeatable)"
    )
    parser.add_argument("--frames", type=int, help="stop after this many published frames")
    parser.add_argument(
        "--credentials", metavar="FILE", help="role credentials (default [bus.access] credentials_file)"
    )
    parser.add_argument("--simulated", action="store_true", help="the rendered phantom camera (the default)")
    parser.add_argument(
        "--left", metavar="SRC", help="left camera: device index, /dev/videoN, video file or folder"
    )
    parser.add_argument("--right", metavar="SRC", help="right camera, as --left")
    parser.add_argument("--replay", metavar="DIR", help="play back a folder written by --record")
    parser.add_argument("--record", metavar="DIR", help="save the timestamped pairs (PNG + timestamps.csv)")
    parser.add_argument(
        "--fast", action="store_true", help="play folders and files as fast as tracked, not in real time"
    )


def _status_printer(every_s: float = 2.0):
    """on_sample callback: a line every ``every_s`` with the markers, their epipolar errors and the FRE."""
    last = [-math.inf]

    def show(sample, pair) -> None:
        now = time.monotonic()
        if now - last[0] < every_s:
            return
        last[0] = now
        ids = sample.marker_ids.tolist() if len(sample.marker_ids) else sample.plan_index.tolist()
        epi = (
            f", epipolar max {sample.epipolar_error_px.max():.2f} px" if len(sample.epipolar_error_px) else ""
        )
        sys.stdout.write(
            f"tracking: pair {pair.left.index}: markers {ids}{epi}, FRE {sample.registration.fre_mm:.2f} mm, "
            f"processed in {sample.process_s * 1000:.0f} ms, skew {pair.skew_s * 1000:.1f} ms\n"
        )

    return show


def _calibration(args, cfg):
    from pathlib import Path

    from perception.stereo import load_calibration, synthetic_rig

    path = args.calibration
    if path is None and args.replay and (Path(args.replay) / "calibration.json").is_file():
        path = str(Path(args.replay) / "calibration.json")
    if path:
        return load_calibration(path)
    if args.left or args.right or args.replay:
        raise ValueError("real cameras need --calibration FILE (from `rtctl calibrate`)")
    rig = synthetic_rig(cfg.perception.stereo)
    return StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))


def run(args: argparse.Namespace) -> int:
    import signal

    from perception.cameras import CameraError, StereoRecorder, StereoStream, open_recording, open_source
    from perception.fiducials import FiducialError
    from perception.stereo import CalibrationError, save_calibration
    from rtctl.bus import Keys
    from rtctl.config import ConfigError, load_config
    from safety.access import AccessError, credentials_for, open_session
    from safety.machine import Role

    real = bool(args.left or args.right or args.replay)
    if args.simulated and real:
        sys.stderr.write("rtctl track: --simulated cannot be combined with --left/--right/--replay\n")
        return 2
    if (args.left is None) != (args.right is None):
        sys.stderr.write("rtctl track: give both --left SRC and --right SRC\n")
        return 2
    if args.replay and args.left:
        sys.stderr.write("rtctl track: --replay DIR replaces --left/--right\n")
        return 2
    stop = threading.Event()
    stream = recorder = None
    try:
        cfg = load_config(args.config)
        calib = _calibration(args, cfg)
        tr, cams = cfg.perception.tracking, cfg.perception.cameras
        camera_to_base = rigid(tr.camera_to_base_rotvec_rad, tr.camera_to_base_translation_mm)
        tracker = MarkerTracker(calib, tr.markers_plan_mm, camera_to_base, tr, cfg.perception.registration)
        if real:
            if args.replay:
                left, right = open_recording(args.replay, cams, realtime=not args.fast, stop=stop)
            else:
                from perception.cameras import PlaybackClock

                clock = PlaybackClock(realtime=not args.fast, stop=stop)
                left = open_source(args.left, "left", cams, clock)
                right = open_source(args.right, "right", cams, clock)
            for src in (left, right):
                sys.stdout.write(f"tracking: {src.describe()}\n")
                if getattr(src, "requested", None):
                    sys.stdout.write(f"tracking:   requested {src.requested}\n")
                    for m in src.mismatches():
                        sys.stdout.write(f"warning: {m}\n")
            stream = StereoStream(left, right, cams.pair_tolerance_ms / 1000.0, cams.stale_after_s, stop=stop)
            events = stream.events()
            rate = f"the cameras' rate (pairs within {cams.pair_tolerance_ms:g} ms)"
        else:
            events = simulated_pairs(SimulatedMarkers(calib, tr), tr.camera_rate_hz, stop)
            rate = f"{tr.camera_rate_hz:g} Hz (simulated {tr.fiducial} markers)"
        if args.record:
            recorder = StereoRecorder(args.record)
            save_calibration(calib, f"{args.record}/calibration.json")
    except (ConfigError, CalibrationError, CameraError, FiducialError, ValueError, OSError) as exc:
        sys.stderr.write(f"rtctl track: {exc}\n")
        if stream is not None:
            stream.close()
        return 2
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        # the tracking node publishes seed/registration/live, which the ACL grants the service role only
        creds = credentials_for(cfg, args.credentials)
    except AccessError as exc:
        sys.stderr.write(f"rtctl track: {exc}\n")
        if stream is not None:
            stream.close()
        return 2
    key = Keys(cfg.bus.key_prefix).registration_live

    def on_event(ev):
        from perception.cameras import StaleCamera

        if isinstance(ev, StaleCamera):
            sys.stdout.write(f"tracking: {ev.message}\n")

    try:
        with open_session(
            cfg.bus, Role.SERVICE, creds, enforce=False, listen=args.listen, connect=args.connect
        ) as session:
            sys.stdout.write(f"tracking: publishing {key} at {rate} (Ctrl-C to stop)\n")
            stats = run_stereo(
                session,
                key,
                tracker,
                events,
                stop,
                args.frames,
                on_sample=_status_printer(),
                on_event=on_event,
                recorder=recorder,
            )
    finally:
        stop.set()
        if stream is not None:
            stream.close()
        if recorder is not None:
            recorder.close()
    sys.stdout.write(
        f"tracking: {stats.published} frames published, {stats.rejected} pairs gave no registration\n"
    )
    if stream is not None:
        st = stream.stats
        sys.stdout.write(
            f"tracking: {st.pairs} pairs, {st.dropped_pairs} dropped out of sync "
            f"(unpaired left {st.unpaired_frames['left']}, right {st.unpaired_frames['right']}), "
            f"{st.skipped_pairs} skipped behind, stale events {st.stale_events}\n"
        )
    for why, n in sorted(stats.reasons.items()):
        sys.stdout.write(f"tracking:   {n} x {why}\n")
    if recorder is not None:
        sys.stdout.write(
            f"tracking: {recorder.written} pairs recorded to {args.record} ({recorder.skipped} skipped)\n"
        )
    return 0
