"""Pure motion pieces of the control loop: a Cartesian Ruckig trajectory and the limit check.

No I/O and no clock: the loop calls :meth:`CartesianTrajectory.step` once per
control cycle and :func:`check_servo_target` on what it is about to send.

Orientation is planned as a rotation vector relative to the orientation at the
moment the goal was set, so the three rotational degrees of freedom are nearly
geodesic for the moderate rotations of a needle approach.  Per-axis Ruckig
limits are scaled by the direction of the remaining move, so that a straight
move from rest (Ruckig phase synchronisation keeps it straight) respects the
configured *Cartesian* speed, acceleration and jerk norms rather than per-axis
ones (which would allow sqrt(3) times more on a diagonal).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
import ruckig
from scipy.spatial.transform import Rotation

from .rotations import compose_rotvec

# per-axis limits never drop below this fraction of the norm limit: Ruckig needs
# positive limits, and a small cross-axis allowance lets a retarget mid-motion brake
_AXIS_FLOOR = 0.02


def _snap(x: float, eps: float) -> float:
    return 0.0 if abs(x) < eps else float(x)


def _avoid_profile_boundaries(inp, period_s: float) -> None:
    """Lower ``inp.max_jerk`` by a hair when Ruckig cannot plan the exact limits.

    ruckig 0.19 raises "error in step 1" for a profile that falls on a case boundary, e.g. a
    10 mm single-axis move at 0.5 m/s^2 and 5 m/s^3 (distance = 2 a^3 / j^2: 676 of 802 such
    moves failed with the shipped limits).  A relative 1e-6 less jerk moves off the boundary;
    limits only ever go down.
    """
    jerk = list(inp.max_jerk)
    for scale in (1.0, 1.0 - 1e-6, 1.0 - 1e-4, 1.0 - 1e-2):
        inp.max_jerk = [j * scale for j in jerk]
        try:
            ruckig.Ruckig(6, period_s).calculate(inp, ruckig.Trajectory(6))
            return
        except ruckig.RuckigError:
            continue
    inp.max_jerk = jerk  # not a boundary problem: step() reports the error


def _quat_of(rot: Rotation) -> tuple[float, float, float, float]:
    x, y, z, w = (float(c) for c in rot.as_quat())  # scipy order is (x, y, z, w)
    return (w, x, y, z)


class StepStatus(enum.Enum):
    IDLE = "idle"  # no goal: hold
    WORKING = "working"
    FINISHED = "finished"
    ERROR = "error"


def validate_limits(limits, period_s: float) -> None:
    """Raise ValueError if Ruckig refuses the configured limits (called when config loads)."""
    otg = ruckig.Ruckig(6, period_s)
    inp = ruckig.InputParameter(6)
    inp.current_position = [0.0] * 6
    inp.target_position = [0.01, 0.0, 0.0, 0.01, 0.0, 0.0]
    inp.max_velocity = [limits.max_speed_m_s] * 3 + [limits.max_rot_speed_rad_s] * 3
    inp.max_acceleration = [limits.max_accel_m_s2] * 3 + [limits.max_rot_accel_rad_s2] * 3
    inp.max_jerk = [limits.max_jerk_m_s3] * 3 + [limits.max_rot_jerk_rad_s3] * 3
    out = ruckig.OutputParameter(6)
    try:
        res = otg.update(inp, out)
    # ruckig (0.19 here) raises ruckig.RuckigError, which is not a RuntimeError
    except (RuntimeError, ruckig.RuckigError) as exc:
        raise ValueError(f"Ruckig refuses the [limits]: {exc}") from None
    if res not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise ValueError(f"Ruckig refuses the [limits]: {res}")


@dataclass
class TrajectoryStep:
    pose: np.ndarray  # (6,) m, rad rotation vector
    velocity: np.ndarray  # (6,) m/s (translation) and rad/s of the planned coordinates
    status: StepStatus
    detail: str = ""


class CartesianTrajectory:
    """Jerk-limited Cartesian trajectory of the TCP, one Ruckig step per control cycle.

    Parameters
    ----------
    limits : rtctl.config.LimitSettings
    period_s : float
        control period (s).
    """

    def __init__(self, limits, period_s: float):
        self.limits = limits
        self.period_s = float(period_s)
        self._otg = ruckig.Ruckig(6, self.period_s)
        self._inp = ruckig.InputParameter(6)
        self._out = ruckig.OutputParameter(6)
        self._inp.synchronization = ruckig.Synchronization.Phase
        self._ref_rot = Rotation.identity()
        self._ref_quat = (1.0, 0.0, 0.0, 0.0)
        self._zero_length = False
        self._goal: np.ndarray | None = None
        self._pose = np.zeros(6)
        self.active = False

    def reset(self, pose) -> None:
        """Start at rest at ``pose`` (6,) with no goal (after a stop or at connect)."""
        pose = np.asarray(pose, dtype=float)
        self._ref_rot = Rotation.from_rotvec(pose[3:])
        self._ref_quat = _quat_of(self._ref_rot)
        self._inp.current_position = list(pose[:3]) + [0.0, 0.0, 0.0]
        self._inp.current_velocity = [0.0] * 6
        self._inp.current_acceleration = [0.0] * 6
        self._pose = pose.copy()
        self._goal = None
        self.active = False

    @property
    def pose(self) -> np.ndarray:
        """The last commanded pose (6,)."""
        return self._pose.copy()

    @property
    def goal(self) -> np.ndarray | None:
        return None if self._goal is None else self._goal.copy()

    def set_goal(self, goal_pose, max_speed_m_s: float | None = None) -> None:
        """Plan from the current commanded state (position, velocity, acceleration) to ``goal_pose`` at rest.

        ``max_speed_m_s`` lowers the translation speed limit for this motion
        (e.g. the needle insertion speed); it never raises it above [limits].
        """
        goal = np.asarray(goal_pose, dtype=float)
        if goal.shape != (6,) or not np.all(np.isfinite(goal)):
            raise ValueError(f"goal pose must be 6 finite numbers (m, rad), got {goal_pose!r}")
        inp = self._inp
        # re-anchor orientation coordinates at the current commanded orientation
        cur_rot = Rotation.from_rotvec(self._pose[3:])
        rv_vel = list(inp.current_velocity)[3:]
        rv_acc = list(inp.current_acceleration)[3:]
        self._ref_rot = cur_rot
        self._ref_quat = _quat_of(cur_rot)
        target_rv = (Rotation.from_rotvec(goal[3:]) * cur_rot.inv()).as_rotvec()
        # numerical dust (1e-16 velocities, sub-nanometre distances) makes Ruckig's phase
        # synchronisation fail ("error in step 2"): snap it to exact zeros / exact targets
        cur_v = [_snap(v, 1e-9) for v in list(inp.current_velocity)[:3] + rv_vel]
        cur_a = [_snap(a, 1e-9) for a in list(inp.current_acceleration)[:3] + rv_acc]
        cur_p = list(self._pose[:3]) + [0.0, 0.0, 0.0]
        tgt_p = list(goal[:3]) + list(target_rv)
        tgt_p = [c if abs(t - c) < 1e-9 else t for c, t in zip(cur_p, tgt_p, strict=True)]
        inp.current_position = cur_p
        inp.current_velocity = cur_v
        inp.current_acceleration = cur_a
        inp.target_position = tgt_p
        inp.target_velocity = [0.0] * 6
        inp.target_acceleration = [0.0] * 6
        lim = self.limits
        at_rest = max(abs(v) for v in list(inp.current_velocity) + list(inp.current_acceleration)) < 1e-9
        if at_rest:
            # from rest, phase synchronisation keeps the path straight: scale the per-axis limits
            # by the direction so that the Cartesian norms are exactly the configured ones
            d_pos = goal[:3] - self._pose[:3]
            u = np.abs(d_pos) / (np.linalg.norm(d_pos) or 1.0)
            w = np.abs(target_rv) / (np.linalg.norm(target_rv) or 1.0)
            u = np.maximum(u, _AXIS_FLOOR)
            w = np.maximum(w, _AXIS_FLOOR)
        else:
            # a retarget while moving: the path bends, so use the box inscribed in the limit
            # sphere on every axis (norm <= limit) -- direction-scaled limits would leave an axis
            # that must brake with only the floor's deceleration, i.e. a long overshoot
            u = np.full(3, 1.0 / math.sqrt(3.0))
            w = np.full(3, 1.0 / math.sqrt(3.0))
        v_max = lim.max_speed_m_s if max_speed_m_s is None else min(float(max_speed_m_s), lim.max_speed_m_s)
        if not v_max > 0:
            raise ValueError(f"max_speed_m_s must be > 0, got {max_speed_m_s}")
        inp.max_velocity = list(v_max * u) + list(lim.max_rot_speed_rad_s * w)
        inp.max_acceleration = list(lim.max_accel_m_s2 * u) + list(lim.max_rot_accel_rad_s2 * w)
        inp.max_jerk = list(lim.max_jerk_m_s3 * u) + list(lim.max_rot_jerk_rad_s3 * w)
        _avoid_profile_boundaries(inp, self.period_s)
        self._goal = goal.copy()
        self.active = True
        self._zero_length = all(v == 0.0 for v in cur_v + cur_a) and tgt_p == cur_p

    def step(self) -> TrajectoryStep:
        """Advance one control period; the pose to command this cycle."""
        if not self.active:
            return TrajectoryStep(self._pose.copy(), np.zeros(6), StepStatus.IDLE)
        if self._zero_length:  # already there (within 1 nm / 1 nrad): nothing to plan
            self.active = False
            return TrajectoryStep(self._pose.copy(), np.zeros(6), StepStatus.FINISHED)
        try:
            res = self._otg.update(self._inp, self._out)
        except (RuntimeError, ruckig.RuckigError) as exc:  # RuckigError is not a RuntimeError
            self.active = False
            return TrajectoryStep(self._pose.copy(), np.zeros(6), StepStatus.ERROR, f"Ruckig: {exc}")
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            self.active = False
            return TrajectoryStep(self._pose.copy(), np.zeros(6), StepStatus.ERROR, f"Ruckig result {res}")
        p = self._out.new_position
        v = np.asarray(self._out.new_velocity, dtype=float)
        self._pose = np.array([p[0], p[1], p[2], *compose_rotvec((p[3], p[4], p[5]), self._ref_quat)])
        self._out.pass_to_input(self._inp)
        if res == ruckig.Result.Finished:
            self.active = False
            return TrajectoryStep(self._pose.copy(), np.zeros(6), StepStatus.FINISHED)
        return TrajectoryStep(self._pose.copy(), v, StepStatus.WORKING)


def check_servo_target(target, last_target, workspace, max_step_m: float) -> str | None:
    """Why ``target`` must not be sent (a sentence), or None when it is fine.

    target, last_target : (6,) m, rad; workspace : rtctl.config.WorkspaceSettings.
    """
    # plain float arithmetic: this runs every cycle (numpy's per-call overhead is larger than the work)
    try:
        t = [float(v) for v in target]
    except (TypeError, ValueError):
        return f"servo target is not 6 numbers: {target!r}"
    if len(t) != 6 or not all(math.isfinite(v) for v in t):
        return f"servo target is not 6 finite numbers: {target!r}"
    w = workspace
    inside = (
        w.x_min_m <= t[0] <= w.x_max_m and w.y_min_m <= t[1] <= w.y_max_m and w.z_min_m <= t[2] <= w.z_max_m
    )
    if not inside:
        return (
            f"servo target ({t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}) m is outside the workspace box "
            f"x [{w.x_min_m}, {w.x_max_m}] y [{w.y_min_m}, {w.y_max_m}] z [{w.z_min_m}, {w.z_max_m}] m"
        )
    if last_target is not None:
        step = math.sqrt(sum((t[i] - float(last_target[i])) ** 2 for i in range(3)))
        if step > max_step_m:
            return f"servo target jumps {step * 1000:.2f} mm in one cycle (limit {max_step_m * 1000:.2f} mm)"
    return None


def rotation_angle_rad(pose_a, pose_b) -> float:
    """Angle (rad) between the orientations of two poses."""
    ra = Rotation.from_rotvec(np.asarray(pose_a)[3:6])
    rb = Rotation.from_rotvec(np.asarray(pose_b)[3:6])
    return float(np.linalg.norm((rb * ra.inv()).as_rotvec()))


def offset_pose(pose, dxyz_m) -> np.ndarray:
    """``pose`` translated by ``dxyz_m`` (3,) m in the base frame."""
    p = np.asarray(pose, dtype=float).copy()
    p[:3] += np.asarray(dxyz_m, dtype=float)
    return p


__all__ = [
    "CartesianTrajectory",
    "StepStatus",
    "TrajectoryStep",
    "check_servo_target",
    "offset_pose",
    "rotation_angle_rad",
    "validate_limits",
]
