"""The float quaternion hot path of rtctl.rotations against scipy's Rotation (the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rtctl.rotations import compose_rotvec, quat_from_rotvec, quat_mul, rotvec_from_quat

ATOL_RAD = 1e-12


def _wxyz(r: Rotation) -> tuple:
    x, y, z, w = r.as_quat()
    return (w, x, y, z)


def _same_rotation(rv_a, rv_b) -> float:
    return float(np.linalg.norm((Rotation.from_rotvec(rv_a) * Rotation.from_rotvec(rv_b).inv()).as_rotvec()))


@pytest.fixture
def rotvecs() -> np.ndarray:
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, np.pi * 0.999, size=(200, 1))
    return np.vstack([axes * angles, [[0.0, 0.0, 0.0], [1e-14, 0.0, 0.0], [0.0, 0.0, np.pi - 1e-9]]])


def test_quat_from_rotvec_matches_scipy(rotvecs):
    for rv in rotvecs:
        q = np.array(quat_from_rotvec(*rv))
        ref = np.array(_wxyz(Rotation.from_rotvec(rv)))
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-12


def test_rotvec_round_trip(rotvecs):
    for rv in rotvecs:
        back = rotvec_from_quat(quat_from_rotvec(*rv))
        assert _same_rotation(back, rv) < ATOL_RAD
        assert np.linalg.norm(back) <= np.pi + 1e-12  # the short way round


def test_quat_mul_is_scipy_composition(rotvecs):
    for a, b in zip(rotvecs[:-1], rotvecs[1:], strict=False):
        q = quat_mul(quat_from_rotvec(*a), quat_from_rotvec(*b))
        ref = Rotation.from_rotvec(a) * Rotation.from_rotvec(b)
        assert _same_rotation(rotvec_from_quat(q), ref.as_rotvec()) < 1e-11


def test_compose_rotvec_matches_scipy(rotvecs):
    for delta, ref in zip(rotvecs[:-1], rotvecs[1:], strict=False):
        got = compose_rotvec(tuple(delta), _wxyz(Rotation.from_rotvec(ref)))
        want = (Rotation.from_rotvec(delta) * Rotation.from_rotvec(ref)).as_rotvec()
        assert _same_rotation(got, want) < 1e-11
