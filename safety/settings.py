"""Config sections of the safety supervisor and the Zenoh bus ([safety], [bus]).

Every value has a type, a unit in its name and a range; the root ``Config``
in ``rtctl/config.py`` includes :class:`BusSettings` and
:class:`SafetySettings`.
"""

from __future__ import annotations

from pydantic import Field, field_validator

from rtctl.config_section import Section

# key suffixes (under the bus prefix) that name a key of the system; access rules may only use these
_SUFFIX_PATTERN = r"^[a-z0-9_\-]+(/[a-z0-9_\-\*]+)*$"


_Section = Section  # strict keys, validated on assignment (rtctl.config_section)


class AccessSettings(_Section):
    """Zenoh user/password authentication and access control, generated per role.

    Roles are fixed (the gateway's meaning depends on them): ``operator``
    (voice and console commands), ``safety`` (the safety officer: stop,
    reset) and ``service`` (the rtctl service and machine-side nodes:
    tracking, planning).  Each role may put only on the key suffixes listed
    here (under ``bus.key_prefix``); every role may subscribe to everything
    and declare a liveliness token only under ``alive/<role>/``.  Passwords
    live in ``credentials_file`` (git-ignored; ``rtctl credentials`` writes
    a fresh one).
    """

    enabled: bool = True
    credentials_file: str = Field("config/credentials.toml", min_length=1, max_length=4096)
    operator_put: list[str] = Field(default_factory=lambda: ["voice/command", "console/command"])
    safety_put: list[str] = Field(default_factory=lambda: ["safety/stop", "safety/reset"])
    service_put: list[str] = Field(
        default_factory=lambda: [
            "robot/state",
            "safety/state",
            "plan/**",
            "ar/scene",
            "events",
            "registration/live",
        ]
    )

    @field_validator("operator_put", "safety_put", "service_put")
    @classmethod
    def _suffixes(cls, v: list[str]) -> list[str]:
        import re

        for s in v:
            if not re.match(_SUFFIX_PATTERN, s):
                raise ValueError(
                    f"{s!r} is not a key suffix like 'console/command' (lowercase, '/'-separated)"
                )
        return v


class RouterSettings(_Section):
    """Several machines: every node, the service included, connects to one Zenoh router.

    Empty ``endpoints`` (the default): the desk topology, a star around the
    service.  Set (the same ``[bus.router]`` on every host): each node opens
    its session towards these endpoints and the service listens on nothing,
    so its only link is the one it opened to the router.  The router
    (``rtctl router``) checks every node's user/password and applies the
    per-user ACL; the service applies its own ACL to that link (subject: the
    router's Zenoh id ``zid``, configured on both sides).
    """

    endpoints: list[str] = Field(default_factory=list)
    # where `rtctl router` listens (on the router host); empty: the port of ``endpoints`` on every address
    listen: list[str] = Field(default_factory=list)
    # the router's Zenoh id (1-32 lowercase hex digits, not all zero); the service trusts this id's link only
    zid: str = Field("5eed0a11c0de0001", pattern=r"^[0-9a-f]{1,32}$")
    # machine-side keys that nodes on other hosts put (a camera PC's tracking); the service's own
    # (robot/state, safety/state, events, plan, ar/scene) never arrive over the router's link
    relayed_service_put: list[str] = Field(default_factory=lambda: ["registration/live"])

    @field_validator("endpoints", "listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        import re

        for e in v:
            if not re.match(r"^(tcp|tls|quic|udp)/[^\s]+:\d{1,5}$", e):
                raise ValueError(f"{e!r} is not a Zenoh endpoint like 'tcp/169.254.77.1:7447'")
        return v

    @field_validator("relayed_service_put")
    @classmethod
    def _suffixes(cls, v: list[str]) -> list[str]:
        import re

        for s in v:
            if not re.match(_SUFFIX_PATTERN, s):
                raise ValueError(f"{s!r} is not a key suffix like 'registration/live'")
        return v

    @field_validator("zid")
    @classmethod
    def _zid(cls, v: str) -> str:
        if not v.strip("0"):
            raise ValueError("a Zenoh id may not be all zero")
        return v


class BusSettings(_Section):
    """Zenoh: peer mode on loopback with multicast scouting off by default.

    ``listen`` / ``connect`` are this node's own endpoints (empty: use the
    role default: the service listens on ``service_endpoints``, every other
    node connects there).
    """

    key_prefix: str = Field("seed", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-/]+$")
    mode: str = Field("peer", pattern=r"^(peer|client|router)$")
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    # where the rtctl service listens; consoles, speech and tracking connect here
    service_endpoints: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"], min_length=1)
    # gossip off: every node talks to the service only (a star), so no node has to authenticate another node
    gossip_scouting: bool = False
    # Zenoh link lease: a peer that stops answering (cable pulled, process frozen) is gone after this;
    # a killed process is seen at once (its TCP connection closes)
    lease_s: float = Field(2.0, ge=0.5, le=60.0)
    # SCHED_FIFO for the service's Zenoh threads (rx, tx, ...), below the loop (80) and the simulator (65-70):
    # a stop waiting in a normal-priority rx thread behind CPU-bound work reaches the loop late; 0: normal
    realtime_priority: int = Field(60, ge=0, le=99)
    access: AccessSettings = Field(default_factory=AccessSettings)
    router: RouterSettings = Field(default_factory=RouterSettings)


class StalenessSettings(_Section):
    """Inputs the motion depends on: older than this while moving is a stop."""

    # RTDE output arrives every 2 ms at 500 Hz; 0.1 s like [loop] max_state_age_s (50 ms stopped
    # needle insertions on the loaded shared machine)
    robot_state_max_age_s: float = Field(0.1, gt=0.0, le=5.0)
    check_registration: bool = True  # live registration feeds the breathing correction
    registration_max_age_s: float = Field(0.5, gt=0.0, le=30.0)  # stereo tracking runs at ~30 Hz


class SafetySettings(_Section):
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
