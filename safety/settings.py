"""Config sections of the safety supervisor and the Zenoh bus ([safety], [bus])."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class BusSettings(_Section):
    """Zenoh: peer mode on loopback with multicast scouting off by default."""

    key_prefix: str = Field("seed", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-/]+$")
    mode: str = Field("peer", pattern=r"^(peer|client|router)$")
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False


class SafetySettings(_Section):
    """The supervisor: state machine guards and stop reactions."""

    require_confirmation: bool = True
    robot_state_rate_hz: float = Field(50.0, ge=1.0, le=500.0)
