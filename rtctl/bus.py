"""The Zenoh bus: key expressions and session configuration, in one place.

Embedded default: peer mode on loopback, multicast scouting off, explicit
listen/connect endpoints from config ([bus]).  Several machines use the same
keys through Zenoh routers; only config changes.  zenoh is imported inside the
functions so that importing this module stays cheap.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    import zenoh

    from safety.settings import BusSettings


@dataclass(frozen=True)
class Keys:
    """Key expressions of the system under one prefix (default ``seed``)."""

    prefix: str = "seed"

    def _k(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    @property
    def voice_command(self) -> str:
        return self._k("voice/command")

    @property
    def console_command(self) -> str:
        return self._k("console/command")

    @property
    def safety_stop(self) -> str:
        return self._k("safety/stop")

    @property
    def safety_reset(self) -> str:
        return self._k("safety/reset")

    @property
    def registration_live(self) -> str:
        return self._k("registration/live")

    @property
    def robot_state(self) -> str:
        return self._k("robot/state")

    @property
    def safety_state(self) -> str:
        return self._k("safety/state")

    @property
    def plan_active(self) -> str:
        return self._k("plan/active")

    @property
    def ar_scene(self) -> str:
        return self._k("ar/scene")

    @property
    def events(self) -> str:
        return self._k("events")

    def alive(self, node: str) -> str:
        """Liveliness token key of a node (``seed/alive/<node>``)."""
        return self._k(f"alive/{node}")

    @property
    def alive_all(self) -> str:
        return self._k("alive/**")


def zenoh_config(
    bus: "BusSettings",
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    extra_json5: dict[str, Any] | None = None,
) -> "zenoh.Config":
    """Build a ``zenoh.Config`` from the [bus] section.

    ``listen`` / ``connect`` override the configured endpoints (tests pass
    free loopback ports); ``extra_json5`` inserts further keys, e.g.
    ``{"transport/auth/usrpwd": {...}}`` for access control.
    """
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(bus.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(bus.multicast_scouting)))
    conf.insert_json5("listen/endpoints", json.dumps(list(bus.listen if listen is None else listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(bus.connect if connect is None else connect)))
    for key, value in (extra_json5 or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf
