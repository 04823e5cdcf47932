"""CartesianTrajectory (Ruckig, Cartesian norm limits), check_servo_target and validate_limits."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rtctl.config import LimitSettings, WorkspaceSettings, load_config
from rtctl.motion import (
    CartesianTrajectory,
    StepStatus,
    check_servo_target,
    offset_pose,
    rotation_angle_rad,
    validate_limits,
)

DT_S = 0.002
# the UR5e home TCP pose of the simulator (tool pointing down)
START = np.array([-0.4919, -0.1333, 0.4879, 2.2214, 2.2214, 0.0])
# finite differences of Ruckig's exact samples: relative slack for rounding only
LIMIT_RTOL = 1e-6
ARRIVE_EXACT = 1e-9  # the last sample against the goal: m for positions, rad for the rotation vector


@pytest.fixture
def limits() -> LimitSettings:
    # speed low enough that a 20 mm move reaches it (so the speed limit is exercised)
    return load_config(overrides={"limits": {"max_speed_m_s": 0.05}}).limits


def _run(traj: CartesianTrajectory, max_steps: int = 20000) -> tuple[np.ndarray, list]:
    """Step until the trajectory is no longer WORKING; returns the poses (n, 6) and the steps."""
    poses, steps = [], []
    for _ in range(max_steps):
        st = traj.step()
        poses.append(st.pose)
        steps.append(st)
        if st.status is not StepStatus.WORKING:
            break
    return np.array(poses), steps


def _speeds_accels(poses: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.vstack([start[:3], poses[:, :3]])
    v = np.diff(p, axis=0) / DT_S
    a = np.diff(v, axis=0) / DT_S
    return np.linalg.norm(v, axis=1), np.linalg.norm(a, axis=1)


DIRECTIONS = {
    "x": [1.0, 0.0, 0.0],
    "minus_z": [0.0, 0.0, -1.0],
    "diagonal": [1.0, 1.0, 1.0],
    "skew": [0.2, -0.7, 0.4],
}


@pytest.mark.parametrize("direction", DIRECTIONS.values(), ids=DIRECTIONS.keys())
def test_move_is_straight_arrives_and_respects_cartesian_norm_limits(limits, direction):
    d = np.asarray(direction) / np.linalg.norm(direction) * 0.020  # 20 mm
    goal = offset_pose(START, d)
    traj = CartesianTrajectory(limits, DT_S)
    traj.reset(START)
    traj.set_goal(goal)
    poses, steps = _run(traj)

    assert steps[-1].status is StepStatus.FINISHED
    np.testing.assert_allclose(poses[-1], goal, atol=ARRIVE_EXACT)  # arrives exactly
    assert not traj.active
    # straight: every sample on the segment start -> goal (within 1 nm)
    u = d / np.linalg.norm(d)
    rel = poses[:, :3] - START[:3]
    off_line = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)
    assert off_line.max() < 1e-9
    assert (rel @ u).min() > -1e-12 and (rel @ u).max() < 0.020 + 1e-12  # no overshoot
    # Cartesian norms (not per axis: a diagonal would allow sqrt(3) times more)
    speed, accel = _speeds_accels(poses, START)
    assert speed.max() <= limits.max_speed_m_s * (1 + LIMIT_RTOL)
    assert accel.max() <= limits.max_accel_m_s2 * (1 + LIMIT_RTOL)
    # the limits are actually reached (so the check above is not vacuous): within 1 %
    assert speed.max() > 0.99 * limits.max_speed_m_s
    assert accel.max() > 0.99 * limits.max_accel_m_s2
    # the reported velocity agrees with the motion
    reported = max(float(np.linalg.norm(s.velocity[:3])) for s in steps)
    assert reported <= limits.max_speed_m_s * (1 + LIMIT_RTOL)


def test_jerk_limit_is_respected(limits):
    traj = CartesianTrajectory(limits, DT_S)
    traj.reset(START)
    traj.set_goal(offset_pose(START, [0.01, 0.01, 0.0]))
    poses, _ = _run(traj)
    p = np.vstack([START[:3], START[:3], START[:3], poses[:, :3]])
    jerk = np.linalg.norm(np.diff(p, n=3, axis=0), axis=1) / DT_S**3
    assert jerk.max() <= limits.max_jerk_m_s3 * (1 + LIMIT_RTOL)


def test_rotation_respects_rotational_limits_and_arrives(limits):
    goal_rot = Rotation.from_rotvec([0.0, 0.3, 0.1]) * Rotation.from_rotvec(START[3:])
    goal = np.concatenate([START[:3] + [0.0, 0.005, 0.0], goal_rot.as_rotvec()])
    traj = CartesianTrajectory(limits, DT_S)
    traj.reset(START)
    traj.set_goal(goal)
    poses, steps = _run(traj)
    assert steps[-1].status is StepStatus.FINISHED
    assert rotation_angle_rad(poses[-1], goal) < 1e-9
    np.testing.assert_allclose(poses[-1][:3], goal[:3], atol=ARRIVE_EXACT)
    prev = np.vstack([START, poses[:-1]])
    w = np.array([rotation_angle_rad(a, b) for a, b in zip(prev, poses, strict=False)]) / DT_S
    assert w.max() <= limits.max_rot_speed_rad_s * (1 + LIMIT_RTOL)
    assert w.max() > 0.5 * limits.max_rot_speed_rad_s  # the rotation actually moved at speed


def test_retarget_mid_motion_is_continuous_and_within_limits(limits):
    traj = CartesianTrajectory(limits, DT_S)
    traj.reset(START)
    traj.set_goal(offset_pose(START, [0.04, 0.0, 0.0]))
    first = [traj.step().pose for _ in range(300)]  # at cruise speed by now
    goal2 = offset_pose(START, [0.0, 0.02, 0.0])  # sideways and back
    traj.set_goal(goal2)
    rest, steps = _run(traj)
    poses = np.vstack([np.array(first), rest])
    speed, accel = _speeds_accels(poses, START)
    assert speed.max() <= limits.max_speed_m_s * (1 + LIMIT_RTOL)
    assert accel.max() <= limits.max_accel_m_s2 * (1 + LIMIT_RTOL)
    assert steps[-1].status is StepStatus.FINISHED
    np.testing.assert_allclose(poses[-1], goal2, atol=ARRIVE_EXACT)


def test_idle_trajectory_holds_the_reset_pose(limits):
    traj = CartesianTrajectory(limits, DT_S)
    traj.reset(START)
    st = traj.step()
    assert st.status is StepStatus.IDLE
    np.testing.assert_array_equal(st.pose, START)
    assert traj.goal is None


@pytest.mark.parametrize("bad", [[0.0] * 5, [float("nan")] + [0.0] * 5, [float("inf")] * 6])
def test_set_goal_refuses_bad_poses_and_changes_nothing(limits, bad):
    traj = CartesianTrajectory(limits, DT_S)
    traj.reset(START)
    with pytest.raises(ValueError, match="6 finite numbers"):
        traj.set_goal(bad)
    assert not traj.active and traj.goal is None


# ---------------------------------------------------------------- check_servo_target


@pytest.fixture
def workspace() -> WorkspaceSettings:
    return load_config().workspace


def test_fine_target_passes(workspace):
    assert check_servo_target(offset_pose(START, [0.001, 0, 0]), START, workspace, 0.002) is None
    assert check_servo_target(START, None, workspace, 0.002) is None


@pytest.mark.parametrize(
    "bad",
    [
        [float("nan"), -0.13, 0.49, 0.0, 3.14, 0.0],
        [-0.49, -0.13, 0.49, float("inf"), 3.14, 0.0],
        [-0.49, -0.13, 0.49],
        ["a", 0, 0, 0, 0, 0],
    ],
)
def test_non_finite_or_malformed_target_is_refused(workspace, bad):
    why = check_servo_target(bad, START, workspace, 0.002)
    assert why is not None and "servo target is not 6" in why


@pytest.mark.parametrize("xyz", [[0.9, 0.0, 0.3], [0.0, -0.85, 0.3], [0.0, 0.0, 0.01], [0.0, 0.0, 1.0]])
def test_target_outside_workspace_is_refused(workspace, xyz):
    target = np.concatenate([xyz, START[3:]])
    why = check_servo_target(target, None, workspace, 0.002)
    assert why is not None and "outside the workspace box" in why
    assert f"{xyz[0]:.4f}" in why  # names the offending target


def test_jump_larger_than_max_step_is_refused(workspace):
    why = check_servo_target(offset_pose(START, [0.0, 0.0021, 0.0]), START, workspace, 0.002)
    assert why is not None and "jumps 2.10 mm" in why and "limit 2.00 mm" in why
    assert check_servo_target(offset_pose(START, [0.0, 0.0019, 0.0]), START, workspace, 0.002) is None


# ---------------------------------------------------------------- validate_limits


def test_shipped_limits_validate():
    validate_limits(load_config().limits, DT_S)


def test_limits_ruckig_refuses_are_reported():
    bad = SimpleNamespace(
        max_speed_m_s=0.0,
        max_accel_m_s2=0.5,
        max_jerk_m_s3=5.0,
        max_rot_speed_rad_s=0.5,
        max_rot_accel_rad_s2=2.0,
        max_rot_jerk_rad_s3=math.nan,
    )
    with pytest.raises(ValueError, match="Ruckig refuses"):
        validate_limits(bad, DT_S)


def test_ruckig_exception_during_a_step_is_an_error_status_not_a_crash():
    """A Ruckig exception inside the 500 Hz loop must become StepStatus.ERROR (the loop then stops)."""
    bad = SimpleNamespace(
        max_speed_m_s=0.05,
        max_accel_m_s2=0.5,
        max_jerk_m_s3=math.nan,
        max_rot_speed_rad_s=0.5,
        max_rot_accel_rad_s2=2.0,
        max_rot_jerk_rad_s3=20.0,
    )
    traj = CartesianTrajectory(bad, DT_S)
    traj.reset(START)
    traj.set_goal(offset_pose(START, [0.01, 0.0, 0.0]))
    st = traj.step()
    assert st.status is StepStatus.ERROR and "Ruckig" in st.detail
    np.testing.assert_array_equal(st.pose, START)  # holds the last commanded pose
    assert not traj.active


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_10mm_moves_on_ruckig_profile_boundaries_plan_and_arrive(axis):
    """With the shipped limits (0.5 m/s^2, 5 m/s^3) 10 mm is exactly 2 a^3 / j^2, a Ruckig case
    boundary on which ruckig 0.19 raised "error in step 1" for most start positions."""
    limits = load_config().limits
    assert 2 * limits.max_accel_m_s2**3 / limits.max_jerk_m_s3**2 == pytest.approx(0.010)
    for start_coord in np.linspace(-0.45, 0.75, 13):
        start = START.copy()
        start[axis] = start_coord
        for d in (0.010, -0.010):
            goal = start.copy()
            goal[axis] += d
            traj = CartesianTrajectory(limits, DT_S)
            traj.reset(start)
            traj.set_goal(goal)
            poses, steps = _run(traj)
            assert steps[-1].status is StepStatus.FINISHED, (start_coord, d, steps[-1].detail[:80])
            np.testing.assert_allclose(poses[-1], goal, atol=ARRIVE_EXACT)
            speed, accel = _speeds_accels(poses, start)
            assert speed.max() <= limits.max_speed_m_s * (1 + LIMIT_RTOL)
            assert accel.max() <= limits.max_accel_m_s2 * (1 + LIMIT_RTOL)
