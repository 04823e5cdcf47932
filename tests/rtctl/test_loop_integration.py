"""The 500 Hz ControlLoop with the real ur-rtde client against one shared `rtctl sim`:
a 20 mm move within the limits, a stop mid-motion within the braking distance, the deposit pulse.

Tolerances (stated, and why):
- arrival: within 0.5 mm of the goal (the arrival target), at rest;
- TCP speed sampled by the simulator (20 ms windows): at most +5 % over [limits] max_speed_m_s;
- TCP acceleration sampled by the simulator: at most +20 % over [limits] max_accel_m_s2.  The
  servo filter itself never adds acceleration, but a servoL that arrives a tick late (a loaded
  machine) holds the target for that tick, which the simulator sees as a short acceleration
  spike of about v * dt / lookahead / window;
- the commanded targets (the loop's own output): within 1e-6 relative of the limits.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from motion_rig import (
    CONDITION_TIMEOUT_S,
    NO_MOTION_MM,
    at_rest,
    connected_loop,
    distance_mm,
    halted_at_rest,
    poll,
    wait_sim_time,
)

pytestmark = pytest.mark.integration

SPEED_TOL = 1.05
ACCEL_TOL = 1.20
ARRIVAL_MM = 0.5
# the test limits: a 20 mm move reaches max speed (5 mm to accelerate at 0.5 m/s^2 and 5 m/s^3)
LIMITS = {"max_speed_m_s": 0.05, "max_accel_m_s2": 0.5, "max_jerk_m_s3": 5.0}


def _speed(state) -> float:
    return float(np.linalg.norm(state.tcp_speed[:3]))


MAX_ATTEMPTS = 3  # see test_20mm_cartesian_move_arrives_within_the_limits


def _move_and_measure(sim, loop, goal) -> dict:
    """One move to ``goal``: arrival, the simulator's peaks and whether timing was disturbed."""
    before = sim.state()
    overruns0 = loop.stats.overruns
    sim.sim("peaks reset")
    loop.call(lambda: loop.move_to(goal))
    arrived = loop.wait_until(
        lambda lp: (
            not lp.moving and distance_mm(lp.state.tcp_pose, goal) < ARRIVAL_MM and _speed(lp.state) < 1e-4
        ),
        CONDITION_TIMEOUT_S,
    )
    assert arrived, f"not at the goal: {distance_mm(loop.state.tcp_pose, goal):.3f} mm away"
    state = poll(sim.state, at_rest, what="TCP at rest")
    return {
        "peaks": json.loads(sim.sim("peaks")),
        "final": state,
        "sim_overrun_ticks": state["overrun_ticks"] - before["overrun_ticks"],
        "loop_overruns": loop.stats.overruns - overruns0,
    }


def _within(peaks: dict, lim) -> bool:
    return (
        peaks["peak_speed_m_s"] <= lim.max_speed_m_s * SPEED_TOL
        and peaks["peak_accel_m_s2"] <= lim.max_accel_m_s2 * ACCEL_TOL
    )


def test_20mm_cartesian_move_arrives_within_the_limits(shared_sim, config_for):
    """Every move must arrive and its commanded path must respect the limits exactly.  The
    simulator's sampled peaks must be within the stated tolerance on at least one of
    MAX_ATTEMPTS moves: a Python simulator on the loaded shared 2-core machine sometimes loses
    real time (its physics thread stalls and integrates several ticks at once, or the loop misses
    a cycle), which shows up as a spike that no arm would make.  A systematic violation (e.g.
    per-axis instead of Cartesian limits, +73 % on this diagonal) fails every attempt; the
    disturbance of each attempt (simulator overrun ticks, loop overruns) is in the message."""
    cfg = config_for(shared_sim, limits=LIMITS)
    lim = cfg.limits
    with connected_loop(cfg, record_cycles=20000) as (arm, loop):
        attempts = []
        for k in range(MAX_ATTEMPTS):
            start = loop.state.tcp_pose.copy()
            goal = start.copy()
            # diagonal (norms, not per-axis limits), back and forth
            goal[:3] += (-1) ** k * np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0) * 0.020
            c0 = loop.stats.cycles
            m = _move_and_measure(shared_sim, loop, goal)
            records = loop.call(lambda: list(loop.records))  # copied in the loop thread, which appends
            m["records"] = [r for r in records if r.cycle >= c0 and r.target is not None]
            m["start"], m["goal"] = start, goal
            attempts.append(m)
            assert distance_mm(m["final"]["tcp_pose"], goal) < ARRIVAL_MM
            if _within(m["peaks"], lim):
                break
        stops = list(loop.stats.stops)
    assert not stops
    # the commanded path of every attempt: one Ruckig step per executed cycle, within the limits
    for m in attempts:
        targets = np.array([r.target[:3] for r in m["records"]])
        v = np.linalg.norm(np.diff(targets, axis=0), axis=1) / loop.period_s
        a = np.linalg.norm(np.diff(np.diff(targets, axis=0), axis=0), axis=1) / loop.period_s**2
        assert v.max() <= lim.max_speed_m_s * (1 + 1e-6)
        assert a.max() <= lim.max_accel_m_s2 * (1 + 1e-6)
        u = (m["goal"][:3] - m["start"][:3]) / np.linalg.norm(m["goal"][:3] - m["start"][:3])
        rel = targets - m["start"][:3]
        assert np.linalg.norm(rel - np.outer(rel @ u, u), axis=1).max() < 1e-6  # straight (1 um)
    summary = [(m["sim_overrun_ticks"], m["loop_overruns"], m["peaks"]) for m in attempts]
    assert _within(attempts[-1]["peaks"], lim), f"(sim overrun ticks, loop overruns, peaks): {summary}"
    assert attempts[-1]["peaks"]["peak_speed_m_s"] > 0.9 * lim.max_speed_m_s  # it did reach the speed limit


