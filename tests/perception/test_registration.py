"""Registration: round trips, the paper's equations, the reflection guard, outliers, TRE, refusals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.registration import (
    RegistrationError,
    kabsch,
    paper_iterative,
    paper_svd,
    predicted_tre_mm,
    register,
)
from perception.settings import RegistrationSettings

EXACT_MM = 1e-9 * 1e3  # noiseless round trips: numerical precision only, mm
ROT_SAME_OPS = 1e-12  # rotation matrix entries (dimensionless): the same arithmetic, another order
SAME_OPS_MM = 1e-9  # translations, mm: the same arithmetic, another order
ROT_REFERENCE = 1e-8  # rotation matrix entries (dimensionless): an independent SVD of the same matrix
ROT_ATOL = 1e-9  # rotation matrix entries, determinants, unit vectors (dimensionless)


def _transform(rng):
    return Rotation.random(random_state=rng).as_matrix(), rng.uniform(-400.0, 400.0, 3)


def _coplanar_markers(rng, n=9):
    """Skin markers like the paper's mannequin: z = 0, spread over ~160 x 160 mm."""
    return np.c_[rng.uniform(-80.0, 80.0, (n, 2)), np.zeros(n)]


def _volume_markers(rng, n=9):
    return rng.uniform(-80.0, 80.0, (n, 3))


@pytest.mark.parametrize("method", ["paper-svd", "paper-iterative", "kabsch", "robust"])
@pytest.mark.parametrize("layout", ["volume", "coplanar"])
def test_noiseless_round_trip_recovers_transform(method, layout):
    rng = np.random.default_rng(11)
    for _ in range(20):
        rotation, translation = _transform(rng)
        plan = _volume_markers(rng) if layout == "volume" else _coplanar_markers(rng)
        robot = plan @ rotation.T + translation
        reg = register(plan, robot, method)
        if method.startswith("paper") and layout == "coplanar" and reg.is_reflection:
            continue  # the unguarded paper methods may mirror coplanar sets; tested below
        np.testing.assert_allclose(reg.rotation, rotation, atol=ROT_ATOL)
        np.testing.assert_allclose(reg.translation_mm, translation, atol=EXACT_MM)
        assert reg.fre_mm < EXACT_MM


def test_paper_svd_follows_equations_3_to_11():
    rng = np.random.default_rng(3)
    plan = _volume_markers(rng, 6)
    rotation, translation = _transform(rng)
    robot = plan @ rotation.T + translation + rng.normal(0, 0.5, (6, 3))
    # Eq 3-11 term by term
    v_bar, r_bar = plan.mean(0), robot.mean(0)
    h = sum(np.outer(v - v_bar, r - r_bar) for v, r in zip(plan, robot, strict=True))
    u, _, vt = np.linalg.svd(h)
    r_expected = vt.T @ u.T
    r_got, t_got = paper_svd(plan, robot)
    np.testing.assert_allclose(r_got, r_expected, atol=ROT_SAME_OPS)
    np.testing.assert_allclose(t_got, r_bar - r_expected @ v_bar, atol=SAME_OPS_MM)


def test_paper_iterative_composes_svd_steps_until_eq12_condition():
    rng = np.random.default_rng(4)
    plan = _volume_markers(rng, 9)
    rotation, translation = _transform(rng)
    robot = plan @ rotation.T + translation + rng.normal(0, 1.0, (9, 3))
    # noise of 1 mm per axis keeps the max distance above 0.5 mm: runs N_max times
    r_it, t_it, n_it = paper_iterative(plan, robot, max_iterations=7, epsilon_mm=0.5)
    assert n_it == 7
    # the SVD is already least squares: the later iterations are identities
    r_svd, t_svd = paper_svd(plan, robot)
    np.testing.assert_allclose(r_it, r_svd, atol=ROT_ATOL)
    np.testing.assert_allclose(t_it, t_svd, atol=EXACT_MM)
    # noiseless: one iteration meets d < epsilon^2
    _, _, n_exact = paper_iterative(plan, plan @ rotation.T + translation, max_iterations=7, epsilon_mm=0.5)
    assert n_exact == 1
    # a large epsilon stops after the first SVD too
    _, _, n_loose = paper_iterative(plan, robot, max_iterations=7, epsilon_mm=50.0)
    assert n_loose == 1


