"""Rotation-vector arithmetic for the 500 Hz hot path, in plain floats.

scipy's ``Rotation`` is the reference everywhere else; here each of its
operations costs about 25-40 us (array-API dispatch in scipy 1.17, measured
with cProfile on the loop), which is most of a control cycle's budget.  These
few closed-form quaternion functions do the same in ~2 us and are tested
against scipy (tests/rtctl/test_rotations.py).
Quaternions are (w, x, y, z) tuples; rotation vectors are axis * angle (rad).
"""

from __future__ import annotations

import math

Quat = tuple[float, float, float, float]


def quat_from_rotvec(rx: float, ry: float, rz: float) -> Quat:
    """Unit quaternion of the rotation vector (rx, ry, rz) rad."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)  # first-order; normalised by the caller's use
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b (apply b first, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def rotvec_from_quat(q: Quat) -> tuple[float, float, float]:
    """Rotation vector (angle in [0, pi]) of a unit quaternion."""
    w, x, y, z = q
    if w < 0.0:  # same rotation; pick the short way round
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    angle = 2.0 * math.atan2(n, w)
    k = angle / n
    return (x * k, y * k, z * k)


def compose_rotvec(delta: tuple[float, float, float], ref: Quat) -> tuple[float, float, float]:
    """Rotation vector of exp(delta) * ref."""
    return rotvec_from_quat(quat_mul(quat_from_rotvec(*delta), ref))
