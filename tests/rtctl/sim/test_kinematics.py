"""UR5e kinematics of the simulator: FK of known poses, Jacobian, IK step convergence."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rtctl.sim import kinematics as k

HOME_Q = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
# UR5e DH (Universal Robots' published table), m
D1, A2, A3, D4, D5, D6 = 0.1625, 0.425, 0.3922, 0.1333, 0.0997, 0.0996
FK_EXACT_M = 1e-12  # positions of closed-form poses, m: floating-point round-off only
ROT_EXACT = 1e-12  # rotation matrix entries, unit axes (dimensionless): round-off only
FINITE_DIFF_TOL = 1e-6  # Jacobian columns, m/rad and rad/rad: forward differences with h = 1e-7 rad
IK_POSITION_TOL_M = 1e-9  # after 20 IK steps, m
IK_JOINT_TOL_RAD = 1e-6  # the converged joints, rad


def test_zero_pose_is_the_arm_stretched_along_minus_x():
    t = k.forward(np.zeros(6))
    # upper arm and forearm along -x, wrist offsets d4 + d6 along -y, d1 - d5 up
    np.testing.assert_allclose(t[:3, 3], [-(A2 + A3), -(D4 + D6), D1 - D5], atol=FK_EXACT_M)


def test_home_pose_is_the_tool_pointing_down():
    t = k.forward(HOME_Q)
    # upper arm up (d1 + a2), forearm back along -x (a3 + d5 reach), tool down by d6
    np.testing.assert_allclose(t[:3, 3], [-(A3 + D5), -D4, D1 + A2 - D6], atol=FK_EXACT_M)
    np.testing.assert_allclose(t[:3, 2], [0.0, 0.0, -1.0], atol=ROT_EXACT)  # tool z axis points down
    pose = k.pose_from_matrix(t)
    np.testing.assert_allclose(pose[:3], t[:3, 3])
    np.testing.assert_allclose(Rotation.from_rotvec(pose[3:]).as_matrix(), t[:3, :3], atol=ROT_EXACT)


def test_forward_is_a_rigid_transform():
    rng = np.random.default_rng(1)
    for q in rng.uniform(-np.pi, np.pi, size=(20, 6)):
        t = k.forward(q)
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=ROT_EXACT)
        assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
        np.testing.assert_array_equal(t[3], [0, 0, 0, 1])


def test_jacobian_matches_finite_differences():
    q = HOME_Q + np.array([0.1, 0.2, -0.3, 0.15, 0.1, -0.2])
    j, t = k.jacobian(q)
    np.testing.assert_allclose(t, k.forward(q))
    h = 1e-7
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        t1 = k.forward(q + dq)
        lin = (t1[:3, 3] - t[:3, 3]) / h
        ang = Rotation.from_matrix(t1[:3, :3] @ t[:3, :3].T).as_rotvec() / h
        np.testing.assert_allclose(j[:3, i], lin, atol=FINITE_DIFF_TOL)
        np.testing.assert_allclose(j[3:, i], ang, atol=FINITE_DIFF_TOL)


@pytest.mark.parametrize("offset", [[0.05, 0.0, 0.0, 0.0, 0.0, 0.0], [0.02, -0.03, 0.05, 0.1, -0.1, 0.05]])
def test_ik_step_converges_to_the_target_on_the_same_branch(offset):
    q_target = HOME_Q + np.array(offset)
    t_target = k.forward(q_target)
    rot = Rotation.from_matrix(t_target[:3, :3])
    q = HOME_Q.copy()
    for _ in range(20):
        q = k.ik_step(q, t_target[:3, 3], rot)
    t = k.forward(q)
    np.testing.assert_allclose(t[:3, 3], t_target[:3, 3], atol=IK_POSITION_TOL_M)
    assert np.linalg.norm((Rotation.from_matrix(t[:3, :3]) * rot.inv()).as_rotvec()) < 1e-9  # rad
    np.testing.assert_allclose(q, q_target, atol=IK_JOINT_TOL_RAD)  # the branch of the start (elbow, wrist)


def test_ik_step_is_a_contraction():
    q_target = HOME_Q + np.array([0.03, 0.02, -0.04, 0.05, 0.02, 0.01])
    t_target = k.forward(q_target)
    rot = Rotation.from_matrix(t_target[:3, :3])
    q = HOME_Q.copy()
    errors = []
    for _ in range(4):
        q = k.ik_step(q, t_target[:3, 3], rot, iterations=1)
        errors.append(np.linalg.norm(k.forward(q)[:3, 3] - t_target[:3, 3]))
    assert all(b < 0.1 * a for a, b in zip(errors, errors[1:], strict=False) if a > 1e-10), errors
    assert errors[-1] < 1e-10  # m
