"""One configuration loader for the whole service.

The shipped configuration is three files, layered in this order: ``config/default.toml``
(runtime values), ``config/simulator.toml`` (the controller simulator and the synthetic patient,
rig and phantom) and ``config/training.toml`` (training recipes).  No key is in two of them, so
the order never decides a value; the split only keeps the runtime file free of what a real arm
never reads.  ``--config FILE`` merges an engineer's override file on top of all three (only
the keys it names change; any section, simulator and training ones included).
Every value has a type, a unit in its name and a validation range; a bad value
fails at load with :class:`ConfigError` naming the key, the value and the
allowed range.  Unknown keys are refused too (a typo must not silently fall
back to a default).

Sections owned by other packages (``bus``, ``safety``, ``perception``,
``speech``) are defined next to the code that uses them, in that package's
``settings`` module; this module only assembles them.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from perception.settings import PerceptionSettings
from rtctl.config_file import merge_tables
from rtctl.protocol.bus import BusSettings
from rtctl.protocol.language import LanguageSettings
from rtctl.protocol.plan import TemplateSettings
from rtctl.protocol.section import Section
from safety.settings import SafetySettings
from speech.settings import SpeechSettings


def _shipped_config_dir() -> Path:
    """The folder of the shipped configuration files.

    A wheel carries ``config/`` inside the package as ``rtctl/_shipped_config`` (pyproject.toml maps
    it); a source tree (and an editable install, which runs from it) has no such folder and reads
    ``config/`` beside the packages.
    """
    packaged = Path(__file__).resolve().parent / "_shipped_config"
    return packaged if packaged.is_dir() else Path(__file__).resolve().parent.parent / "config"


CONFIG_DIR = _shipped_config_dir()
DEFAULT_CONFIG = CONFIG_DIR / "default.toml"
# layered in this order under the user's file; each holds its own keys (tests/rtctl/test_config.py)
SHIPPED_CONFIGS = (DEFAULT_CONFIG, CONFIG_DIR / "simulator.toml", CONFIG_DIR / "training.toml")


class ConfigError(ValueError):
    """A configuration file that does not load or does not validate."""


class ArmSettings(Section):
    """How the service reaches the UR controller (real arm or simulator)."""

    host: str = "127.0.0.1"
    dashboard_port: int = Field(29999, ge=1, le=65535)
    rtde_port: int = Field(30004, ge=1, le=65535)
    rtde_frequency_hz: float = Field(500.0, ge=1.0, le=500.0)
    connect_timeout_s: float = Field(5.0, gt=0.0, le=60.0)
    watchdog_min_frequency_hz: float = Field(10.0, ge=1.0, le=500.0)
    upper_range_registers: bool = False
    deposit_digital_output: int = Field(0, ge=0, le=7)
    deposit_pulse_s: float = Field(0.2, gt=0.0, le=5.0)


class SimulatorSettings(Section):
    """The controller simulator (`rtctl sim`): ports, controller limits, faults."""

    host: str = "127.0.0.1"
    dashboard_port: int = Field(29999, ge=1, le=65535)
    rtde_port: int = Field(30004, ge=1, le=65535)
    script_port: int = Field(30003, ge=1, le=65535)
    output_rate_hz: float = Field(500.0, ge=10.0, le=500.0)
    controller_version: str = "5.15.0"
    serial_number: str = "20235500001"
    # the controller's own limits: exceeding them is a protective stop, as on the arm
    max_tcp_speed_m_s: float = Field(1.0, gt=0.0, le=5.0)
    max_tcp_accel_m_s2: float = Field(10.0, gt=0.0, le=100.0)
    servo_gain_bandwidth_per_gain_1_s: float = Field(0.8, gt=0.0, le=10.0)
    unlock_delay_s: float = Field(5.0, ge=0.0, le=60.0)
    home_q_rad: list[float] = Field(
        default_factory=lambda: [0.0, -1.5707963, 1.5707963, -1.5707963, -1.5707963, 0.0],
        min_length=6,
        max_length=6,
    )
    teach_noise_mm: float = Field(0.1, ge=0.0, le=5.0)
    teach_speed_m_s: float = Field(0.25, gt=0.0, le=1.0)  # how fast a scripted hand guides the TCP
    realtime_priority: int = Field(70, ge=0, le=99)  # SCHED_FIFO for the physics thread; 0: normal
    cpu_affinity: int = Field(0, ge=-1, le=255)  # every simulator thread on this CPU; -1: any CPU
    # PM QoS wake-up latency for that CPU while the simulator runs (a controller's CPU never halts);
    # -1: none.  Only with cpu_affinity >= 0, never system-wide
    cpu_wake_latency_us: int = Field(0, ge=-1, le=10_000)

    @model_validator(mode="after")
    def _finite_home(self) -> "SimulatorSettings":
        if not all(math.isfinite(v) and abs(v) <= 2 * math.pi for v in self.home_q_rad):
            raise ValueError(
                f"home_q_rad must be 6 finite joint angles in [-2pi, 2pi] rad, got {self.home_q_rad}"
            )
        return self


class LoopSettings(Section):
    """The fixed-rate control loop."""

    rate_hz: float = Field(500.0, ge=10.0, le=500.0)
    max_consecutive_overruns: int = Field(10, ge=1, le=1000)
    max_state_age_s: float = Field(0.1, ge=0.004, le=2.0)  # older arm state (frozen/late stream) is a stop
    cpu_affinity: int = Field(-1, ge=-1, le=255)  # -1: leave to the OS
    realtime_priority: int = Field(80, ge=0, le=99)  # SCHED_FIFO priority of the loop thread; 0: normal
    # PM QoS CPU wake-up latency held while the loop runs (rtctl.cpu_latency); -1: the system's default
    cpu_wake_latency_us: int = Field(0, ge=-1, le=10_000)
    # the service's other threads (Zenoh, audit, telemetry) on the loop's CPU too, ur-rtde's excepted
    # (rtctl.service_cpu); needs cpu_affinity >= 0
    pin_service_threads: bool = True


class LimitSettings(Section):
    """Cartesian limits given to Ruckig (translation of the TCP, rotation about it)."""

    max_speed_m_s: float = Field(0.10, gt=0.0, le=1.0)
    max_accel_m_s2: float = Field(0.5, gt=0.0, le=10.0)
    max_jerk_m_s3: float = Field(5.0, gt=0.0, le=1000.0)
    max_rot_speed_rad_s: float = Field(0.5, gt=0.0, le=3.14)
    max_rot_accel_rad_s2: float = Field(2.0, gt=0.0, le=40.0)
    max_rot_jerk_rad_s3: float = Field(20.0, gt=0.0, le=4000.0)
    max_step_m: float = Field(0.002, gt=0.0, le=0.02)  # per-cycle jump refused by the limit check


class ServoSettings(Section):
    """servoL parameters sent every cycle (UR e-series ranges)."""

    lookahead_s: float = Field(0.03, ge=0.03, le=0.2)
    gain: float = Field(300.0, ge=100.0, le=2000.0)


class WorkspaceSettings(Section):
    """Axis-aligned box in the robot base frame that every servo target must lie in."""

    x_min_m: float = Field(-0.8, ge=-1.0, le=1.0)
    x_max_m: float = Field(0.8, ge=-1.0, le=1.0)
    y_min_m: float = Field(-0.8, ge=-1.0, le=1.0)
    y_max_m: float = Field(0.8, ge=-1.0, le=1.0)
    z_min_m: float = Field(0.05, ge=-0.5, le=1.2)
    z_max_m: float = Field(0.9, ge=-0.5, le=1.2)

    @model_validator(mode="after")
    def _ordered(self) -> "WorkspaceSettings":
        for axis in "xyz":
            lo, hi = getattr(self, f"{axis}_min_m"), getattr(self, f"{axis}_max_m")
            if lo >= hi:
                raise ValueError(f"{axis}_min_m ({lo}) must be below {axis}_max_m ({hi})")
        return self

    def contains(self, xyz_m) -> bool:
        x, y, z = (float(v) for v in xyz_m[:3])
        return (
            self.x_min_m <= x <= self.x_max_m
            and self.y_min_m <= y <= self.y_max_m
            and self.z_min_m <= z <= self.z_max_m
        )


class StopSettings(Section):
    """How a stop is sent to the arm."""

    deceleration_m_s2: float = Field(2.0, ge=0.1, le=10.0)


class Config(BaseModel):
    """The whole configuration, one section per room of the service."""

    model_config = ConfigDict(extra="forbid")

    arm: ArmSettings = Field(default_factory=ArmSettings)
    simulator: SimulatorSettings = Field(default_factory=SimulatorSettings)
    loop: LoopSettings = Field(default_factory=LoopSettings)
    limits: LimitSettings = Field(default_factory=LimitSettings)
    servo: ServoSettings = Field(default_factory=ServoSettings)
    workspace: WorkspaceSettings = Field(default_factory=WorkspaceSettings)
    stop: StopSettings = Field(default_factory=StopSettings)
    template: TemplateSettings = Field(default_factory=TemplateSettings)
    language: LanguageSettings = Field(default_factory=LanguageSettings)
    bus: BusSettings = Field(default_factory=BusSettings)
    safety: SafetySettings = Field(default_factory=SafetySettings)
    perception: PerceptionSettings = Field(default_factory=PerceptionSettings)
    speech: SpeechSettings = Field(default_factory=SpeechSettings)


def _check_limits_with_ruckig(cfg: "Config") -> None:
    """Ruckig's own input validation of [limits] at the configured loop period, at load time."""
    from rtctl.motion import validate_limits

    validate_limits(cfg.limits, 1.0 / cfg.loop.rate_hz)