def test_unguarded_paper_svd_reflects_on_coplanar_markers_kabsch_does_not():
    """The paper's mannequin markers are coplanar (z = 0): its SVD mirrors about half the time."""
    rng = np.random.default_rng(5)
    trials = 200
    target = np.array([[0.0, 0.0, 90.0]])  # 90 mm off the marker plane, like a prostate target
    reflections = 0
    worst_paper_tre = 0.0
    for _ in range(trials):
        rotation, translation = _transform(rng)
        plan = _coplanar_markers(rng)
        robot = plan @ rotation.T + translation + rng.normal(0, 0.3, plan.shape)
        paper = register(plan, robot, "paper-svd")
        guarded = register(plan, robot, "kabsch")
        assert not guarded.is_reflection
        assert np.linalg.det(guarded.rotation) == pytest.approx(1.0, abs=ROT_ATOL)
        true_target = target @ rotation.T + translation
        assert np.linalg.norm(guarded.apply(target) - true_target) < 3.0  # mm, 0.3 mm noise
        if paper.is_reflection:
            reflections += 1
            # the reflection fits the markers as well as the rotation does ...
            assert paper.fre_mm < 1.5 * guarded.fre_mm + 1e-6
            assert any("reflection" in w for w in paper.warnings)
            # ... while the off-plane target lands mirrored: ~180 mm away
            worst_paper_tre = max(worst_paper_tre, float(np.linalg.norm(paper.apply(target) - true_target)))
    assert 0.25 * trials < reflections < 0.75 * trials
    assert worst_paper_tre > 150.0


def test_kabsch_agrees_with_direct_svd_with_guard():
    rng = np.random.default_rng(6)
    for _ in range(50):
        plan = _coplanar_markers(rng, 6)
        rotation, translation = _transform(rng)
        robot = plan @ rotation.T + translation + rng.normal(0, 0.5, plan.shape)
        r_k, t_k = kabsch(plan, robot)
        h = (plan - plan.mean(0)).T @ (robot - robot.mean(0))
        u, _, vt = np.linalg.svd(h)
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
        r_ref = vt.T @ d @ u.T
        np.testing.assert_allclose(r_k, r_ref, atol=ROT_REFERENCE)
        np.testing.assert_allclose(t_k, robot.mean(0) - r_ref @ plan.mean(0), atol=EXACT_MM)


@pytest.mark.parametrize("n_markers", [4, 6, 9, 11])
def test_robust_rejects_one_gross_outlier(n_markers):
    rng = np.random.default_rng(7)
    settings = RegistrationSettings(fle_mm=0.5)
    target = np.array([[0.0, 0.0, 90.0]])
    for _ in range(20):
        rotation, translation = _transform(rng)
        plan = (
            _coplanar_markers(rng, n_markers) + np.c_[np.zeros((n_markers, 2)), rng.normal(0, 5, n_markers)]
        )
        robot = plan @ rotation.T + translation + rng.normal(0, 0.5 / np.sqrt(3), plan.shape)
        bad = int(rng.integers(n_markers))
        direction = rng.normal(size=3)
        robot[bad] += 10.0 * direction / np.linalg.norm(direction)  # a 10 mm wrong touch
        reg = register(plan, robot, "robust", target, settings)
        assert reg.rejected == (bad,)
        assert reg.n_used == n_markers - 1
        true_target = target @ rotation.T + translation
        tre = np.linalg.norm(reg.apply(target) - true_target)
        assert tre < 5.0 * reg.predicted_tre_mm[0]  # mm: within 5x the predicted RMS
        plain = register(plan, robot, "kabsch", target, settings)
        assert plain.fre_mm > reg.fre_mm


def test_robust_keeps_every_marker_when_clean():
    rng = np.random.default_rng(8)
    rotation, translation = _transform(rng)
    plan = _volume_markers(rng, 9)
    robot = plan @ rotation.T + translation + rng.normal(0, 1.0 / np.sqrt(3), plan.shape)
    reg = register(plan, robot, "robust", settings=RegistrationSettings(fle_mm=1.0))
    assert reg.rejected == ()
    ref = register(plan, robot, "kabsch")
    np.testing.assert_allclose(reg.rotation, ref.rotation, atol=ROT_SAME_OPS)


def test_robust_never_drops_below_three():
    rng = np.random.default_rng(9)
    rotation, translation = _transform(rng)
    plan = _volume_markers(rng, 5)
    robot = plan @ rotation.T + translation
    robot[[0, 1, 2]] += rng.normal(0, 30.0, (3, 3))  # most markers wrong: no consensus of 3 can exist
    robot[3] += np.array([0.0, 40.0, 0.0])
    with pytest.raises(RegistrationError) as err:
        register(plan, robot, "robust", settings=RegistrationSettings(fle_mm=0.5))
    assert err.value.code == "no_consensus"


