"""Config section of the safety supervisor ([safety]).

Every value has a type, a unit in its name and a range; the root ``Config``
in ``rtctl/config.py`` includes :class:`SafetySettings` (the [bus] section
is :class:`rtctl.protocol.bus.BusSettings`).
"""

from __future__ import annotations

from pydantic import Field

from rtctl.protocol.section import Section


class StalenessSettings(Section):
    """Inputs the motion depends on besides the arm state: older than this while moving is a stop.

    (The arm state's age limit is ``[loop] max_state_age_s``.)"""

    check_registration: bool = True  # live registration feeds the breathing correction
    registration_max_age_s: float = Field(0.5, gt=0.0, le=30.0)  # stereo tracking runs at ~30 Hz


class SafetySettings(Section):
    """The supervisor: state machine guards, stop reactions and the audit log."""

    # go/confirm is needed to start a motion; off = the paper's behaviour (a target in armed starts moving)
    require_confirmation: bool = True
    robot_state_rate_hz: float = Field(50.0, ge=1.0, le=500.0)
    # arming and go need a live safety console; losing it while moving is a stop
    require_safety_console: bool = True
    # bound of the accumulated jog offset from the selected target, per axis
    max_jog_offset_mm: float = Field(10.0, ge=0.0, le=50.0)
    # command senders remembered per role for replay detection; a new sender beyond is refused (never a stop)
    max_senders: int = Field(256, ge=1, le=100_000)
    # refusals recorded one by one per key and reason each second; beyond, counted into one record a second
    refusal_records_per_s: int = Field(10, ge=1, le=100_000)
    # per command key, checked before decoding; beyond is a flood: dropped (a stop never) and counted
    max_commands_per_s: float = Field(50.0, ge=1.0, le=100_000.0)
    command_burst: int = Field(100, ge=1, le=100_000)
    audit_path: str = Field("out/audit/audit.jsonl", min_length=1, max_length=4096)
    staleness: StalenessSettings = Field(default_factory=StalenessSettings)
