"""The Zenoh bus as every node sees it: key expressions, roles, the [bus] settings, logging in.

Embedded default: peer mode on loopback, multicast scouting off, explicit
listen/connect endpoints from config ([bus]).  Several machines use the same
keys through Zenoh routers; only config changes.

A node logs in as one :class:`Role` with that role's user and password
(:class:`Credentials`); :func:`open_session` opens its session.  The
service's session also enforces: it checks peers' passwords and applies an
access-control list, which the caller generates (``safety.access`` owns the
credential files and the ACL rules).  zenoh is imported inside the
functions so that importing this module stays cheap.
"""

from __future__ import annotations

import enum
import json
import os
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from rtctl.protocol.section import Section

if TYPE_CHECKING:  # pragma: no cover
    import zenoh


class Role(str, enum.Enum):
    """Who asked: fixed by the Zenoh key the request arrived on (the ACL decides who may put there)."""

    OPERATOR = "operator"
    SAFETY = "safety"
    SERVICE = "service"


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


# key suffixes (under the bus prefix) that name a key of the system; access rules may only use these
_SUFFIX_PATTERN = r"^[a-z0-9_\-]+(/[a-z0-9_\-\*]+)*$"


class AccessSettings(Section):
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
        for s in v:
            if not re.match(_SUFFIX_PATTERN, s):
                raise ValueError(
                    f"{s!r} is not a key suffix like 'console/command' (lowercase, '/'-separated)"
                )
        return v


class RouterSettings(Section):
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
        for e in v:
            if not re.match(r"^(tcp|tls|quic|udp)/[^\s]+:\d{1,5}$", e):
                raise ValueError(f"{e!r} is not a Zenoh endpoint like 'tcp/169.254.77.1:7447'")
        return v

    @field_validator("relayed_service_put")
    @classmethod
    def _suffixes(cls, v: list[str]) -> list[str]:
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


class BusSettings(Section):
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


class AccessError(ValueError):
    """Credentials that cannot be read or do not validate."""


class UserCredential(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    # ':' separates user and password in Zenoh's dictionary file, so neither may contain it
    user: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-\.]+$")
    # repr=False: a logged or printed credential (or a validation error's context) never shows the password
    password: str = Field(min_length=12, max_length=256, pattern=r"^[^:\s]+$", repr=False)


class Credentials(BaseModel):
    """One user per role (``[operator]``, ``[safety]``, ``[service]`` tables).

    ``[headset]`` (optional): the AR bridge's user; it may serve the AR scene
    and read everything, nothing else.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    operator: UserCredential
    safety: UserCredential
    service: UserCredential
    headset: UserCredential | None = None

    def of(self, role: Role) -> UserCredential:
        return getattr(self, role.value)

    def users(self) -> list[UserCredential]:
        return [self.of(r) for r in Role] + ([self.headset] if self.headset is not None else [])

    def dictionary(self) -> str:
        """Zenoh usrpwd dictionary (``user:password`` lines)."""
        return "".join(f"{u.user}:{u.password}\n" for u in self.users())

    def secrets(self) -> list[str]:
        """Every password (what must never appear in a log, the audit log or an event)."""
        return [u.password for u in self.users()]


def zenoh_config(
    bus: BusSettings,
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


def node_token_key(keys: Keys, role: Role, node: str) -> str:
    """Liveliness key of a node of ``role``: ``<prefix>/alive/<role>/<node>``."""
    if not node or "/" in node or "*" in node:
        raise ValueError(f"node name must be a single key chunk without '*', got {node!r}")
    return keys.alive(f"{role.value}/{node}")


def session_json5(
    bus: BusSettings,
    role: Role,
    credentials: Credentials | None,
) -> dict[str, Any]:
    """What :func:`open_session` adds to :func:`zenoh_config` for a node of ``role``: gossip, lease, login."""
    extra: dict[str, Any] = {
        "scouting/gossip/enabled": bool(bus.gossip_scouting),
        "transport/link/tx/lease": int(round(bus.lease_s * 1000)),
    }
    if bus.access.enabled:
        if credentials is None:
            raise AccessError("access control is on ([bus.access] enabled) but no credentials were given")
        auth: dict[str, Any] = {"user": credentials.of(role).user, "password": credentials.of(role).password}
        extra["transport/auth/usrpwd"] = auth
    return extra


def private_dictionary_file(tmp: str, credentials: Credentials) -> str:
    """Write the Zenoh usrpwd dictionary as ``users.txt`` (mode 0600) in the private directory ``tmp``."""
    path = os.path.join(tmp, "users.txt")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(credentials.dictionary())
    return path


def open_session(
    bus: BusSettings,
    role: Role,
    credentials: Credentials | None = None,
    *,
    enforce: bool | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    user: UserCredential | None = None,
    access_control: Mapping[str, Any] | None = None,
) -> "zenoh.Session":
    """Open a Zenoh session for a node of ``role``.

    Parameters
    ----------
    bus : BusSettings
    role : Role
    credentials : Credentials, optional
        needed when ``bus.access.enabled`` (:class:`AccessError` without them).
    enforce : bool, optional
        this session checks peers' passwords and applies ``access_control``
        (default: ``role is Role.SERVICE``; only the service's session enforces).
    listen, connect : list of str, optional
        endpoints; default: ``bus.listen``/``bus.connect`` if set; else with
        ``[bus.router] endpoints`` every node (the service too) connects to
        the router and listens on nothing; else the enforcing node listens on
        ``bus.service_endpoints`` and others connect there.
    user : UserCredential, optional
        log in as this user instead of ``role``'s (the AR bridge's ``headset``).
    access_control : mapping, optional
        the ``access_control`` section an enforcing session applies; required
        when it enforces with ``bus.access.enabled``.
    """
    import zenoh

    if enforce is None:
        enforce = role is Role.SERVICE
    routed = bool(bus.router.endpoints)
    if listen is None:
        listen = list(bus.listen) or ([] if routed or not enforce else list(bus.service_endpoints))
    if connect is None:
        connect = list(bus.connect) or (
            list(bus.router.endpoints) if routed else ([] if enforce else list(bus.service_endpoints))
        )
    extra = session_json5(bus, role, credentials)
    if routed and not enforce:
        # a node behind the router is its Zenoh client (checked with eclipse-zenoh 1.10.2: a peer-mode
        # console behind the ACL-enforcing router never saw the service's subscribers)
        extra["mode"] = "client"
    if user is not None and "transport/auth/usrpwd" in extra:
        extra["transport/auth/usrpwd"] = {"user": user.user, "password": user.password}
    if not (enforce and bus.access.enabled):
        return zenoh.open(zenoh_config(bus, listen=listen, connect=connect, extra_json5=extra))
    assert credentials is not None
    if access_control is None:
        raise AccessError("an enforcing session with access control on ([bus.access] enabled) needs its ACL")
    extra["access_control"] = dict(access_control)
    if not listen:  # nobody connects to this session: no dictionary to check them against
        return zenoh.open(zenoh_config(bus, listen=listen, connect=connect, extra_json5=extra))
    # the dictionary exists on disk (0600, private directory) only while the session opens
    with tempfile.TemporaryDirectory(prefix="rtctl-zenoh-") as tmp:
        extra["transport/auth/usrpwd"]["dictionary_file"] = private_dictionary_file(tmp, credentials)
        return zenoh.open(zenoh_config(bus, listen=listen, connect=connect, extra_json5=extra))


