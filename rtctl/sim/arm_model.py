"""The simulated arm: Cartesian TCP dynamics of a UR e-series controller.

Pure: no sockets, no clock.  The controller calls the command methods and
:meth:`ArmModel.step` with explicit times.  What it models (and what not):

- servoL: the target passes a first-order filter with time constant
  ``lookahead_time`` (the lag grows with lookahead), then a proportional
  tracker with bandwidth ``gain * servo_gain_bandwidth_per_gain_1_s`` (the lag
  shrinks with gain).  With lookahead 0.03 s and gain 300 a ramp lags by about
  34 ms, as measured on a real e-series arm.
- moveL: a trapezoidal speed profile along the straight line, orientation
  slerped in proportion; speedL: accelerates toward the tool velocity;
  servoStop / speedStop / stopL: decelerate the current TCP velocity at the
  requested deceleration (distance v^2 / 2a).
- the controller's own limits: TCP speed and acceleration estimated over a
  20 ms window; exceeding ``max_tcp_speed_m_s`` or ``max_tcp_accel_m_s2`` is a
  protective stop (the arm halts, the program stops), as on the real arm.
  Each servoL is taken as one period-long segment (one per physics tick, a
  queue of at most 4), so the loaded test machine's arrival jitter does not
  turn into acceleration.
- teach (freedrive) mode: the TCP follows scripted hand-guided touches with
  the configured touch noise.
- joints: UR5e DH kinematics, two damped-least-squares steps every 4th tick
  (125 Hz; they are reported, the physics is Cartesian).
- not modelled: dynamics/torques, joint limits, self-collision, payload, force
  mode, blending.
"""

from __future__ import annotations

import enum
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from . import kinematics


class Mode(enum.Enum):
    IDLE = "idle"  # holding position
    SERVO = "servo"
    SPEED = "speed"
    MOVE = "move"
    STOPPING = "stopping"
    TEACH = "teach"
    HALTED = "halted"  # protective or emergency stop


def _rot_toward(current: Rotation, target: Rotation, fraction: float) -> Rotation:
    """Rotate ``current`` by ``fraction`` of the way to ``target`` (geodesic)."""
    delta = (target * current.inv()).as_rotvec()
    return Rotation.from_rotvec(delta * fraction) * current


@dataclass
class LinearMove:
    """A moveL in progress: trapezoidal profile on the path length."""

    start_pos: np.ndarray
    goal_pos: np.ndarray
    slerp: Slerp
    length_m: float
    speed_m_s: float
    accel_m_s2: float
    t_s: float = 0.0
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        v, a, d = self.speed_m_s, self.accel_m_s2, max(self.length_m, 1e-9)
        if v * v / a > d:  # triangular
            v = math.sqrt(d * a)
            self.speed_m_s = v
        self.duration_s = d / v + v / a

    def s_at(self, t: float) -> float:
        """Path length travelled after ``t`` seconds (m)."""
        v, a, d, T = self.speed_m_s, self.accel_m_s2, max(self.length_m, 1e-9), self.duration_s
        ta = v / a
        if t <= 0:
            return 0.0
        if t >= T:
            return d
        if t < ta:
            return 0.5 * a * t * t
        if t <= T - ta:
            return 0.5 * a * ta * ta + v * (t - ta)
        r = T - t
        return d - 0.5 * a * r * r


