"""The whole path into the real service: recorded frames -> printed markers -> triangulation ->
registration -> seed/registration/live -> `rtctl run`'s Kalman filter -> the bounded, ramped correction its
500 Hz loop adds to the servo targets of a needle sequence on the embedded simulator.

The service and the simulator are child processes (README's desk deployment, rtctl.service_process); this
process plays a rendered recording of the breathing, swaying phantom in real time, tracks it as
`rtctl track --replay` does and publishes the live registrations; the correction the loop applied comes
back on seed/robot/state and is compared with the phantom's known displacement.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from sim_tolerances import LOADED_MACHINE_TOML  # tests/ is on sys.path (rootdir conftest)

from perception.cameras import StereoStream, open_recording
from perception.settings import PerceptionSettings, StereoSettings
from perception.stereo import StereoCalibration, load_calibration
from perception.synthetic.patient import SimulatedMarkers
from perception.synthetic.rig import synthetic_rig
from perception.synthetic.sequence import SequenceSpec, load_truth, write_sequence
from perception.tracking import MarkerTracker, rigid, run_stereo

# 640 x 480 (f 750 px): real-time playback keeps up on a loaded 2-core test machine
SPEC = SequenceSpec(fps=30.0, seconds=6.0, seed=11, sway_deg=1.5, image_suffix=".pgm")
SETTLE_S = 0.6  # filter warm-up (3 samples) and the loop's ramp-in (4 mm at 20 mm/s) after the first sample
RESIDUAL_MAX_FRACTION = 0.25  # target: breathing residual after correction <= 25 % of uncorrected
RESIDUAL_MAX_MM = 1.0  # and in millimetres (uncorrected RMS ~3 mm with 4 mm breathing and 1.5 deg sway)
TIMEOUT_S = 60.0
ATTEMPTS = 3  # needle sequences tried when the service stops one itself (loop or arm state starved by load)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rig = synthetic_rig(StereoSettings(image_width_px=640, image_height_px=480, focal_px=750.0))
    calib = StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))
    folder = tmp_path_factory.mktemp("phantom-service") / "rec"
    write_sequence(folder, calib, PerceptionSettings().tracking, SPEC)
    return folder


class _RobotStates:
    """seed/robot/state as (time_s, correction_mm (3,), safety_state), in arrival order."""

    def __init__(self, session, key):
        self.items: list[tuple[float, np.ndarray, str]] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key, self._add)

    def _add(self, sample) -> None:
        from rtctl.protocol.messages import RobotStateMessage, decode

        m = decode(RobotStateMessage, sample.payload.to_bytes())
        with self._cond:
            self.items.append((m.time_s, np.asarray(m.correction_mm, float), m.safety_state))
            self._cond.notify_all()

    def wait_after(self, wall_s: float, timeout_s: float) -> bool:
        """True once a robot state stamped after ``wall_s`` has arrived (within ``timeout_s``)."""
        with self._cond:
            return self._cond.wait_for(lambda: any(t > wall_s for t, _c, _s in self.items), timeout_s)

    def close(self) -> None:
        self._sub.undeclare()


def _play(recording, cfg, tracker, session, keys, stop) -> dict:
    """Play the recording in real time through the tracker onto seed/registration/live, as
    `rtctl track --replay` does; its playback clock, the first capture time and the end (wall s)."""
    left, right = open_recording(recording, cfg.perception.cameras, realtime=True, stop=stop)
    stream = StereoStream(left, right, cfg.perception.cameras.pair_tolerance_ms / 1000.0, 0.5, stop=stop)
    captured: list[float] = []
    try:
        stats = run_stereo(
            session,
            keys.registration_live,
            tracker,
            stream.events(),
            stop,
            on_sample=lambda sample, pair: captured.append(sample.time_s),
            realtime_priority=cfg.perception.tracking.realtime_priority,  # as `rtctl track` (default: normal)
        )
    finally:
        stream.close()
    assert captured, "nothing was published"
    return {"stats": stats, "clock": left.clock, "first": min(captured), "end_wall": time.time()}


@pytest.mark.integration
def test_recorded_frames_drive_the_real_services_breathing_correction(recording):
    from rtctl.bus_observer import ServiceObserver
    from rtctl.config import load_config
    from rtctl.protocol.bus import Keys, Role, open_session
    from rtctl.protocol.messages import CommandMessage, encode
    from rtctl.service_process import DeskService, close_sessions, simulated_patient_registration
    from safety.liveliness import declare_node_token

    truth = load_truth(recording)
    rest = np.asarray(truth["plan_to_base_rest"])
    desk = DeskService(
        LOADED_MACHINE_TOML,  # the simulator tests' tolerances: state-age limits of a loaded machine
        overrides={"safety": {"staleness": {"check_registration": False}}},
        # the service accepted the registration of the phantom at rest, as teach-mode touches give it
        registration=simulated_patient_registration(load_config(None)),
    )
    desk.start()
    sessions, token, states, observer = [], None, None, None
    stop = threading.Event()
    try:
        cfg, keys = desk.config, Keys(desk.config.bus.key_prefix)
        tr, breathing = cfg.perception.tracking, cfg.perception.breathing
        operator = open_session(cfg.bus, Role.OPERATOR, desk.credentials)
        safety = open_session(cfg.bus, Role.SAFETY, desk.credentials)
        tracking = open_session(cfg.bus, Role.SERVICE, desk.credentials, enforce=False)
        sessions += [operator, safety, tracking]
        token = declare_node_token(safety, keys, Role.SAFETY, "live-service-test-console")
        observer = ServiceObserver(operator, keys)
        states = _RobotStates(operator, keys.robot_state)
        seq = [time.time_ns() // 1000]

        def say(text: str) -> None:
            seq[0] += 1
            operator.put(keys.console_command, encode(CommandMessage(seq=seq[0], text=text, sender="test")))

        from rtctl.protocol.messages import SafetyMessage

        calib = load_calibration(recording / "calibration.json")
        cam_to_base = rigid(tr.camera_to_base_rotvec_rad, tr.camera_to_base_translation_mm)
        tracker = MarkerTracker(calib, tr.markers_plan_mm, cam_to_base, tr, cfg.perception.registration)
        stops = []  # the service's own stops of a motion (a machine too loaded to keep the arm state fresh)
        for _attempt in range(ATTEMPTS):
            say("FG5")  # the deepest target of the demo plan: the longest needle sequence
            deadline = time.monotonic() + TIMEOUT_S
            while True:  # the service must first see the safety console's liveliness token
                say("arm")
                if observer.wait_state({"armed"}, 1.0):
                    break
                assert time.monotonic() < deadline, f"could not arm: {observer.transitions[-3:]}"
            say("go")
            assert observer.wait_state({"moving", "stopped"}, 10.0) == "moving", observer.transitions[-3:]
            played = _play(recording, cfg, tracker, tracking, keys, stop)
            # a loaded machine skips pairs (newest wins): the filter needs a steady flow, not every pair
            assert played["stats"].published >= 0.5 * len(truth["pairs"]), played["stats"]
            assert states.wait_after(played["end_wall"], 10.0), "no robot state after the playback"
            first, end_wall = played["first"], played["end_wall"]
            window = [
                (t, c)
                for t, c, s in states.items
                if s == "moving" and first + SETTLE_S <= t <= end_wall - 0.1
            ]
            if len(window) >= 100:
                break
            last = observer.transitions[-1] if observer.transitions else {"state": "?", "code": "?"}
            stops.append((last["state"], last["code"], len(window)))
            if last["state"] != "stopped":
                break  # not a stop of the service's: measured below, and reported
            seq[0] += 1  # the safety officer resets, as after any stop
            safety.put(keys.safety_reset, encode(SafetyMessage(seq=seq[0], reason="retry", sender="test")))
            assert observer.wait_state({"idle", "armed"}, TIMEOUT_S), observer.transitions[-3:]
    finally:
        stop.set()
        if states is not None:
            states.close()
        if token is not None:
            token.undeclare()
        close_sessions(sessions)
        desk.close()
    clock = played["clock"]
    phantom = SimulatedMarkers(calib, PerceptionSettings().tracking, seed=SPEC.seed, sway_deg=SPEC.sway_deg)

    def true_displacement(wall_s: float) -> np.ndarray:
        return phantom.true_plan_to_base(clock.recorded_time(wall_s) - SPEC.start_time_s)[:3, 3] - rest[:3, 3]

    # the loop's correction at t aims at where the patient is when the servo target is reached
    assert len(window) >= 100, (
        f"{len(window)} robot states while moving (50 Hz over ~5 s expected); attempts stopped by the "
        f"service (state, code, states while moving): {stops}"
    )
    t = np.array([w[0] for w in window])
    applied = np.array([w[1] for w in window])
    truth_mm = np.array([true_displacement(x + breathing.latency_s) for x in t])
    uncorrected = float(np.sqrt(np.mean(np.sum(truth_mm**2, axis=1))))
    residual = float(np.sqrt(np.mean(np.sum((truth_mm - applied) ** 2, axis=1))))
    assert uncorrected > 1.0  # mm: the phantom breathed during the window
    assert residual <= RESIDUAL_MAX_MM, f"residual {residual:.2f} mm RMS, uncorrected {uncorrected:.2f} mm"
    assert residual <= RESIDUAL_MAX_FRACTION * uncorrected, (residual, uncorrected)
    # bounded: never more than max_correction_mm, whatever the filter predicts
    assert np.linalg.norm(applied, axis=1).max() <= breathing.max_correction_mm + 1e-6
