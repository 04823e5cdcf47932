"""Breathing estimator on synthetic breathing: prediction, gating, bound, staleness; the per-cycle ramp."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.breathing import (
    BreathingCompensation,
    BreathingEstimator,
    CorrectionRamp,
    CorrectionStatus,
    live_displacement_mm,
)
from perception.settings import BreathingSettings

DIRECTION = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
CAMERA_HZ = 40.0
LOOP_HZ = 200.0  # the real loop runs at 500 Hz; 200 Hz keeps the test short and changes nothing but dt
EXACT_MM = 1e-12  # mm: the same arithmetic, another order
OFFSET_TOL_MM = 1e-9  # mm: a ramp summed over its cycles


def breathing_mm(t, amplitude_mm=4.0, frequency_hz=0.25):
    return DIRECTION * amplitude_mm * np.sin(2 * np.pi * frequency_hz * np.asarray(t))[..., None]


def simulate(
    estimator,
    duration_s,
    amplitude_mm=4.0,
    noise_mm=0.2,
    outlier_every=0,
    outlier_mm=15.0,
    seed=0,
    stop_samples_at_s=None,
):
    """Feed camera samples and query corrections at the loop rate; return per-call records."""
    rng = np.random.default_rng(seed)
    sample_times = np.arange(0.0, duration_s, 1.0 / CAMERA_HZ)
    k = 0
    last_raw = np.zeros(3)
    records = []
    injected = 0
    for t in np.arange(0.0, duration_s, 1.0 / LOOP_HZ):
        while k < len(sample_times) and sample_times[k] <= t:
            ts = sample_times[k]
            k += 1
            if stop_samples_at_s is not None and ts >= stop_samples_at_s:
                continue
            z = breathing_mm(ts, amplitude_mm) + rng.normal(0, noise_mm, 3)
            if outlier_every and k % outlier_every == 0 and ts > 2.0:
                z = z + outlier_mm * np.array([1.0, 0.0, 0.0])
                injected += 1
            else:
                last_raw = z
            estimator.update(ts, z)
        c = estimator.correction(t)
        records.append((t, c, last_raw.copy()))
    return records, injected


def rms(values):
    return float(np.sqrt(np.mean(np.square(values))))


def _errors(records, latency_s, after_s=5.0):
    filtered, raw = [], []
    for t, c, last_raw in records:
        if t < after_s:
            continue
        truth = breathing_mm(t + latency_s)
        filtered.append(np.linalg.norm(truth - c.offset_mm))
        raw.append(np.linalg.norm(truth - last_raw))
    return rms(filtered), rms(raw)


def test_prediction_beats_the_raw_lagged_sample():
    settings = BreathingSettings(latency_s=0.08)
    est = BreathingEstimator(settings)
    records, _ = simulate(est, 40.0)
    filtered, raw = _errors(records, settings.latency_s)
    # raw: the last sample is noisy and 0.08-0.105 s old; the filter smooths and predicts
    assert filtered < 0.7 * raw
    assert filtered < 0.4  # mm RMS, 3D, at 4 mm amplitude and 0.2 mm per-axis noise
    assert all(c.status is CorrectionStatus.OK for t, c, _ in records if t > 1.0)
    assert est.n_rejected <= 3  # clean data: gate p = 1e-4 per sample, 1600 samples


def test_outliers_are_gated_and_counted():
    est = BreathingEstimator(BreathingSettings(latency_s=0.08))
    records, injected = simulate(est, 40.0, outlier_every=53, seed=1)
    assert injected > 20
    assert injected <= est.n_rejected <= injected + 3
    filtered, raw = _errors(records, 0.08)
    assert filtered < 0.4  # mm RMS: the 15 mm outliers do not leak into the correction
    # no output step anywhere near an outlier's size, once warmed up (the first outputs jump from zero:
    # the loop's ramp takes that up)
    steps = [
        np.linalg.norm(b[1].offset_mm - a[1].offset_mm)
        for a, b in zip(records, records[1:], strict=False)
        if a[0] > 1.0
    ]
    assert max(steps) < 0.5


def test_single_injected_jump_rejected_without_moving_the_output():
    est = BreathingEstimator()
    for i in range(41):  # a slow 0.4 mm/s drift, corrections queried as the loop would
        est.update(i / 40.0, [0.0, 0.0, 0.01 * i])
        before = est.correction(i / 40.0)
    result = est.update(1.0 + 1 / 40.0, [0.0, 0.0, 12.0])
    assert not result.accepted and result.reason == "gated" and result.mahalanobis2 > 21.1
    assert est.n_rejected == 1
    after = est.correction(1.0 + 1 / 40.0)
    assert np.linalg.norm(after.offset_mm - before.offset_mm) < 0.1  # mm
    assert est.update(1.0 + 2 / 40.0, [0.0, 0.0, 0.41]).accepted


def test_correction_never_exceeds_its_bound():
    settings = BreathingSettings(max_correction_mm=5.0, max_rate_mm_s=100.0)
    est = BreathingEstimator(settings)
    records, _ = simulate(est, 20.0, amplitude_mm=10.0)
    norms = [np.linalg.norm(c.offset_mm) for _, c, _ in records]
    assert max(norms) <= 5.0 + 1e-9
    assert max(norms) > 4.9  # the bound is reached (10 mm breathing)
    assert any(c.bounded for _, c, _ in records)


def test_the_ramp_limits_each_step_to_rate_times_period():
    ramp = CorrectionRamp(max_rate_mm_s=20.0)
    out = ramp.update([5.0, 0.0, 0.0], 0.002)
    assert out[0] == pytest.approx(0.04, abs=OFFSET_TOL_MM) and ramp.rate_limited  # mm: one 2 ms cycle
    for _ in range(200):
        out = ramp.update([5.0, 0.0, 0.0], 0.002)
    np.testing.assert_allclose(out, [5.0, 0.0, 0.0], atol=OFFSET_TOL_MM)
    assert not ramp.rate_limited
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="max_rate_mm_s"):
            CorrectionRamp(bad)


def test_compensation_is_rate_limited_once_per_cycle():
    settings = BreathingSettings(max_rate_mm_s=10.0)
    period_s = 1.0 / LOOP_HZ
    comp = BreathingCompensation(settings, period_s)
    records, _ = simulate(comp.estimator, 20.0, amplitude_mm=6.0)  # peak speed 9.4 mm/s plus noise
    applied = [comp.ramp.update(c.offset_mm if c.fresh else np.zeros(3), period_s) for _, c, _ in records]
    steps = np.linalg.norm(np.diff(applied, axis=0), axis=1)
    assert steps.max() <= 10.0 * period_s + OFFSET_TOL_MM  # mm per cycle
    # engaging on a displaced patient ramps up instead of jumping; the estimator alone would jump
    comp = BreathingCompensation(settings, period_s)
    for i in range(5):
        comp.add_sample(i * 0.025, [3.0, 0.0, 0.0])
    assert np.linalg.norm(comp.estimator.correction(0.1).offset_mm) > 2.9  # mm: wanted at once
    first = comp.cycle(0.1)
    later = [comp.cycle(0.1 + k * period_s) for k in range(1, 20)]
    assert np.linalg.norm(first) * 1000 == pytest.approx(10.0 * period_s, abs=OFFSET_TOL_MM)  # m -> mm
    assert np.linalg.norm(later[-1]) * 1000 == pytest.approx(20 * 10.0 * period_s, abs=OFFSET_TOL_MM)
    # disabled (no needle sequence) or stale: back to zero at the same rate, the estimator not asked
    last = comp.last
    off = comp.cycle(0.2, enabled=False)
    assert comp.last is last
    assert np.linalg.norm(later[-1]) - np.linalg.norm(off) == pytest.approx(10.0 * period_s / 1000, abs=1e-12)


def test_stale_input_freezes_and_flags():
    settings = BreathingSettings(stale_after_s=0.2)
    est = BreathingEstimator(settings)
    records, _ = simulate(est, 10.0, stop_samples_at_s=6.0)
    last_sample_t = max(t for t in np.arange(0.0, 6.0, 1 / CAMERA_HZ))
    fresh = [c for t, c, _ in records if t <= last_sample_t + 0.2]
    stale = [c for t, c, _ in records if t > last_sample_t + 0.2 + 1e-9]
    assert fresh[-1].status is CorrectionStatus.OK
    assert stale and all(c.status is CorrectionStatus.STALE for c in stale)
    frozen = stale[0].offset_mm
    assert all(np.array_equal(c.offset_mm, frozen) for c in stale)
    assert stale[-1].age_s > 3.0
    # samples again: fresh (the ramp of the loop limits the change; see the compensation test)
    est.update(10.0, breathing_mm(10.0))
    assert est.status(10.005) is CorrectionStatus.OK
    assert est.correction(10.005).status is CorrectionStatus.OK


def test_sustained_jump_diverges_and_reset_recovers():
    settings = BreathingSettings(max_consecutive_rejections=10)
    est = BreathingEstimator(settings)
    for i in range(40):
        est.update(i / 40.0, [0.0, 0.0, 0.0])
    for i in range(40, 50):
        est.update(i / 40.0, [20.0, 0.0, 0.0])  # the patient moved by 2 cm
    assert est.diverged
    c = est.correction(50 / 40.0)
    assert c.status is CorrectionStatus.DIVERGED
    assert not est.update(51 / 40.0, [20.0, 0.0, 0.0]).accepted
    est.reset()
    assert est.correction(52 / 40.0).status is CorrectionStatus.NO_DATA
    assert est.update(52 / 40.0, [20.0, 0.0, 0.0]).accepted


def test_bad_input_refused_and_changes_nothing():
    est = BreathingEstimator()
    est.update(0.0, [1.0, 0.0, 0.0])
    est.update(0.025, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        est.update(0.05, [np.nan, 0.0, 0.0])
    with pytest.raises(ValueError):
        est.update(0.05, [1.0, 0.0])
    with pytest.raises(ValueError):
        est.update(float("nan"), [1.0, 0.0, 0.0])
    assert est.n_accepted == 2 and est.n_rejected == 0
    old = est.update(0.01, [1.0, 0.0, 0.0])
    assert not old.accepted and old.reason == "out_of_order" and est.n_rejected == 1
    est.correction(1.0)
    with pytest.raises(ValueError):
        est.correction(0.5)
    assert est.correction(0.0 + 1.0).status is CorrectionStatus.STALE
    assert BreathingEstimator().correction(0.0).status is CorrectionStatus.NO_DATA


def test_live_displacement():
    rng = np.random.default_rng(2)
    r_ref = Rotation.random(random_state=rng).as_matrix()
    t_ref = rng.uniform(-100, 100, 3)
    shift = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(live_displacement_mm(r_ref, t_ref, r_ref, t_ref + shift), shift, atol=EXACT_MM)
    small = Rotation.from_rotvec([0.0, 0.0, 0.01]).as_matrix() @ r_ref
    target = np.array([0.0, 0.0, 90.0])
    d = live_displacement_mm(r_ref, t_ref, small, t_ref, at_mm=target)
    np.testing.assert_allclose(d, small @ target - r_ref @ target, atol=EXACT_MM)


def test_capture_time_stamps_compensate_the_pipeline_latency():
    """Samples reach the loop 150 ms (+ up to 10 ms jitter) after their capture, as on a loaded machine.
    Stamped with the capture time, the filter predicts across the whole delay: the residual stays within
    the 25 % target (0.18 measured); stamped on arrival (the delay ignored) the correction lags the
    breathing by the delay and misses it (0.28)."""
    latency_s = 0.15
    settings = BreathingSettings()
    rng = np.random.default_rng(3)
    captures = np.arange(0.0, 12.0, 1.0 / 30.0)
    arrivals = captures + latency_s + rng.uniform(0.0, 0.010, len(captures))
    samples = [breathing_mm(t) + rng.normal(0.0, 0.1, 3) for t in captures]
    residual = {}
    for stamp in ("capture", "arrival"):
        est = BreathingEstimator(settings)
        k, errs, truth = 0, [], []
        for t in np.arange(0.0, 12.0, 1.0 / LOOP_HZ):
            while k < len(arrivals) and arrivals[k] <= t:
                est.update(captures[k] if stamp == "capture" else arrivals[k], samples[k])
                k += 1
            corr = est.correction(t)
            if t > 2.0:
                assert corr.status is CorrectionStatus.OK  # the delay is below stale_after_s
                want = breathing_mm(t + settings.latency_s)
                errs.append(np.linalg.norm(want - corr.offset_mm))
                truth.append(np.linalg.norm(want))
        residual[stamp] = float(np.sqrt(np.mean(np.square(errs))) / np.sqrt(np.mean(np.square(truth))))
    assert residual["capture"] <= 0.25 < residual["arrival"]