@dataclass
class ArmModel:
    """Simulated TCP of a UR5e (base frame, metres, rotation vectors)."""

    home_q: np.ndarray
    max_tcp_speed_m_s: float = 1.0
    max_tcp_accel_m_s2: float = 10.0
    bandwidth_per_gain: float = 0.8
    window_s: float = 0.020
    program_stop_decel_m_s2: float = 3.0
    teach_speed_m_s: float = 0.25  # scripted hand guiding speed

    mode: Mode = Mode.IDLE
    q: np.ndarray = field(init=False)
    qd: np.ndarray = field(init=False)
    pos: np.ndarray = field(init=False)
    rot: Rotation = field(init=False)
    vel: np.ndarray = field(init=False)
    angvel: np.ndarray = field(init=False)
    halt_reason: str = ""

    def __post_init__(self) -> None:
        self.home_q = np.asarray(self.home_q, dtype=float)
        self.reset(self.home_q)

    def reset(self, q) -> None:
        """Place the arm at joints ``q`` (rad), at rest."""
        self.q = np.asarray(q, dtype=float).copy()
        self.qd = np.zeros(6)
        t = kinematics.forward(self.q)
        self.pos = t[:3, 3].copy()
        self.rot = Rotation.from_matrix(t[:3, :3])
        self.vel = np.zeros(3)
        self.angvel = np.zeros(3)
        self.mode = Mode.IDLE
        self._history: deque = deque(maxlen=64)  # (time, pos) for windowed speed/accel
        self._servo_target_pos = self.pos.copy()
        self._servo_target_rot = self.rot
        self._servo_queue: deque = deque(maxlen=4)  # bounded: a burst never adds more than 3 ticks of lag
        self._filt_pos = self.pos.copy()
        self._filt_rot = self.rot
        self._lookahead_s = 0.1
        self._gain = 300.0
        self._speed_target = np.zeros(6)
        self._speed_accel = 0.5
        self._stop_decel = 1.0
        # one entry per braking to rest: where and how fast it began, where it ended (`sim braking`), so a
        # benchmark measures the stopping distance without polling the arm
        self.braking_log: deque = deque(maxlen=1000)
        self._move: LinearMove | None = None
        self._ik_phase = 0
        self._teach_goal: np.ndarray | None = None
        self.speed_window_m_s = 0.0
        self.accel_window_m_s2 = 0.0
        self.peak_speed_m_s = 0.0
        self.peak_accel_m_s2 = 0.0

    # ------------------------------------------------------------------ commands
    @property
    def pose(self) -> np.ndarray:
        """(6,) [x, y, z (m), rx, ry, rz (rad)]."""
        return np.concatenate([self.pos, self.rot.as_rotvec()])

    @property
    def halted(self) -> bool:
        return self.mode is Mode.HALTED

    def servo(self, pose, lookahead_s: float, gain: float) -> None:
        """servoL toward ``pose`` (6,)."""
        if self.halted or self.mode is Mode.TEACH:
            return
        if self.mode is not Mode.SERVO:
            # a new servo stream starts from where the arm is, not from a stale filter state
            self._filt_pos = self.pos.copy()
            self._filt_rot = self.rot
            self._servo_queue.clear()
            self.mode = Mode.SERVO
        # each servoL is one period-long segment of the target trajectory: the physics takes one
        # per tick, so arrival jitter of the command stream (a loaded test machine) does not
        # become acceleration, as on a controller fed by a real-time network
        self._servo_queue.append((np.asarray(pose[:3], dtype=float), Rotation.from_rotvec(pose[3:6])))
        self._lookahead_s = min(max(float(lookahead_s), 0.03), 0.2)
        self._gain = min(max(float(gain), 100.0), 2000.0)

    def speed(self, xd, accel_m_s2: float) -> None:
        """speedL: accelerate toward tool velocity ``xd`` (6,) m/s, rad/s."""
        if self.halted or self.mode is Mode.TEACH:
            return
        self.mode = Mode.SPEED
        self._speed_target = np.asarray(xd, dtype=float)
        self._speed_accel = max(float(accel_m_s2), 1e-3)

    def move_linear(self, pose, speed_m_s: float, accel_m_s2: float) -> float:
        """moveL to ``pose``; returns the planned duration (s)."""
        if self.halted or self.mode is Mode.TEACH:
            return 0.0
        goal = np.asarray(pose[:3], dtype=float)
        rots = Rotation.concatenate([self.rot, Rotation.from_rotvec(pose[3:6])])
        length = float(np.linalg.norm(goal - self.pos))
        angle = float(np.linalg.norm((rots[1] * rots[0].inv()).as_rotvec()))
        # orientation-only moves use the same profile on the angle (rad as "m")
        self._move = LinearMove(
            self.pos.copy(), goal, Slerp([0.0, 1.0], rots), max(length, angle * 0.1),
            max(float(speed_m_s), 1e-4), max(float(accel_m_s2), 1e-3),
        )
        self.mode = Mode.MOVE
        return self._move.duration_s

    def stop(self, decel_m_s2: float) -> None:
        """servoStop / speedStop / stopL: decelerate to rest at ``decel_m_s2``."""
        if self.halted or self.mode in (Mode.IDLE, Mode.TEACH):
            return
        self._stop_decel = max(float(decel_m_s2), 1e-3)
        if self.mode is not Mode.STOPPING:
            self.braking_log.append({
                "t_monotonic_s": time.monotonic(),
                "start_m": [float(v) for v in self.pos],
                "speed_m_s": float(np.linalg.norm(self.vel)),
                "decel_m_s2": self._stop_decel,
                "rest_m": None,
            })
        self.mode = Mode.STOPPING

    def protective_stop(self, reason: str) -> None:
        """Halt at once (the real arm stops within a few ms) and latch the reason."""
        self.vel = np.zeros(3)
        self.angvel = np.zeros(3)
        self.qd = np.zeros(6)
        self.mode = Mode.HALTED
        self.halt_reason = reason

    def release(self) -> None:
        """Leave the halted state (after unlock), at rest."""
        if self.halted:
            self.mode = Mode.IDLE
            self.halt_reason = ""
            self._history.clear()

    def teach(self, enabled: bool) -> None:
        """Enter or leave teach (freedrive) mode; only from rest."""
        if self.halted:
            return
        if enabled:
            self.vel = np.zeros(3)
            self.angvel = np.zeros(3)
            self.mode = Mode.TEACH
            self._teach_goal = None
        elif self.mode is Mode.TEACH:
            self.mode = Mode.IDLE
            # hand-guided motion is not the controller's: its start/stop must not count against the limits
            self._history.clear()

    def guide_to(self, pos_m) -> bool:
        """Hand-guide the TCP toward ``pos_m`` (only in teach mode); False if not in teach mode."""
        if self.mode is not Mode.TEACH:
            return False
        self._teach_goal = np.asarray(pos_m, dtype=float)
        return True

    @property
    def move_done(self) -> bool:
        return self.mode is not Mode.MOVE

    @property
    def at_rest(self) -> bool:
        return float(np.linalg.norm(self.vel)) < 1e-6 and float(np.linalg.norm(self.angvel)) < 1e-6

    # ------------------------------------------------------------------ dynamics
    def step(self, dt: float, now_s: float) -> str | None:
        """Advance ``dt`` seconds; returns a protective-stop reason when a limit tripped."""
        prev_pos, prev_rot = self.pos.copy(), self.rot
        mode = self.mode
        if mode is Mode.SERVO:
            if self._servo_queue:
                self._servo_target_pos, self._servo_target_rot = self._servo_queue.popleft()
            a_la = 1.0 - math.exp(-dt / self._lookahead_s)
            self._filt_pos = self._filt_pos + a_la * (self._servo_target_pos - self._filt_pos)
            self._filt_rot = _rot_toward(self._filt_rot, self._servo_target_rot, a_la)
            beta = 1.0 - math.exp(-self._gain * self.bandwidth_per_gain * dt)
            self.pos = self.pos + beta * (self._filt_pos - self.pos)
            self.rot = _rot_toward(self.rot, self._filt_rot, beta)
        elif mode is Mode.SPEED:
            cur = np.concatenate([self.vel, self.angvel])
            dv = self._speed_target - cur
            n = float(np.linalg.norm(dv[:3]))
            lim = self._speed_accel * dt
            if n > lim:
                dv = dv * (lim / n)
            cur = cur + dv
            self.pos = self.pos + cur[:3] * dt
            self.rot = Rotation.from_rotvec(cur[3:] * dt) * self.rot
        elif mode is Mode.MOVE and self._move is not None:
            mv = self._move
            mv.t_s += dt
            s = mv.s_at(mv.t_s) / max(mv.length_m, 1e-9)
            self.pos = mv.start_pos + s * (mv.goal_pos - mv.start_pos)
            self.rot = mv.slerp([min(max(s, 0.0), 1.0)])[0]
            if mv.t_s >= mv.duration_s:
                self.pos = mv.goal_pos.copy()
                self._move = None
                self.mode = Mode.IDLE
        elif mode is Mode.STOPPING:
            speed = float(np.linalg.norm(self.vel))
            new_speed = max(0.0, speed - self._stop_decel * dt)
            vel = self.vel * (new_speed / speed) if speed > 0 else self.vel
            w = float(np.linalg.norm(self.angvel))
            new_w = max(0.0, w - self._stop_decel * 4.0 * dt)
            angvel = self.angvel * (new_w / w) if w > 0 else self.angvel
            self.pos = self.pos + 0.5 * (self.vel + vel) * dt
            self.rot = Rotation.from_rotvec(0.5 * (self.angvel + angvel) * dt) * self.rot
            self.vel, self.angvel = vel, angvel
            if new_speed == 0.0 and new_w == 0.0:
                self.mode = Mode.IDLE
                if self.braking_log and self.braking_log[-1]["rest_m"] is None:
                    self.braking_log[-1]["rest_m"] = [float(v) for v in self.pos]
        elif mode is Mode.TEACH and self._teach_goal is not None:
            d = self._teach_goal - self.pos
            n = float(np.linalg.norm(d))
            step = self.teach_speed_m_s * dt
            self.pos = self._teach_goal.copy() if n <= step else self.pos + d * (step / n)
        if mode is not Mode.STOPPING and mode is not Mode.HALTED:
            self.vel = (self.pos - prev_pos) / dt
            self.angvel = (self.rot * prev_rot.inv()).as_rotvec() / dt
        if mode is Mode.HALTED:
            self.vel = np.zeros(3)
            self.angvel = np.zeros(3)
        # joints are reported, not used by the physics: one IK step every 4th tick (125 Hz) keeps
        # the simulator's CPU use down on a 2-core machine shared with the loop under test
        self._ik_phase = (self._ik_phase + 1) % 4
        if self._ik_phase == 0:
            q_new = kinematics.ik_step(self.q, self.pos, self.rot, iterations=2)
            self.qd = (q_new - self.q) / (4 * dt)
            self.q = q_new
        return self._check_limits(now_s, mode)

    def _check_limits(self, now_s: float, mode: Mode) -> str | None:
        self._history.append((now_s, self.pos.copy()))
        h = self._history
        # windowed estimates: speed over the last window, acceleration from two adjacent windows
        t0, p0 = h[-1]
        i1 = next((i for i in range(len(h) - 1, -1, -1) if t0 - h[i][0] >= self.window_s), None)
        if i1 is None:
            return None
        t1, p1 = h[i1]
        v_a = (p0 - p1) / (t0 - t1)
        self.speed_window_m_s = float(np.linalg.norm(v_a))
        i2 = next((i for i in range(i1, -1, -1) if t1 - h[i][0] >= self.window_s), None)
        if i2 is None:
            # no second window yet (the history was just cleared): no estimate, never the last one.
            # Keeping the last value once made a hand-guided stop in teach mode (12 m/s^2 windowed)
            # trip a protective stop 20 ms after leaving teach mode.
            self.accel_window_m_s2 = 0.0
            t2, v_b = t1, v_a
        else:
            t2, p2 = h[i2]
            v_b = (p1 - p2) / (t1 - t2)
            self.accel_window_m_s2 = float(np.linalg.norm(v_a - v_b) / (0.5 * (t0 - t2)))
        if mode in (Mode.HALTED, Mode.TEACH):
            return None
        self.peak_speed_m_s = max(self.peak_speed_m_s, self.speed_window_m_s)
        if mode is not Mode.STOPPING:
            self.peak_accel_m_s2 = max(self.peak_accel_m_s2, self.accel_window_m_s2)
        if self.speed_window_m_s > self.max_tcp_speed_m_s:
            reason = (f"TCP speed {self.speed_window_m_s:.3f} m/s above the controller limit "
                      f"{self.max_tcp_speed_m_s} m/s")
            self.protective_stop(reason)
            return reason
        if mode is not Mode.STOPPING and self.accel_window_m_s2 > self.max_tcp_accel_m_s2:
            reason = (
                f"TCP acceleration {self.accel_window_m_s2:.2f} m/s^2 above the controller limit "
                f"{self.max_tcp_accel_m_s2} m/s^2 (arm {mode.name}, "
                f"windows {[round(t, 4) for t in (t2, t1, t0)]} s, "
                f"speeds {np.round(v_b, 4).tolist()} -> {np.round(v_a, 4).tolist()} m/s)"
            )
            self.protective_stop(reason)
            return reason
        return None
