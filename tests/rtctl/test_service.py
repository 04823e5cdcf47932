"""`rtctl run` end to end: real simulator + ur-rtde, real Zenoh peers with passwords and ACL.

The operator selects a target, arms and says go; the service runs the needle
sequence (approach, insert, deposit, retract) with the breathing correction
from a live-registration publisher, and the seed is deposited at the target.
The safety officer stops a second insertion mid-way and resets.
"""

from __future__ import annotations

import json
import queue
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (rootdir conftest)

from perception.breathing import CorrectionStatus
from perception.registration import register
from rtctl.config_file import write_toml
from rtctl.demo_service import MACHINE_STALL_STOPS
from rtctl.protocol.bus import Keys, Role, open_session
from rtctl.protocol.language import CommandLanguage
from rtctl.protocol.messages import (
    CommandMessage,
    PlanActiveMessage,
    RegistrationLiveMessage,
    SafetyMessage,
    SafetyStateMessage,
    decode,
    encode,
)
from rtctl.protocol.plan import load_plan
from rtctl.service import Service
from rtctl.sim.process import SimulatorProcess
from rtctl.targeting import Targeting
from safety.access import generate_credentials, load_credentials, open_service_session
from safety.liveliness import declare_node_token

REPO = Path(__file__).resolve().parents[2]
PLANS = REPO / "config" / "plans"
ARRIVE_TOL_MM = 0.5  # deposit position vs the registered target, mm
TIMEOUT_S = 30.0


