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
folders, recordings; paired by capture time) or from any camera that renders
a pair on request (:class:`RenderedStereo`; the simulator's and the demo's is
:class:`perception.synthetic.patient.SimulatedMarkers`).
``rtctl track`` (:func:`run_stereo`) publishes each registration stamped with the pair's capture time.

Frames: camera = left camera (OpenCV: x right, y down, z forward), mm.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from perception.stereo import StereoCalibration
from rtctl.protocol.messages import LiveMarker, RegistrationLiveMessage, encode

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


def set_opencv_threads(n: int) -> int:
    """cv2.setNumThreads for a tracking process (0: OpenCV's default); returns the previous count.

    Process-wide: called by `rtctl track` and the tracking benchmark, never by the service.  On a
    loaded machine one thread is faster than OpenCV's pool per pair (perception/NOTES.md).
    """
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(-1 if n == 0 else int(n))  # -1 restores OpenCV's default
    return before


class TrackingPriority:
    """SCHED_FIFO ``priority`` for the calling (tracking) thread and this process's Zenoh threads.

    Threads the tracking thread starts afterwards (the camera readers of
    :class:`perception.cameras.StereoStream`) inherit it.  On a loaded machine a
    pair waits behind other processes' work at normal priority; the service's
    loop (80), its Zenoh threads (60) and the simulator (65-70) stay above.
    Best effort: without CAP_SYS_NICE nothing changes.  ``restore()`` puts the
    calling thread back to normal scheduling.
    """

    RESCAN_S = 1.0  # Zenoh starts its tx / rx threads when a link comes up: look for new ones this often

    def __init__(self, priority: int):
        self.priority = int(priority)
        self.applied = False
        self._before = None
        self._promoter = None
        self._next_scan = 0.0

    def apply(self) -> bool:
        import os

        from rtctl.rt_threads import ZENOH_THREAD_PREFIXES, NamedThreadPromoter

        if self.priority <= 0:
            return False
        try:
            self._before = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
            self.applied = True
        except (OSError, AttributeError) as exc:
            log.info("tracking stays at normal priority: %s", exc)
            return False
        self._promoter = NamedThreadPromoter(ZENOH_THREAD_PREFIXES, self.priority, "zenoh")
        self.rescan()
        return True

    def rescan(self) -> None:
        """Promote Zenoh threads started since the last look (at most once per ``RESCAN_S``)."""
        now = time.monotonic()
        if self._promoter is not None and now >= self._next_scan:
            self._next_scan = now + self.RESCAN_S
            self._promoter.scan()

    def restore(self) -> None:
        import os

        if self.applied and self._before is not None:
            try:
                os.sched_setscheduler(0, self._before[0], self._before[1])
            except OSError as exc:
                log.warning("tracking thread keeps SCHED_FIFO: %s", exc)
            self.applied = False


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
            self._plan_ids = np.asarray(ids, int)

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
        scale = float(getattr(self.settings, "detection_scale", 1.0))
        det = self._detector.detect(image, roi=roi[0], scale=scale) if roi is not None else None
        if det is None or len(np.intersect1d(det.ids, roi[1])) < len(roi[1]):
            det = self._detector.detect(image, scale=scale)
            if scale < 1.0 and len(np.intersect1d(det.ids, self._plan_ids)) < len(self._plan_ids):
                # a marker missing at the reduced size may be too small there: look at full size
                full = self._detector.detect(image)
                if len(full.ids) > len(det.ids):
                    det = full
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


class RenderedStereo(Protocol):
    """A camera that renders a stereo pair on request (:func:`run_live` paces it)."""

    def render(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Grey (h, w) uint8 left and right frames at ``t_s`` s since the start of the run."""
        ...


# ------------------------------------------------------------------ publisher
def live_message(sample: LiveSample):
    """The seed/registration/live message of one tracked pair: pose, FRE, and each printed marker's ID
    with its epipolar error (none for disc markers, which carry no identity)."""
    reg = sample.registration
    return RegistrationLiveMessage(
        time_s=sample.time_s,
        rotation=reg.rotation.tolist(),
        translation_mm=reg.translation_mm.tolist(),
        fre_mm=reg.fre_mm,
        markers_used=reg.n_used,
        markers=[
            LiveMarker(id=int(i), epipolar_error_px=float(e))
            for i, e in zip(sample.marker_ids, sample.epipolar_error_px, strict=True)
        ],
    )


def run_live(
    session,
    key: str,
    tracker: MarkerTracker,
    camera: RenderedStereo,
    rate_hz: float,
    stop: threading.Event,
    max_frames: int | None = None,
    on_sample=None,
) -> int:
    """Render, track and publish RegistrationLiveMessage at ``rate_hz`` until ``stop`` is set.

    The pacer keeps ``next += period`` and skips frames it missed instead of
    bursting.  Returns the number of messages published.
    """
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
            pub.put(encode(live_message(sample)))
            sent += 1
            if on_sample:
                on_sample(sample, t_sim)
    finally:
        pub.undeclare()
    return sent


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
    realtime_priority: int = 0,
) -> TrackingStats:
    """Track every StereoPair of ``events`` and publish RegistrationLiveMessage stamped with its capture time.

    ``events`` is :meth:`perception.cameras.StereoStream.events` or
    :func:`perception.synthetic.patient.simulated_pairs`.  A
    :class:`perception.cameras.StaleCamera` item publishes nothing (``on_event`` is told): the
    service's staleness check then sees the live registration stop.  A pair that gives no
    registration is counted and skipped.  ``on_sample(sample, pair)`` runs after each publication.
    ``realtime_priority`` > 0: this thread, the camera readers it starts and the Zenoh threads run at
    that SCHED_FIFO priority while tracking (:class:`TrackingPriority`).
    """
    from perception.cameras import StaleCamera

    stats = TrackingStats()
    pub = session.declare_publisher(key)
    priority = TrackingPriority(realtime_priority)
    priority.apply()
    try:
        for ev in events:
            if stop.is_set():
                break
            priority.rescan()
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
            pub.put(encode(live_message(sample)))
            stats.published += 1
            if on_sample:
                on_sample(sample, ev)
            if max_frames is not None and stats.published >= max_frames:
                break
    finally:
        priority.restore()
        pub.undeclare()
    return stats
