"""Config section of perception ([perception]): imaging, stereo, tracking, registration."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class RegistrationSettings(_Section):
    """Plan-to-robot marker registration ([perception.registration], perception/registration.py)."""

    method: str = Field("robust", pattern=r"^(paper-svd|paper-iterative|kabsch|robust)$")
    # RMS 3D error of one touched/tracked marker position: the prior behind predicted TRE and outlier rejection
    fle_mm: float = Field(1.0, gt=0.0, le=10.0)
    # a marker whose residual exceeds outlier_k_sigma * fle_mm is an outlier (robust method)
    outlier_k_sigma: float = Field(3.0, ge=1.5, le=10.0)
    collinear_tolerance_mm: float = Field(1.0, gt=0.0, le=50.0)  # RMS spread off the marker line
    coplanar_tolerance_mm: float = Field(3.0, ge=0.0, le=50.0)  # RMS spread off the marker plane
    paper_max_iterations: int = Field(20, ge=1, le=1000)  # N_max of the paper's iterative variant
    paper_epsilon_mm: float = Field(0.5, gt=0.0, le=10.0)  # the paper's iteration accuracy
    max_accept_fre_mm: float = Field(2.0, gt=0.0, le=20.0)  # teach-mode acquisition refuses acceptance above


class BreathingSettings(_Section):
    """Breathing correction from live registration ([perception.breathing], perception/breathing.py)."""

    # white-noise acceleration spectral density of the constant-velocity model
    process_noise_mm2_s3: float = Field(50.0, gt=0.0, le=1e5)
    measurement_noise_mm: float = Field(0.3, gt=0.0, le=10.0)  # per-axis std of one live sample
    gate_chi2: float = Field(21.1, ge=3.0, le=1000.0)  # innovation gate; 21.1 = p 1e-4 for 3 dof
    max_consecutive_rejections: int = Field(15, ge=1, le=1000)  # then flagged diverged, correction frozen
    latency_s: float = Field(0.06, ge=0.0, le=1.0)  # predict ahead: servoL lookahead + transport
    max_correction_mm: float = Field(5.0, gt=0.0, le=20.0)  # norm bound of the output
    max_rate_mm_s: float = Field(20.0, gt=0.0, le=200.0)  # output rate limit
    stale_after_s: float = Field(0.2, gt=0.0, le=5.0)  # no sample for this long: frozen and flagged


class PerceptionSettings(_Section):
    """Perception settings; subsections are added by the modules that use them."""

    registration: RegistrationSettings = Field(default_factory=RegistrationSettings)
    breathing: BreathingSettings = Field(default_factory=BreathingSettings)
