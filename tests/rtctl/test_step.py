"""The pure control step: target, correction and limit check with no arm, no clock and no loop."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import load_config
from rtctl.fake_arm import HOME_POSE
from rtctl.motion import CartesianTrajectory, offset_pose
from rtctl.protocol.codes import StopCode
from rtctl.step import control_step

PERIOD_S = 0.002  # 500 Hz
POSE_TOL_M = 1e-12  # float round-off of one addition, m


@pytest.fixture
def cfg():
    return load_config(overrides={"limits": {"max_speed_m_s": 0.05}})


def _trajectory(cfg, goal_offset_m) -> CartesianTrajectory:
    traj = CartesianTrajectory(cfg.limits, PERIOD_S)
    traj.reset(HOME_POSE)
    traj.set_goal(offset_pose(HOME_POSE, goal_offset_m))
    return traj


def test_a_step_adds_the_correction_to_the_trajectory_pose(cfg):
    plain, corrected = _trajectory(cfg, [0.01, 0, 0]), _trajectory(cfg, [0.01, 0, 0])
    corr_m = np.array([0.0, 0.0, 0.001])  # below the 2 mm per-step jump limit
    a = control_step(plain, None, HOME_POSE, cfg.workspace, cfg.limits.max_step_m)
    b = control_step(corrected, corr_m, HOME_POSE, cfg.workspace, cfg.limits.max_step_m)
    assert a.code is None and b.code is None
    assert np.allclose(b.target[:3] - a.target[:3], corr_m, atol=POSE_TOL_M)
    assert np.array_equal(b.target[3:], a.target[3:])  # orientation untouched


def test_a_target_outside_the_workspace_is_refused_with_its_code(cfg):
    traj = _trajectory(cfg, [0.01, 0, 0])
    below_m = np.array([0.0, 0.0, -HOME_POSE[2]])  # the correction drives the TCP under z_min
    r = control_step(traj, below_m, None, cfg.workspace, cfg.limits.max_step_m)
    assert r.target is None and r.code is StopCode.LIMIT_VIOLATION and r.detail


def test_a_jump_beyond_the_step_limit_is_refused(cfg):
    traj = _trajectory(cfg, [0.01, 0, 0])
    far = offset_pose(HOME_POSE, [0.05, 0, 0])  # the last target sent was 5 cm away
    r = control_step(traj, None, far, cfg.workspace, cfg.limits.max_step_m)
    assert r.target is None and r.code is StopCode.LIMIT_VIOLATION


def test_the_step_that_reaches_the_goal_says_finished(cfg):
    traj = _trajectory(cfg, [0.001, 0, 0])
    last = HOME_POSE
    for _ in range(2000):  # 4 s of 2 ms steps; 1 mm at 50 mm/s takes far less
        r = control_step(traj, None, last, cfg.workspace, cfg.limits.max_step_m)
        assert r.code is None
        last = r.target
        if r.finished:
            break
    assert r.finished and np.allclose(last[:3], HOME_POSE[:3] + [0.001, 0, 0], atol=1e-6)  # m