def _allowed_range(loc: tuple) -> str:
    """Describe the constraints of the field at ``loc`` ("0.03 <= value <= 0.2")."""
    model: Any = Config
    field = None
    for part in loc:
        if not (isinstance(model, type) and issubclass(model, BaseModel)) or part not in model.model_fields:
            break
        field = model.model_fields[part]
        model = field.annotation
    if field is None:
        return ""
    bounds = []
    for meta in field.metadata:
        for attr, op in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            if isinstance(meta, getattr(annotated_types, attr.capitalize())):
                bounds.append(f"{op} {getattr(meta, attr)}")
    kind = getattr(field.annotation, "__name__", str(field.annotation))
    return f" (allowed: {kind}" + (", " + " and ".join(bounds) if bounds else "") + ")"


def _format_errors(err: ValidationError, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for e in err.errors():
        loc = tuple(p for p in e["loc"])
        key = ".".join(str(p) for p in loc) or "(root)"
        value = e.get("input")
        if e["type"] == "extra_forbidden":
            lines.append(f"  {key}: unknown key (value {value!r}); check the spelling against `rtctl config`")
        else:
            lines.append(f"  {key} = {value!r}: {e['msg']}{_allowed_range(loc)}")
    return "\n".join(lines)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # a non-UTF-8 file is not TOML either
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None


def load_config(override: str | Path | None = None, *, overrides: dict[str, Any] | None = None) -> Config:
    """Load the shipped files (:data:`SHIPPED_CONFIGS`), merge ``override`` (a TOML file) and ``overrides``.

    Raises
    ------
    ConfigError
        with one line per bad key: the key, the value and the allowed range.
    """
    data: dict[str, Any] = {}
    for path in SHIPPED_CONFIGS:
        data = merge_tables(data, _read_toml(path))
    sources = [str(DEFAULT_CONFIG), *(p.name for p in SHIPPED_CONFIGS[1:])]
    if override is not None:
        data = merge_tables(data, _read_toml(Path(override)))
        sources.append(str(override))
    if overrides:
        data = merge_tables(data, overrides)
        sources.append("command-line overrides")
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, " + ".join(sources))) from None
    try:
        _check_limits_with_ruckig(cfg)
    except ValueError as exc:
        raise ConfigError(f"invalid configuration in {' + '.join(sources)}: [limits]: {exc}") from None
    return cfg
