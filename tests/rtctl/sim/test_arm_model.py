"""The simulated arm (pure physics): servoL lag, stops, controller limits, moveL, teach mode, joints."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import load_config
from rtctl.sim import kinematics
from rtctl.sim.arm_model import ArmModel, Mode

DT_S = 0.002
REAL_ARM_LAG_TOL_S = 0.002  # s, against the 34 ms measured on a real arm
LAG_MODEL_TOL_S = 0.003  # s, against lookahead + 1/bandwidth
EXACT_M = 1e-12  # positions where the model lands exactly, m: round-off only
ROUND_OFF_M = 1e-9  # positions summed over many steps, m
IK_TOL = 1e-9  # FK of the IK's joints against the TCP: m for positions, rad for the rotation vector


def _arm(**kw) -> ArmModel:
    s = load_config().simulator
    args = dict(
        home_q=np.array(s.home_q_rad),
        max_tcp_speed_m_s=s.max_tcp_speed_m_s,
        max_tcp_accel_m_s2=s.max_tcp_accel_m_s2,
        bandwidth_per_gain=s.servo_gain_bandwidth_per_gain_1_s,
    )
    args.update(kw)
    return ArmModel(**args)


class Clock:
    def __init__(self):
        self.t = 0.0

    def step(self, arm: ArmModel, n: int = 1) -> str | None:
        reason = None
        for _ in range(n):
            self.t += DT_S
            reason = arm.step(DT_S, self.t) or reason
        return reason


def _ramp_lag_s(lookahead_s: float, gain: float, speed_m_s: float = 0.05) -> float:
    """Steady-state lag (s) of the TCP behind a servoL ramp along x."""
    arm, clock = _arm(), Clock()
    start = arm.pose.copy()
    seconds = 10 * lookahead_s + 0.1  # long enough for the filters to settle (error < 1e-4 of the lag)
    for k in range(1, int(seconds / DT_S) + 1):
        target = start.copy()
        target[0] += speed_m_s * k * DT_S
        arm.servo(target, lookahead_s=lookahead_s, gain=gain)
        assert clock.step(arm) is None
    return float(target[0] - arm.pos[0]) / speed_m_s


def test_servo_lag_matches_the_real_arm_figure():
    # lookahead 0.03 s, gain 300: about 34 ms of lag measured on a real e-series arm
    assert _ramp_lag_s(0.03, 300.0) == pytest.approx(0.034, abs=REAL_ARM_LAG_TOL_S)


def test_servo_lag_grows_with_lookahead():
    lags = [_ramp_lag_s(la, 300.0) for la in (0.03, 0.1, 0.2)]
    assert all(b > a + 0.02 for a, b in zip(lags, lags[1:], strict=False)), lags
    # roughly lookahead + 1/bandwidth (bandwidth = gain * 0.8 1/s), within 3 ms
    for la, lag in zip((0.03, 0.1, 0.2), lags, strict=False):
        assert lag == pytest.approx(la + 1.0 / (300.0 * 0.8), abs=LAG_MODEL_TOL_S)


def test_servo_lag_shrinks_with_gain():
    lags = [_ramp_lag_s(0.03, g) for g in (100.0, 300.0, 1000.0, 2000.0)]
    assert all(b < a for a, b in zip(lags, lags[1:], strict=False)), lags
    assert lags[0] - lags[-1] > 0.008  # 1/80 - 1/1600 s = 11.9 ms of tracker lag removed


@pytest.mark.parametrize("v_m_s,decel_m_s2", [(0.1, 2.0), (0.2, 0.5), (0.05, 10.0)])
def test_stop_distance_is_v_squared_over_2a(v_m_s, decel_m_s2):
    arm, clock = _arm(), Clock()
    arm.speed([v_m_s, 0, 0, 0, 0, 0], accel_m_s2=1.0)
    clock.step(arm, int((v_m_s / 1.0 + 0.1) / DT_S))
    assert np.linalg.norm(arm.vel) == pytest.approx(v_m_s, rel=1e-9)
    p0, v0 = arm.pos.copy(), float(np.linalg.norm(arm.vel))
    arm.stop(decel_m_s2)
    assert arm.mode is Mode.STOPPING
    n = 0
    while arm.mode is Mode.STOPPING:
        assert clock.step(arm) is None
        n += 1
        assert n < 10_000
    assert arm.mode is Mode.IDLE and arm.at_rest
    dist = float(np.linalg.norm(arm.pos - p0))
    # trapezoidal integration of a linear ramp is exact up to the last partial step (v*dt/2)
    assert dist == pytest.approx(v0 * v0 / (2 * decel_m_s2), abs=v0 * DT_S / 2 + ROUND_OFF_M)  # m
    # and the stop took v/a
    assert n * DT_S == pytest.approx(v0 / decel_m_s2, abs=DT_S)  # s: one physics step


def test_servo_jump_is_a_protective_stop():
    arm, clock = _arm(), Clock()
    clock.step(arm, 20)
    target = arm.pose.copy()
    target[0] += 0.05  # 50 mm in one servoL
    arm.servo(target, lookahead_s=0.03, gain=300.0)
    reason = None
    for _ in range(100):
        reason = clock.step(arm)
        if reason:
            break
    assert reason is not None and "above the controller limit" in reason
    assert arm.mode is Mode.HALTED and arm.halted and arm.halt_reason == reason
    assert arm.at_rest
    # a halted arm ignores further commands until released
    held = arm.pos.copy()
    arm.servo(target, 0.03, 300.0)
    arm.speed([0.1, 0, 0, 0, 0, 0], 1.0)
    arm.move_linear(target, 0.1, 1.0)
    clock.step(arm, 50)
    np.testing.assert_array_equal(arm.pos, held)
    arm.release()
    assert arm.mode is Mode.IDLE and arm.halt_reason == ""


def test_speed_above_the_controller_limit_is_a_protective_stop_and_below_is_not():
    slow_arm, clock = _arm(max_tcp_speed_m_s=0.2, max_tcp_accel_m_s2=100.0), Clock()
    slow_arm.speed([0.19, 0, 0, 0, 0, 0], accel_m_s2=5.0)
    assert clock.step(slow_arm, 200) is None
    fast_arm, clock = _arm(max_tcp_speed_m_s=0.2, max_tcp_accel_m_s2=100.0), Clock()
    fast_arm.speed([0.25, 0, 0, 0, 0, 0], accel_m_s2=5.0)
    reason = clock.step(fast_arm, 200)
    assert reason is not None and "TCP speed" in reason and "0.2 m/s" in reason
    assert fast_arm.halted


def test_acceleration_above_the_controller_limit_is_a_protective_stop():
    arm, clock = _arm(max_tcp_accel_m_s2=1.0), Clock()
    arm.speed([0.1, 0, 0, 0, 0, 0], accel_m_s2=3.0)  # 3 m/s^2 against a 1 m/s^2 controller limit
    reason = clock.step(arm, 100)
    assert reason is not None and "TCP acceleration" in reason
    assert "arm SPEED" in reason and "speeds" in reason  # the mode and the windows that tripped it
    assert arm.halted


def test_move_linear_arrives_on_a_straight_line_at_the_requested_speed():
    arm, clock = _arm(), Clock()
    start = arm.pose.copy()
    goal = start.copy()
    goal[:3] += [0.03, -0.02, 0.01]
    duration = arm.move_linear(goal, 0.1, 1.0)
    d = float(np.linalg.norm(goal[:3] - start[:3]))
    assert duration == pytest.approx(d / 0.1 + 0.1 / 1.0)  # trapezoid: cruise + one ramp
    u = (goal[:3] - start[:3]) / d
    peak = 0.0
    while not arm.move_done:
        assert clock.step(arm) is None
        rel = arm.pos - start[:3]
        assert np.linalg.norm(rel - (rel @ u) * u) < 1e-12
        peak = max(peak, float(np.linalg.norm(arm.vel)))
    np.testing.assert_allclose(arm.pos, goal[:3], atol=EXACT_M)
    assert peak == pytest.approx(0.1, rel=1e-6)


def test_teach_mode_follows_the_guiding_hand_and_ignores_motion_commands():
    arm, clock = _arm(), Clock()
    start = arm.pos.copy()
    assert arm.guide_to(start + [0.01, 0, 0]) is False  # not in teach mode
    arm.teach(True)
    assert arm.mode is Mode.TEACH
    goal = start + [0.01, 0.0, 0.005]
    assert arm.guide_to(goal) is True
    servo_target = arm.pose.copy()
    servo_target[0] -= 0.01
    arm.servo(servo_target, 0.03, 300.0)  # ignored while hand-guided
    assert arm.mode is Mode.TEACH
    speed = getattr(arm, "teach_speed_m_s", 0.05)  # the scripted hand's speed (m/s)
    half = int(0.5 * float(np.linalg.norm(goal - start)) / (speed * DT_S))
    clock.step(arm, half)  # half way there at the hand's speed
    assert np.linalg.norm(arm.pos - start) == pytest.approx(half * speed * DT_S, abs=ROUND_OFF_M)
    assert clock.step(arm, 200) is None  # hand guiding never trips the controller limits
    np.testing.assert_allclose(arm.pos, goal, atol=EXACT_M)
    arm.teach(False)
    assert arm.mode is Mode.IDLE


def test_joints_follow_the_tcp_through_ur5e_kinematics():
    arm, clock = _arm(), Clock()
    goal = arm.pose.copy()
    goal[:3] += [0.05, 0.03, -0.04]
    arm.move_linear(goal, 0.1, 1.0)
    while not arm.move_done:
        clock.step(arm)
    clock.step(arm, 20)  # one IK step per tick: converged within a few ticks of rest
    t = kinematics.forward(arm.q)
    np.testing.assert_allclose(t[:3, 3], arm.pos, atol=IK_TOL)
    np.testing.assert_allclose(kinematics.pose_from_matrix(t)[3:], arm.pose[3:], atol=IK_TOL)


def test_leaving_teach_mode_right_after_a_hand_guided_stop_is_no_protective_stop():
    """The hand stops the TCP at 0.25 m/s within a tick (a 12 m/s^2 windowed estimate, ignored in teach
    mode); leaving teach mode at once must not trip the 10 m/s^2 limit on that old estimate once the
    cleared history has its first window (this once stopped `rtctl demo` 17 ms after stopScript)."""
    arm, clock = _arm(max_tcp_accel_m_s2=10.0), Clock()
    arm.teach_speed_m_s = 0.25
    arm.teach(True)
    assert arm.guide_to(arm.pos + np.array([0.02, 0.0, 0.0]))
    clock.step(arm, 50)  # 0.1 s: 80 ms at 0.25 m/s, then 20 ms at rest on the goal
    assert arm.at_rest and arm.accel_window_m_s2 > 10.0  # the estimate of the guided stop is high
    arm.teach(False)
    assert clock.step(arm, 50) is None  # 100 ms at rest: both windows fill, no stop
    assert not arm.halted and arm.accel_window_m_s2 == 0.0
