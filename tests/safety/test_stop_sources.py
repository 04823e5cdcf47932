"""Each stop source reaches the simulated arm through the service's parts: servoStop, the arm comes to
rest, the supervisor is stopped with that reason; reset brings it back (real ur-rtde against the
simulator)."""

from __future__ import annotations

import json
import time

import pytest

from rtctl.protocol.bus import Keys

KEYS = Keys()
RUN_TIMEOUT_S = 10.0
REST_SPEED_M_S = 1e-4  # the simulated TCP counts as at rest below this


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """Simulator process and the service's composition root on an in-process arm adapter (no bus): each
    go moves between two poses (JogTargeting); the test drives the loop from its own thread."""
    from rtctl.arm import ArmAdapter
    from rtctl.config import load_config
    from rtctl.jog_targeting import JogTargeting
    from rtctl.service import Service
    from rtctl.sim.process import SimulatorProcess

    tmp = tmp_path_factory.mktemp("stop-sources")
    override = tmp / "override.toml"
    # The simulator's 5 s unlock hold-off would only slow the test.  On a loaded 2-core machine (load 12 seen
    # here) the simulator and the loop get starved for hundreds of ms; the staleness, watchdog and overrun
    # limits that would then stop the arm are tested elsewhere, so they are widened here to their maxima.
    override.write_text(
        "[simulator]\nunlock_delay_s = 0.0\n[arm]\nwatchdog_min_frequency_hz = 1.0\n"
        "[loop]\nmax_state_age_s = 2.0\nmax_consecutive_overruns = 1000\n"
    )
    cfg = load_config(override)
    with SimulatorProcess(config=str(override)) as sim:
        cfg.arm.host = sim.host
        arm = ArmAdapter(cfg.arm, cfg.servo, 1.0 / cfg.loop.rate_hz)
        service = Service(cfg, JogTargeting((0.04, 0.03, 0.02)), None, arm=arm,
                          audit_path=str(tmp / "audit.jsonl"))
        loop, sup = service.loop, service.supervision
        state = {"registration_fresh": True, "seq": 0}

        def refresh_registration(now):
            # the stand-in for a live registration that keeps coming (until a case stops it)
            if state["registration_fresh"]:
                sup.inputs.input_times_s["registration"] = now

        def inputs_hook(lp, st, now):
            refresh_registration(now)

        # also at each command: the loop does not run (nor refresh) between the test's run_until calls,
        # and a command's dispatch in the next cycle comes before the hooks
        state["refresh"] = lambda: refresh_registration(loop.clock())

        loop.hooks.insert(0, inputs_hook)
        sup.tracker.update(KEYS.alive("safety/test-console"), True)
        arm.connect()
        try:
            loop.run_for(0.1)
            yield sim, arm, loop, sup, state
        finally:
            service.close()


def _send(sup, state, key, **fields):
    state["refresh"]()
    state["seq"] += 1
    out = sup.intake.admit(key, json.dumps({"seq": state["seq"], **fields}))
    assert not hasattr(out, "code") or out.__class__.__name__ == "Request", out


def _really_moving(sim, sup, every_s: float = 0.05):
    """A run_until predicate: the state left moving, or the simulator's arm moves (its speed asked
    over the dashboard at most every ``every_s``, not every cycle: each asking takes milliseconds)."""
    from safety.machine import SafetyState

    last = [0.0]

    def pred() -> bool:
        if sup.supervisor.state is not SafetyState.MOVING:
            return True
        now = time.monotonic()
        if now - last[0] < every_s:
            return False
        last[0] = now
        return sim.state()["tcp_speed_m_s"] > 0.001

    return pred


def _start_moving(rig, attempts: int = 3):
    """Reset if needed, arm, select AA3, go; wait until the arm really moves.

    On this shared machine the simulator's RTDE watchdog sometimes stops its control script although the
    loop keeps its rate (the simulator's RTDE thread starves under load): the arm is then reconnected and
    the setup repeated, at most ``attempts`` times.  The stop under test is never retried.
    """
    from safety.machine import SafetyState

    sim, arm, loop, sup, state = rig
    for _ in range(attempts):
        if sup.supervisor.state is SafetyState.STOPPED:
            if sup.supervisor.last_stop.code == "script_not_running":
                arm.disconnect()
                arm.connect()
            _send(sup, state, KEYS.safety_reset, reason="test")
            assert loop.run_until(lambda: sup.supervisor.state is SafetyState.IDLE, RUN_TIMEOUT_S)
        for text in ("arm", "AA3", "go"):
            _send(sup, state, KEYS.console_command, text=text)
        moving = loop.run_until(lambda: sup.supervisor.state is SafetyState.MOVING, RUN_TIMEOUT_S)
        if moving and loop.run_until(_really_moving(sim, sup), RUN_TIMEOUT_S):
            if sup.supervisor.state is SafetyState.MOVING:
                return
        last = sup.supervisor.last_stop
        assert last is not None and last.code == "script_not_running", (
            sup.supervisor.state,
            sup.supervisor.snapshot.reason,
            sim.sim("events"),
        )
    raise AssertionError(f"the simulator's control script kept stopping: {sim.sim('events')}")


def _assert_stopped_at_rest(rig, code):
    from safety.machine import SafetyState

    sim, arm, loop, sup, state = rig
    assert loop.run_until(lambda: sup.supervisor.state is SafetyState.STOPPED, RUN_TIMEOUT_S)
    assert sup.supervisor.last_stop.code in ((code,) if isinstance(code, str) else code)
    assert loop.halted
    # the simulator decelerates (servoStop) and stays at rest: no servo command after the stop
    assert loop.run_until(lambda: sim.state()["tcp_speed_m_s"] < REST_SPEED_M_S, RUN_TIMEOUT_S)
    n = sim.state()["servo_commands"]
    loop.run_for(0.1)
    assert sim.state()["servo_commands"] == n
    if code == "stop_command":  # a stop of ours reached the controller as servoStop: the arm decelerated
        assert sim.state()["mode"] in ("idle", "stopping")


@pytest.mark.integration
@pytest.mark.parametrize(
    "source", ["safety_officer", "console", "voice", "liveliness", "stale_registration", "protective_stop"]
)
def test_stop_source_reaches_the_arm(rig, source):
    sim, arm, loop, sup, state = rig
    _start_moving(rig)
    code = "stop_command"
    if source == "safety_officer":
        _send(sup, state, KEYS.safety_stop, reason="pedal")
    elif source == "console":
        _send(sup, state, KEYS.console_command, text="stop")
    elif source == "voice":
        _send(
            sup,
            state,
            KEYS.voice_command,
            text="stop stop",
            command="stop",
            confidence=0.9,
            audio_end_time_s=1.0,
        )
    elif source == "liveliness":
        sup.tracker.update(KEYS.alive("safety/test-console"), False)
        code = "safety_console_lost"
    elif source == "stale_registration":
        state["registration_fresh"] = False
        code = "stale_registration"
    elif source == "protective_stop":
        assert sim.sim("protective-stop test").startswith("ok")
        code = "protective_stop"
    try:
        _assert_stopped_at_rest(rig, code)
    finally:
        sup.tracker.update(KEYS.alive("safety/test-console"), True)
        state["registration_fresh"] = True
    if source == "protective_stop":
        # reset is refused while the arm is protective-stopped, accepted after recovery
        _send(sup, state, KEYS.safety_reset, reason="too early")
        loop.run_for(0.05)
        assert sup.supervisor.state.value == "stopped"
        arm.recover_protective_stop(timeout_s=RUN_TIMEOUT_S)
        loop.run_for(0.1)
