"""Marker tracking: detection, stereo pairing, triangulation, live registration, Zenoh publishing."""

from __future__ import annotations

import socket
import threading

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.settings import PerceptionSettings, StereoSettings, TrackingSettings
from perception.stereo import StereoCalibration
from perception.synthetic.patient import SimulatedMarkers
from perception.synthetic.rig import synthetic_rig
from perception.tracking import (
    MarkerTracker,
    TrackingError,
    detect_markers,
    pair_and_triangulate,
    run_live,
)

CENTROID_ATOL_PX = 0.05
EXACT_TRIANGULATION_MM = 0.01
NOISY_RMS_MAX_MM = 0.6  # 0.2 px at 0.5 m with a 120 mm baseline, f = 1500 px: ~0.4 mm expected
REG_TRANSLATION_ATOL_MM = 2.0
REG_ROTATION_ATOL_DEG = 1.0  # ~0.4 mm marker error over a ~50 mm marker spread: ~0.5 deg RMS


@pytest.fixture(scope="module")
def calib():
    rig = synthetic_rig(StereoSettings())
    return StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))


def test_disc_centroid_is_found_to_subpixel():
    img = np.full((200, 300), 20, np.uint8)
    truth = np.array([[101.37, 88.81], [230.6, 150.25]])
    for u, v in truth:
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 15 * 16, 230, -1, cv2.LINE_AA, 4)
    found = detect_markers(img)
    found = found[np.argsort(found[:, 0])]
    np.testing.assert_allclose(found, truth, atol=CENTROID_ATOL_PX)
    with pytest.raises(ValueError, match="grey uint8"):
        detect_markers(img.astype(np.float32))


def test_noise_free_projections_triangulate_exactly(calib):
    cam = SimulatedMarkers(calib, TrackingSettings(pixel_noise_px=0.0))
    pts = cam.markers_camera_mm(0.0)
    lp, rp = cam.project(pts, noise_px=0.0)
    order = np.random.default_rng(0).permutation(len(rp))  # detections come in any order
    tri = pair_and_triangulate(calib, lp, rp[order])
    assert len(tri) == len(pts)
    d = np.linalg.norm(tri[:, None] - pts[None], axis=2).min(axis=1)
    assert d.max() < EXACT_TRIANGULATION_MM


def test_a_blob_seen_by_one_camera_only_is_not_paired(calib):
    cam = SimulatedMarkers(calib, TrackingSettings(pixel_noise_px=0.0))
    pts = cam.markers_camera_mm(0.0)
    lp, rp = cam.project(pts, noise_px=0.0)
    tri = pair_and_triangulate(calib, np.vstack([lp, [[100.0, 900.0]]]), rp, max_epipolar_error_px=3.0)
    assert len(tri) == len(pts)


def test_triangulation_error_with_pixel_noise(calib):
    cam = SimulatedMarkers(calib, TrackingSettings(pixel_noise_px=0.2), seed=4)
    errs = []
    for k in range(100):
        pts = cam.markers_camera_mm(k * 0.1)
        lp, rp = cam.project(pts)
        tri = pair_and_triangulate(calib, lp, rp)
        errs.append(np.linalg.norm(tri[:, None] - pts[None], axis=2).min(axis=1))
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert 0.05 < rms < NOISY_RMS_MAX_MM  # noise does show, and stays within the budget


@pytest.mark.parametrize("fiducial", ["aruco", "disc"])  # printed markers (default) and the disc path
def test_live_registration_follows_breathing(calib, fiducial):
    st = PerceptionSettings()
    tr = TrackingSettings(breathing_amplitude_mm=5.0, breathing_period_s=4.0, fiducial=fiducial)
    cam = SimulatedMarkers(calib, tr, seed=2)
    tracker = MarkerTracker(calib, tr.markers_plan_mm, cam.camera_to_base, tr, st.registration)
    shifts = []
    for t in np.arange(0.0, 4.0, 0.25):
        sample = tracker.process(*cam.render(t), time_s=float(t))
        truth = cam.true_plan_to_base(t)
        reg = sample.registration
        assert reg.n_used == len(tr.markers_plan_mm)
        assert np.linalg.norm(reg.translation_mm - truth[:3, 3]) < REG_TRANSLATION_ATOL_MM
        ang = np.degrees(Rotation.from_matrix(reg.rotation @ truth[:3, :3].T).magnitude())
        assert ang < REG_ROTATION_ATOL_DEG
        shifts.append(reg.translation_mm[2])
    assert np.ptp(shifts) == pytest.approx(10.0, abs=1.5)  # peak-to-peak breathing seen, mm