def _points(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", skiprows=1)


class Rig:
    def __init__(self, tmp_path: Path, breathing_mm: float = 0.0):
        self.breathing_mm = breathing_mm
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        creds = generate_credentials(tmp_path / "credentials.toml")
        sections = {k: dict(v) for k, v in SIM_TEST_OVERRIDE.items()}
        sections["bus"] = {"service_endpoints": [f"tcp/127.0.0.1:{port}"]}
        sections["bus.access"] = {"credentials_file": str(creds)}
        sections["template"] = {"insertion_speed_mm_s": 20.0, "retraction_speed_mm_s": 40.0}
        # 0.12 m/s: a loop stalled ~10 ms on a loaded test machine (servo targets late, then one per tick) at
        # 0.25 m/s showed up as a 10 m/s^2 windowed acceleration and a protective stop of the simulator
        sections["limits"] = {"max_speed_m_s": 0.12, "max_accel_m_s2": 1.0, "max_rot_speed_rad_s": 1.0}
        sections["safety"] = {"audit_path": str(tmp_path / "audit.jsonl")}
        self.override = write_toml(tmp_path / "override.toml", sections)
        self.sim = SimulatorProcess(config=str(self.override)).start()
        from rtctl.config import load_config

        self.cfg = load_config(self.override, overrides={"arm": {"host": self.sim.host}})
        plan = load_plan(PLANS / "demo_plan.toml", self.cfg.template)
        self.registration = register(
            _points(PLANS / "markers_plan.csv"), _points(PLANS / "markers_robot_demo.csv"), method="kabsch"
        )
        self.creds = load_credentials(creds)
        self.service_session = open_service_session(self.cfg.bus, self.creds)
        self.service = Service(self.cfg, Targeting(self.cfg, plan, self.registration), self.service_session)
        self.service.start()
        self.keys = Keys(self.cfg.bus.key_prefix)
        self.op = open_session(self.cfg.bus, Role.OPERATOR, self.creds)
        self.sf = open_session(self.cfg.bus, Role.SAFETY, self.creds)
        # the tracking node publishes as a service-role peer (the ACL lets only services put
        # registration/live)
        self.tracking = open_session(self.cfg.bus, Role.SERVICE, self.creds, enforce=False)
        self.token = declare_node_token(self.sf, self.keys, Role.SAFETY, "test-console")
        self.states: queue.Queue = queue.Queue()
        self.selections: queue.Queue = queue.Queue()
        self._subs = [
            self.op.declare_subscriber(
                self.keys.safety_state,
                lambda s: self.states.put(decode(SafetyStateMessage, s.payload.to_bytes())),
            ),
            self.op.declare_subscriber(
                self.keys.plan_active,
                lambda s: self.selections.put(decode(PlanActiveMessage, s.payload.to_bytes())),
            ),
        ]
        self.seq = 0
        self._live_stop = threading.Event()
        self.live_gaps_s: list[float] = []
        self._live = threading.Thread(target=self._publish_live, daemon=True)
        self._live.start()
        # arming needs the live registration flowing (the service refuses it otherwise)
        deadline = time.monotonic() + TIMEOUT_S
        while self.service.supervision.inputs.input_times_s.get("registration") is None:
            assert time.monotonic() < deadline, "no live registration reached the service"
            time.sleep(0.02)

    def _publish_live(self):
        """Stereo tracking stand-in: the accepted registration plus breathing along base z, 30 Hz."""
        pub = self.tracking.declare_publisher(self.keys.registration_live)
        t0 = time.time()
        last = time.monotonic()
        while not self._live_stop.wait(1 / 30):
            now = time.monotonic()
            self.live_gaps_s.append(now - last)  # this stand-in's own stalls (the test machine's)
            last = now
            t = time.time()
            tr = self.registration.translation_mm + np.array(
                [0, 0, self.breathing_mm * np.sin(2 * np.pi * 0.25 * (t - t0))]
            )
            pub.put(encode(RegistrationLiveMessage(
                time_s=t, rotation=self.registration.rotation.tolist(), translation_mm=tr.tolist(),
                fre_mm=0.3, markers_used=6)))

    def say(self, text: str):
        self.seq += 1
        self.op.put(
            self.keys.console_command, encode(CommandMessage(seq=self.seq, text=text, sender="test-op"))
        )

    def safety(self, key: str, reason: str = ""):
        self.seq += 1
        self.sf.put(key, encode(SafetyMessage(seq=self.seq, reason=reason, sender="test-safety")))

    def wait_state(self, want: str, timeout_s: float = TIMEOUT_S) -> SafetyStateMessage:
        return self.wait_states((want,), timeout_s)

    def wait_states(self, wants: tuple[str, ...], timeout_s: float = TIMEOUT_S) -> SafetyStateMessage:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            assert left > 0, f"safety state never became one of {wants}\n{self.describe()}"
            try:
                msg = self.states.get(timeout=left)
            except queue.Empty:
                continue
            if msg.state in wants:
                return msg

    def _sim_stalls(self) -> int:
        return sum("physics ran" in text for _, text in json.loads(self.sim.sim("events")))

    def motion(self, timeout_s: float = 60.0) -> None:
        """go, moving, arrived (armed again).  A stop the machine caused before any seed was released (a
        stall the simulator logged, the arm connection process descheduled, or this test's own live
        registration publisher held off for about the registration age limit) is reset by the safety
        officer and the motion run once more, as an operator would; any other stop fails the test."""
        limit_s = self.cfg.safety.staleness.registration_max_age_s
        for attempt in (1, 2):
            stalls_before, gaps_before = self._sim_stalls(), len(self.live_gaps_s)
            self.say("go")
            self.wait_state("moving")
            end = self.wait_states(("armed", "stopped"), timeout_s)
            if end.state == "armed":
                return
            publisher_stalled = max(self.live_gaps_s[gaps_before:], default=0.0) >= 0.9 * limit_s
            by_machine = end.code in MACHINE_STALL_STOPS and (
                self._sim_stalls() > stalls_before or "descheduled" in end.reason
                or (end.code == "stale_registration" and publisher_stalled))
            assert attempt == 1 and by_machine and self.service.runner.deposits == 0, (
                f"the motion stopped: {end.code}: {end.reason}\n{self.describe()}")
            print(f"the machine stalled the motion ({end.code}: {end.reason}); reset and once more")
            self.safety(self.keys.safety_reset, "machine stall")
            self.wait_state("idle")
            self.say("arm")
            self.wait_state("armed")

    def describe(self) -> str:
        """The loop's stops and the simulator's last events (why a motion did not end as expected)."""
        stops = [f"{r.code}: {r.reason}" for r in self.service.loop.stats.stops]
        try:
            sim_events = "\n".join(str(e) for e in json.loads(self.sim.sim("events"))[-12:])
        except Exception as exc:  # the simulator may be gone
            sim_events = f"(simulator unreachable: {exc})"
        return "stops:\n" + "\n".join(stops) + f"\n--- simulator events ---\n{sim_events}"

    def close(self):
        self._live_stop.set()
        self._live.join(2)
        self.token.undeclare()
        for s in self._subs:
            s.undeclare()
        self.op.close()
        self.sf.close()
        self.tracking.close()
        self.service.close()
        self.service_session.close()
        self.sim.stop()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


@pytest.mark.integration
def test_breathing_correction_follows_live_registration_within_its_bound(tmp_path):
    """3 mm breathing along base z: the deposit lands displaced along z by the bounded correction."""
    r = Rig(tmp_path, breathing_mm=3.0)
    try:
        r.say("FG2")
        sel = r.selections.get(timeout=TIMEOUT_S)
        r.say("arm")
        r.wait_state("armed")
        r.motion()
        tip_m = np.array(r.service.deposit_tip_m)
        d_mm = (tip_m - np.array(sel.target_pose_base[:3])) * 1000
        bound = r.cfg.perception.breathing.max_correction_mm
        assert np.linalg.norm(d_mm[:2]) < ARRIVE_TOL_MM + 0.3  # mm: x, y untouched by z breathing (+ lag)
        assert abs(d_mm[2]) <= bound + ARRIVE_TOL_MM  # mm: the correction never exceeds its bound
        # live samples were accepted
        assert r.service.breathing.estimator.status(time.time()) is CorrectionStatus.OK
    finally:
        r.close()


@pytest.mark.integration
def test_voice_path_to_deposit_and_safety_stop(rig):
    # selection changes only what AR shows
    rig.say("FG2")
    sel = rig.selections.get(timeout=TIMEOUT_S)
    assert (sel.hole, sel.depth_index) == ("FG", 2)
    target_base_m = np.array(sel.target_pose_base[:3])
    plan = load_plan(PLANS / "demo_plan.toml", rig.cfg.template)
    expected_m = rig.registration.apply(plan.resolve(CommandLanguage().parse("FG2")).point_mm) / 1000
    assert np.allclose(target_base_m, expected_m, atol=1e-9)  # m: AR shows the registered target
    assert rig.sim.state()["servo_commands"] == 0 or rig.sim.state()["tcp_speed_m_s"] < 1e-6

    # go before arm is refused and changes nothing
    rig.say("go")
    rig.say("arm")
    rig.wait_state("armed")
    rig.motion()  # approach, insert, deposit, retract, arrived
    log = json.loads(rig.sim.sim("io-log"))
    assert [entry[2] for entry in log[-2:]] == [True, False], log  # DO pulse: high then low
    # breathing off: the needle tip (measured TCP) when the seed was released is at the target
    assert rig.service.runner.deposits == 1
    tip_m = np.array(rig.service.deposit_tip_m)
    assert np.linalg.norm(tip_m - target_base_m) * 1000 < ARRIVE_TOL_MM

    # a second target: the safety officer stops it mid-way; only the safety officer resets
    rig.say("FG3")
    rig.selections.get(timeout=TIMEOUT_S)
    rig.say("go")
    rig.wait_state("moving")
    commands_before = rig.sim.state()["servo_commands"]
    rig.safety(rig.keys.safety_stop, "pedal")
    stopped = rig.wait_state("stopped")
    assert stopped.code == "stop_command", (stopped.code, stopped.reason)
    deadline = time.monotonic() + 5
    while rig.sim.state()["tcp_speed_m_s"] > 1e-6:  # polls the simulator's dashboard, bounded
        assert time.monotonic() < deadline, "arm did not come to rest after the stop"
        time.sleep(0.02)
    after_rest = rig.sim.state()["servo_commands"]
    assert after_rest >= commands_before
    rig.say("reset")  # operator: refused (and not even allowed by the ACL's command meaning)
    rig.say("arm")
    rig.safety(rig.keys.safety_reset, "checked")
    rig.wait_state("idle")
    assert rig.sim.state()["servo_commands"] == after_rest  # nothing moved the arm after the stop