def test_predicted_tre_matches_monte_carlo():
    """FWM 1998 predicts the RMS TRE: check it against simulated touches (9 markers, 1 mm FLE)."""
    rng = np.random.default_rng(10)
    plan = _coplanar_markers(rng, 9)
    targets = np.array([plan.mean(axis=0), [0.0, 0.0, 90.0], [60.0, -40.0, 120.0]])
    fle = 1.0
    predicted = predicted_tre_mm(plan, targets, fle)
    errors = []
    for _ in range(2000):
        noise = rng.normal(0, fle / np.sqrt(3), plan.shape)  # RMS 3D error = fle
        rot, t = kabsch(plan, plan + noise)
        errors.append(np.linalg.norm(targets @ rot.T + t - targets, axis=1))
    measured = np.sqrt(np.mean(np.square(errors), axis=0))
    np.testing.assert_allclose(measured, predicted, rtol=0.1)  # 10 %: 2000 trials
    assert predicted[1] > predicted[0]  # off-plane targets are worse than the centroid
    assert predicted[0] == pytest.approx(fle / 3.0, rel=1e-9)  # centroid: FLE / sqrt(N)


def test_result_carries_fre_tre_and_applies_in_metres():
    rng = np.random.default_rng(12)
    rotation, translation = _transform(rng)
    plan = _volume_markers(rng, 6)
    robot = plan @ rotation.T + translation
    targets = rng.uniform(-50, 50, (4, 3))
    reg = register(plan, robot, "kabsch", targets)
    assert reg.predicted_tre_mm.shape == (4,)
    np.testing.assert_allclose(
        reg.point_in_base_m(targets[0]), (rotation @ targets[0] + translation) / 1000.0
    )
    np.testing.assert_allclose(reg.apply_direction([0, 0, 1.0]), rotation[:, 2], atol=ROT_ATOL)
    np.testing.assert_allclose(reg.as_matrix()[:3, 3], translation, atol=SAME_OPS_MM)
    d = reg.to_dict()
    assert set(d) >= {
        "rotation",
        "translation_mm",
        "fre_mm",
        "predicted_tre_mm",
        "method",
        "rejected",
        "warnings",
    }
    with pytest.raises(ValueError):
        reg.apply(np.zeros((2, 2)))


@pytest.mark.parametrize(
    "plan, robot, code",
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), "too_few_markers"),
        (
            [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]],
            [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]],
            "collinear_markers",
        ),
        ([[0, 0, 0], [10, 0, 0], [0, 10, 0]], [[0, 0, 0], [10, 0, 0]], "count_mismatch"),
        ([[0, 0, 0], [10, 0, 0], [0, np.nan, 0]], [[0, 0, 0], [10, 0, 0], [0, 10, 0]], "not_finite"),
        ([[0, 0], [10, 0], [0, 10]], [[0, 0], [10, 0], [0, 10]], "bad_shape"),
    ],
)
def test_degenerate_inputs_are_refused(plan, robot, code):
    with pytest.raises(RegistrationError) as err:
        register(plan, robot, "kabsch")
    assert err.value.code == code
    assert str(err.value)


def test_collinear_robot_markers_refused_and_coplanar_warned():
    plan = np.array([[0.0, 0, 0], [50, 0, 0], [0, 50, 0], [50, 50, 0]])
    reg = register(plan, plan + 5.0, "kabsch")
    assert any("coplanar" in w for w in reg.warnings)
    flat = np.array([[0.0, 0, 0], [50, 0, 0], [100, 0.1, 0], [150, 0, 0]])
    with pytest.raises(RegistrationError) as err:
        register(plan, flat, "kabsch")
    assert err.value.code == "collinear_markers"
    with pytest.raises(RegistrationError) as err:
        register(plan, plan, "nonsense")
    assert err.value.code == "unknown_method"


def test_saved_registration_round_trips_and_bad_files_are_refused():
    import json

    rng = np.random.default_rng(13)
    rotation, translation = _transform(rng)
    plan = _volume_markers(rng, 6)
    reg = register(plan, plan @ rotation.T + translation, "kabsch", plan[:2])
    back = type(reg).from_dict(json.loads(json.dumps(reg.to_dict())))
    np.testing.assert_allclose(back.rotation, reg.rotation)
    np.testing.assert_allclose(back.predict_tre_mm(plan[:2]), reg.predicted_tre_mm)
    mirrored = reg.to_dict() | {"rotation": (reg.rotation @ np.diag([1.0, 1.0, -1.0])).tolist()}
    for bad in (
        mirrored,
        {k: v for k, v in reg.to_dict().items() if k != "translation_mm"},
        reg.to_dict() | {"fre_mm": float("nan")},
    ):
        with pytest.raises(RegistrationError) as err:
            type(reg).from_dict(bad)
        assert err.value.code == "bad_registration"