def test_stop_mid_motion_halts_within_the_braking_distance(shared_sim, config_for):
    decel = 0.5  # m/s^2: low, so the braking distance (2.5 mm at 0.05 m/s) dominates the margin
    cfg = config_for(shared_sim, limits=LIMITS, stop={"deceleration_m_s2": decel})
    seen: dict = {}

    def stop_at_cruise(lp, state, now):
        if not seen and lp.moving and _speed(state) > 0.98 * LIMITS["max_speed_m_s"]:
            seen.update(pose=state.tcp_pose.copy(), speed=_speed(state), cycle=lp.stats.cycles)
            lp.request_stop("operator_stop", "test: stop mid-motion")  # halts in this very cycle

    with connected_loop(cfg) as (arm, loop):
        goal = loop.state.tcp_pose.copy()
        goal[1] += 0.060
        loop.call(lambda: loop.hooks.append(stop_at_cruise))
        loop.call(lambda: loop.move_to(goal))
        assert loop.wait_until(lambda lp: lp.halted, CONDITION_TIMEOUT_S)
        state = poll(shared_sim.state, halted_at_rest, what="TCP at rest after the stop")
        stop = loop.stats.stops[0]
        n_servo = state["servo_commands"]
        after = wait_sim_time(shared_sim, 0.2)
        moving_after = loop.moving
    assert stop.code == "operator_stop" and stop.cycle == seen["cycle"]  # sent in the cycle it was seen
    v = seen["speed"]
    travelled_m = distance_mm(state["tcp_pose"], seen["pose"]) / 1000.0
    braking_m = v * v / (2 * decel)
    one_cycle_m = v * loop.period_s
    # margin: the state the loop saw is up to a few output periods old and the servoStop takes a
    # few ms to reach the controller; 10 ms of travel at v covers that on a loaded machine
    margin_m = v * 0.010
    assert travelled_m <= braking_m + one_cycle_m + margin_m, (travelled_m, braking_m)
    # and it braked at the configured deceleration, not harder (at least 80 % of v^2/2a)
    assert travelled_m >= 0.8 * braking_m, (travelled_m, braking_m)
    assert distance_mm(state["tcp_pose"], goal) > 20.0  # far from the goal: it really stopped
    # nothing moves afterwards
    assert after["servo_commands"] == n_servo
    assert distance_mm(after["tcp_pose"], state["tcp_pose"]) < NO_MOTION_MM
    assert not moving_after


def test_deposit_pulse_reaches_the_digital_output(shared_sim, config_for):
    cfg = config_for(shared_sim)
    out, pulse_s = cfg.arm.deposit_digital_output, 0.1
    bit = 1 << out
    before = json.loads(shared_sim.sim("io-log"))
    with connected_loop(cfg) as (arm, loop):
        loop.call(lambda: loop.pulse_output(out, pulse_s))
        assert loop.wait_until(
            lambda lp: lp.state.digital_out & bit, CONDITION_TIMEOUT_S
        )  # read back over RTDE
        assert loop.wait_until(
            lambda lp: not lp.pulses_pending and not lp.state.digital_out & bit, CONDITION_TIMEOUT_S
        )
    log = json.loads(shared_sim.sim("io-log"))[len(before) :]
    assert [(o, level) for _, o, level in log] == [(out, True), (out, False)]
    (t_high, _, _), (t_low, _, _) = log
    assert t_low > t_high
