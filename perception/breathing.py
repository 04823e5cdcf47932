"""Breathing correction: a Kalman filter on the live registration's translation.

Input: the displacement of the live registration (stereo tracking of the skin
markers, 30-60 Hz) relative to the accepted registration, in the robot base
frame, mm, stamped with the camera capture time.  Output: a bounded
translation to add to the servo target, predicted ahead by the control
latency, with a status the control loop acts on (``stale`` or ``diverged``
during insertion is a stop).  :class:`CorrectionRamp` limits its rate once,
per control cycle, and :class:`BreathingCompensation` is the two as the
control loop uses them.

Motion model: constant velocity per axis (state ``[x, vx, y, vy, z, vz]``,
continuous white-noise acceleration, filterpy's ``Q_continuous_white_noise``).
Why not a breathing oscillator: the oscillator needs the breathing frequency,
and real breathing is irregular (0.2-0.33 Hz, changing amplitude, drift); a
wrong frequency biases exactly the prediction we want.  The prediction
horizon (servo lookahead plus transport, 0.05-0.2 s) is short against a 3-5 s
breathing period, so the curvature error of linear extrapolation is
``a * h^2 / 2`` = 12 mm/s^2 * (0.1 s)^2 / 2 = 0.06 mm at 5 mm and 0.25 Hz,
below the marker noise; constant velocity also follows drift with no bias.

Pure: time is an argument everywhere, there is no clock inside.  The estimator runs on the camera's
clock (capture stamps, wall time); the ramp counts control cycles, so a stalled loop never catches up
with a jump.  Samples use
their capture time, so the camera-to-here delay is predicted away too; the
``latency_s`` horizon covers what happens after :meth:`BreathingEstimator.correction`
(servoL lookahead, controller).

Innovation gating: a sample whose squared Mahalanobis innovation exceeds
``gate_chi2`` is rejected and counted (the prediction still advances to its
time).  ``max_consecutive_rejections`` in a row means the patient really
moved (not breathing): the estimator is ``diverged``, the correction frozen,
until :meth:`BreathingEstimator.reset` after re-registration.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from perception.settings import BreathingSettings

log = logging.getLogger(__name__)

# the first samples initialise position and velocity; they are not gated (no prior to gate against yet)
_WARMUP_SAMPLES = 3
# initial velocity uncertainty: breathing moves the skin at up to ~20 mm/s
_INITIAL_VELOCITY_STD_MM_S = 20.0


class CorrectionStatus(str, enum.Enum):
    NO_DATA = "no_data"  # nothing accepted yet: zero correction
    WARMING_UP = "warming_up"  # fewer than the warm-up samples: zero correction
    OK = "ok"
    STALE = "stale"  # no accepted sample within stale_after_s: frozen
    DIVERGED = "diverged"  # too many consecutive rejections: frozen until reset


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class BreathingCorrection:
    """What the control loop adds to its servo target.

    Attributes
    ----------
    offset_mm : (3,) float
        translation to add, robot base frame, mm.
    status : CorrectionStatus
    bounded : bool
        the prediction was clipped to ``max_correction_mm``.
    age_s : float
        time since the last accepted sample (inf when none).
    """

    offset_mm: np.ndarray
    status: CorrectionStatus
    bounded: bool = False
    age_s: float = math.inf

    @property
    def offset_m(self) -> np.ndarray:
        return self.offset_mm / 1000.0

    @property
    def fresh(self) -> bool:
        """True when the offset follows live data (status ok)."""
        return self.status is CorrectionStatus.OK


@dataclass(frozen=True)
class SampleResult:
    """The fate of one live sample: accepted, or rejected with a reason."""

    accepted: bool
    reason: str = ""
    mahalanobis2: float = 0.0


def live_displacement_mm(reference_rotation, reference_translation_mm, rotation, translation_mm, at_mm=None):
    """Displacement of a plan point between the accepted and a live registration, base frame, mm.

    ``at_mm`` None is the plan origin, i.e. the difference of translations
    (the paper's "translation parameters"); pass the target to include the
    small rotation of the live registration at the point that matters.

    Returns
    -------
    (3,) float, mm
    """
    p = np.zeros(3) if at_mm is None else np.asarray(at_mm, dtype=float)
    live = np.asarray(rotation, dtype=float) @ p + np.asarray(translation_mm, dtype=float)
    ref = np.asarray(reference_rotation, dtype=float) @ p + np.asarray(reference_translation_mm, dtype=float)
    return live - ref


class BreathingEstimator:
    """Constant-velocity Kalman filter with gating, prediction, bound and staleness (no rate limit: the
    control loop's :class:`CorrectionRamp` applies it, once).

    Parameters
    ----------
    settings : BreathingSettings
    """

    def __init__(self, settings: BreathingSettings | None = None):
        self.settings = settings or BreathingSettings()
        self.reset()

    def reset(self) -> None:
        """Forget everything (after a new registration is accepted)."""
        s = self.settings
        self._kf = KalmanFilter(dim_x=6, dim_z=3)
        self._kf.H = np.zeros((3, 6))
        self._kf.H[[0, 1, 2], [0, 2, 4]] = 1.0
        self._kf.R = np.eye(3) * s.measurement_noise_mm**2
        self._filter_time_s: float | None = None
        self._last_accepted_s: float | None = None
        self._last_output_mm = np.zeros(3)
        self._last_output_s: float | None = None
        self.n_accepted = 0
        self.n_rejected = 0
        self.consecutive_rejections = 0

    # ------------------------------------------------------------ model
    @staticmethod
    def _transition(dt_s: float) -> np.ndarray:
        block = np.array([[1.0, dt_s], [0.0, 1.0]])
        return np.kron(np.eye(3), block)

    def _predict_to(self, time_s: float) -> None:
        dt = time_s - self._filter_time_s  # type: ignore[operator]
        self._kf.F = self._transition(dt)
        self._kf.Q = Q_continuous_white_noise(
            dim=2, dt=dt, spectral_density=self.settings.process_noise_mm2_s3, block_size=3
        )
        self._kf.predict()
        self._filter_time_s = time_s

    @property
    def diverged(self) -> bool:
        return self.consecutive_rejections >= self.settings.max_consecutive_rejections

    # ------------------------------------------------------------ input
    def update(self, time_s: float, displacement_mm) -> SampleResult:
        """Feed one live sample: capture time (s) and displacement (3,) mm, base frame.

        Out-of-order samples and gated outliers are rejected and counted;
        nothing else changes for them except the filter's time (for an outlier).

        Raises
        ------
        ValueError
            non-finite time or displacement, or a shape other than (3,).
        """
        z = np.asarray(displacement_mm, dtype=float)
        if z.shape != (3,) or not np.isfinite(z).all():
            raise ValueError(f"displacement_mm must be 3 finite numbers (mm), got {displacement_mm!r}")
        if not math.isfinite(time_s):
            raise ValueError(f"time_s must be finite, got {time_s!r}")
        if self._filter_time_s is None:
            self._kf.x = np.zeros((6, 1))
            self._kf.x[[0, 2, 4], 0] = z
            self._kf.P = np.kron(
                np.eye(3), np.diag([self.settings.measurement_noise_mm**2, _INITIAL_VELOCITY_STD_MM_S**2])
            )
            self._filter_time_s = time_s
            self._accept(time_s)
            return SampleResult(True)
        if time_s <= self._filter_time_s:
            self.n_rejected += 1
            return SampleResult(False, "out_of_order")
        if self.diverged:
            self.n_rejected += 1
            return SampleResult(False, "diverged")
        self._predict_to(time_s)
        innovation = z - (self._kf.H @ self._kf.x)[:, 0]
        s = self._kf.H @ self._kf.P @ self._kf.H.T + self._kf.R
        d2 = float(innovation @ np.linalg.solve(s, innovation))
        if self.n_accepted >= _WARMUP_SAMPLES and d2 > self.settings.gate_chi2:
            self.n_rejected += 1
            self.consecutive_rejections += 1
            if self.diverged:
                log.warning(
                    "breathing estimator diverged: %d consecutive samples rejected (patient moved?)",
                    self.consecutive_rejections,
                )
            return SampleResult(False, "gated", d2)
        self._kf.update(z)
        self._accept(time_s)
        return SampleResult(True, "", d2)

    def _accept(self, time_s: float) -> None:
        self.n_accepted += 1
        self.consecutive_rejections = 0
        self._last_accepted_s = time_s

    # ------------------------------------------------------------ output
    def predict_mm(self, time_s: float) -> np.ndarray:
        """The filter's displacement extrapolated to ``time_s`` (no bound, no state change), (3,) mm."""
        if self._filter_time_s is None:
            return np.zeros(3)
        x = self._transition(time_s - self._filter_time_s) @ self._kf.x
        return x[[0, 2, 4], 0].copy()

    def status(self, time_s: float) -> CorrectionStatus:
        """What :meth:`correction` would say at ``time_s``, changing nothing (safe from another thread)."""
        if self._last_accepted_s is None:
            return CorrectionStatus.NO_DATA
        if self.diverged:
            return CorrectionStatus.DIVERGED
        if time_s - self._last_accepted_s > self.settings.stale_after_s:
            return CorrectionStatus.STALE
        if self.n_accepted < _WARMUP_SAMPLES:
            return CorrectionStatus.WARMING_UP
        return CorrectionStatus.OK

    def correction(self, time_s: float, latency_s: float | None = None) -> BreathingCorrection:
        """The correction wanted at ``time_s``: predicted to ``time_s + latency_s``, bounded.

        Stale (no accepted sample within ``stale_after_s``) or diverged
        input freezes the last output and says so.

        Raises
        ------
        ValueError
            ``time_s`` earlier than the previous call, or not finite.
        """
        if not math.isfinite(time_s):
            raise ValueError(f"time_s must be finite, got {time_s!r}")
        if self._last_output_s is not None and time_s < self._last_output_s:
            raise ValueError(f"time went backwards: {time_s} s after {self._last_output_s} s")
        s = self.settings
        latency = s.latency_s if latency_s is None else float(latency_s)
        age = math.inf if self._last_accepted_s is None else time_s - self._last_accepted_s
        frozen = self._last_output_mm.copy()
        status = self.status(time_s)
        if status is not CorrectionStatus.OK:
            self._last_output_s = time_s
            return BreathingCorrection(frozen, status, age_s=age)

        desired = self.predict_mm(time_s + latency)
        norm = float(np.linalg.norm(desired))
        bounded = norm > s.max_correction_mm
        if bounded:
            desired *= s.max_correction_mm / norm
        self._last_output_mm = desired
        self._last_output_s = time_s
        return BreathingCorrection(self._last_output_mm.copy(), status, bounded, age)


class CorrectionRamp:
    """The one rate limit of the applied correction: at most ``max_rate_mm_s * dt_s`` per call.

    Pure.  The control loop calls it once a cycle with its period as ``dt_s`` (not the wall time since
    the last cycle: after a stall of the loop the correction goes on ramping instead of jumping by what
    the stall let through).
    """

    def __init__(self, max_rate_mm_s: float):
        if not (math.isfinite(max_rate_mm_s) and max_rate_mm_s > 0.0):
            raise ValueError(f"max_rate_mm_s must be finite and > 0, got {max_rate_mm_s!r}")
        self.max_rate_mm_s = float(max_rate_mm_s)
        self.value_mm = np.zeros(3)
        self.rate_limited = False  # the last step was clipped

    def update(self, wanted_mm, dt_s: float) -> np.ndarray:
        """Step toward ``wanted_mm`` (3,) mm by at most the rate limit; returns the (3,) mm to apply."""
        step = np.asarray(wanted_mm, dtype=float) - self.value_mm
        norm = float(np.linalg.norm(step))
        limit = self.max_rate_mm_s * dt_s
        self.rate_limited = norm > limit
        if self.rate_limited:
            step *= limit / norm
        self.value_mm = self.value_mm + step
        return self.value_mm.copy()


class BreathingCompensation:
    """The control loop's breathing correction: live samples into the estimator, once a cycle its fresh
    output (zero while disabled or not fresh) through the ramp.

    Parameters
    ----------
    settings : BreathingSettings
    period_s : float
        the control cycle (the ramp's step).
    """

    def __init__(self, settings: BreathingSettings, period_s: float):
        self.estimator = BreathingEstimator(settings)
        self.ramp = CorrectionRamp(settings.max_rate_mm_s)
        self.period_s = float(period_s)
        self.last: BreathingCorrection | None = None  # the estimator's output of the last cycle

    def add_sample(self, time_s: float, displacement_mm) -> SampleResult:
        """One live sample (capture time s, displacement (3,) mm); see :meth:`BreathingEstimator.update`."""
        return self.estimator.update(time_s, displacement_mm)

    def cycle(self, time_s: float, enabled: bool = True) -> np.ndarray:
        """One cycle at ``time_s`` (the samples' clock): the (3,) correction to apply, metres.

        Only fresh data corrects; otherwise (stale, diverged, warming up, disabled) it ramps to zero.
        """
        wanted = np.zeros(3)
        if enabled:  # disabled: the estimator is not asked (no motion, nothing to predict for)
            self.last = self.estimator.correction(time_s)
            if self.last.fresh:
                wanted = self.last.offset_mm
        return self.ramp.update(wanted, self.period_s) / 1000.0