@pytest.mark.parametrize("fiducial", ["aruco", "disc"])
def test_too_few_markers_is_a_tracking_error(calib, fiducial):
    tr = TrackingSettings(fiducial=fiducial)
    cam = SimulatedMarkers(calib, tr)
    tracker = MarkerTracker(calib, tr.markers_plan_mm, cam.camera_to_base, tr)
    left, right = cam.render(0.0)
    with pytest.raises(TrackingError, match="markers tracked"):
        tracker.process(np.zeros_like(left), right, 0.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
def test_registration_live_is_published_on_zenoh(calib):
    import zenoh

    from rtctl.protocol.bus import BusSettings, Keys, zenoh_config
    from rtctl.protocol.messages import RegistrationLiveMessage, decode

    bus = BusSettings()
    ep = f"tcp/127.0.0.1:{_free_port()}"
    key = Keys(bus.key_prefix).registration_live
    tr = TrackingSettings(camera_rate_hz=60.0)
    cam = SimulatedMarkers(calib, tr)
    tracker = MarkerTracker(calib, tr.markers_plan_mm, cam.camera_to_base, tr)
    got: list = []
    enough = threading.Event()

    def on_sample(s):
        got.append(decode(RegistrationLiveMessage, bytes(s.payload.to_bytes())))
        if len(got) >= 5:
            enough.set()

    with (
        zenoh.open(zenoh_config(bus, listen=[ep])) as sub_s,
        zenoh.open(zenoh_config(bus, connect=[ep])) as pub_s,
    ):
        sub = sub_s.declare_subscriber(key, on_sample)
        stop = threading.Event()
        th = threading.Thread(
            target=run_live, args=(pub_s, key, tracker, cam, tr.camera_rate_hz, stop), daemon=True
        )
        th.start()
        try:
            assert enough.wait(20.0), f"only {len(got)} live registrations arrived"
        finally:
            stop.set()
            th.join(10.0)
            sub.undeclare()
    truth = cam.true_plan_to_base(0.0)
    assert all(m.markers_used == len(tr.markers_plan_mm) for m in got)
    assert np.linalg.norm(np.asarray(got[0].translation_mm) - truth[:3, 3]) < 10.0  # mm (breathing +-4)


def test_marker_ids_must_name_every_plan_marker_once():
    with pytest.raises(ValueError, match="marker_ids must be empty or 6 distinct"):
        TrackingSettings(marker_ids=[0, 1, 2])
    with pytest.raises(ValueError, match="distinct"):
        TrackingSettings(marker_ids=[0, 1, 2, 3, 4, 4])
    assert TrackingSettings(marker_ids=[9, 8, 7, 6, 5, 4]).plan_marker_ids() == [9, 8, 7, 6, 5, 4]
    with pytest.raises(ValueError, match="aruco_dictionary"):
        TrackingSettings(aruco_dictionary="not a dictionary")


def test_printed_ids_other_than_the_plans_are_ignored(calib):
    """Markers printed with IDs 10..15 tracked under a plan that names them in another order."""
    ids = [15, 11, 13, 10, 14, 12]
    tr = TrackingSettings(marker_ids=ids)
    cam = SimulatedMarkers(calib, tr, seed=1)
    tracker = MarkerTracker(calib, tr.markers_plan_mm, cam.camera_to_base, tr)
    sample = tracker.process(*cam.render(0.5), time_s=0.5)
    assert sorted(sample.marker_ids.tolist()) == sorted(ids)
    assert [ids[k] for k in sample.plan_index] == sample.marker_ids.tolist()  # ID -> its plan marker
    truth = cam.true_plan_to_base(0.5)
    assert np.linalg.norm(sample.registration.translation_mm - truth[:3, 3]) < 0.5  # mm
    # the same scene under a plan expecting IDs 0..5: nothing of it is tracked
    other = MarkerTracker(calib, tr.markers_plan_mm, cam.camera_to_base, TrackingSettings())
    with pytest.raises(TrackingError, match="0 of 6 markers tracked"):
        other.process(*cam.render(0.5), time_s=0.5)


def test_tracking_priority_is_inherited_by_the_threads_it_starts_and_restored():
    """The camera readers StereoStream starts from the tracking thread inherit its SCHED_FIFO priority."""
    import os
    import threading

    from perception.tracking import TrackingPriority

    seen = {}

    def tracking_thread():
        prio = TrackingPriority(5)
        if not prio.apply():
            seen["skipped"] = True  # no CAP_SYS_NICE here
            return
        seen["tracker"] = os.sched_getscheduler(0)
        reader = threading.Thread(target=lambda: seen.__setitem__("reader", os.sched_getscheduler(0)))
        reader.start()
        reader.join()
        prio.restore()
        seen["after"] = os.sched_getscheduler(0)

    th = threading.Thread(target=tracking_thread)
    th.start()
    th.join()
    if seen.get("skipped"):
        pytest.skip("SCHED_FIFO not permitted for this user")
    assert seen["tracker"] == os.SCHED_FIFO and seen["reader"] == os.SCHED_FIFO
    assert seen["after"] == os.SCHED_OTHER
