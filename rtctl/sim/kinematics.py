"""UR5e kinematics from the public DH parameters (Universal Robots' published table).

Poses follow the UR convention: position in metres and orientation as a
rotation vector (axis * angle, rad), base frame.  The simulator moves the TCP
in Cartesian space and derives joint positions with one damped-least-squares
step per control tick from the previous solution, which stays on the same
branch (elbow up, wrist as at home) and converges within a few ticks because
the TCP moves little between ticks.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# UR5e: d (m), a (m), alpha (rad) per joint
D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
_CA, _SA = np.cos(ALPHA), np.sin(ALPHA)


def _frames(q: np.ndarray) -> list[np.ndarray]:
    """Homogeneous transforms base->frame i for i = 0..6 (frame 0 = base)."""
    t = np.eye(4)
    out = [t]
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        a = np.array(
            [
                [ct, -st * _CA[i], st * _SA[i], A[i] * ct],
                [st, ct * _CA[i], -ct * _SA[i], A[i] * st],
                [0.0, _SA[i], _CA[i], D[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        t = t @ a
        out.append(t)
    return out


def forward(q) -> np.ndarray:
    """Flange pose (4 x 4 homogeneous, metres) for joint angles ``q`` (6,) rad."""
    return _frames(np.asarray(q, dtype=float))[-1]


def pose_from_matrix(t: np.ndarray) -> np.ndarray:
    """(6,) UR pose [x, y, z, rx, ry, rz] from a 4 x 4 transform."""
    return np.concatenate([t[:3, 3], Rotation.from_matrix(t[:3, :3]).as_rotvec()])


def jacobian(q) -> tuple[np.ndarray, np.ndarray]:
    """Geometric Jacobian (6 x 6; rows vx vy vz wx wy wz) and the flange transform."""
    frames = _frames(np.asarray(q, dtype=float))
    p_end = frames[-1][:3, 3]
    z = np.array([f[:3, 2] for f in frames[:6]])  # (6, 3) joint axes
    r = p_end - np.array([f[:3, 3] for f in frames[:6]])  # (6, 3) joint origin -> flange
    j = np.empty((6, 6))
    # z x r written out: np.cross on 3-vectors costs ~40 us a call, and this runs in the physics tick
    j[0] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]
    j[1] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
    j[2] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
    j[3:] = z.T
    return j, frames[-1]


def rotvec_of_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a 3 x 3 rotation matrix.

    The closed form (angle from the trace, axis from the skew part) costs a
    few microseconds where ``Rotation.from_matrix`` costs ~150 us; near pi,
    where the skew part vanishes, it hands over to scipy.
    """
    cos_angle = min(1.0, max(-1.0, 0.5 * (m[0, 0] + m[1, 1] + m[2, 2] - 1.0)))
    angle = float(np.arccos(cos_angle))
    skew = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    if angle < 1e-6:
        return 0.5 * skew  # first order: sin(angle) ~ angle
    if angle > np.pi - 1e-3:
        return Rotation.from_matrix(m).as_rotvec()
    return skew * (angle / (2.0 * np.sin(angle)))


def ik_step(q, target_pos_m, target_rot: Rotation, damping: float = 1e-3, iterations: int = 2) -> np.ndarray:
    """Move ``q`` toward the joint solution of a flange pose (damped least squares).

    Parameters
    ----------
    q : (6,) rad, current joints (the branch is kept from here)
    target_pos_m : (3,) m
    target_rot : scipy Rotation of the flange
    """
    q = np.asarray(q, dtype=float).copy()
    target_m = target_rot.as_matrix()
    for _ in range(iterations):
        j, t = jacobian(q)
        dp = np.asarray(target_pos_m) - t[:3, 3]
        dr = rotvec_of_matrix(target_m @ t[:3, :3].T)
        err = np.concatenate([dp, dr])
        if np.abs(err).max() < 1e-9:
            break
        jt = j.T
        q += jt @ np.linalg.solve(j @ jt + damping**2 * np.eye(6), err)
    return q
