"""Roles on the bus: Zenoh user/password authentication and an ACL generated from config.

Topology (default): the rtctl service listens on ``[bus] service_endpoints``;
every other node (consoles, speech, tracking) connects there, in peer mode,
with multicast and gossip scouting off.  The service's session checks each
peer's user/password against a dictionary built from the credentials file
(a wrong password: the connection is refused, nothing is delivered) and
applies an access-control list on ingress (checked with eclipse-zenoh 1.10.2
in peer mode: an operator's put on seed/safety/stop is dropped before any
subscriber sees it).

What each role may do, generated from ``[bus.access]``:

========= ====================================== ==================================
role      put (ingress at the service)           liveliness token
========= ====================================== ==================================
operator  ``operator_put`` (voice/console command)  ``alive/operator/**``
safety    ``safety_put`` (safety/stop, reset)       ``alive/safety/**``
service   ``service_put`` (state, events, plan...)  ``alive/service/**``
========= ====================================== ==================================

Every role may subscribe to and query everything under the prefix, and
receives everything the service publishes.  Only ``alive/<own role>/``
tokens are allowed, so an operator cannot pose as a safety console.

Credentials live in ``[bus.access] credentials_file`` (TOML, git-ignored;
``rtctl credentials`` writes a fresh one, ``config/credentials.example.toml``
shows the shape).  The service writes the Zenoh dictionary to a private
temporary file only while its session opens.
"""

from __future__ import annotations

import json
import os
import secrets
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from rtctl.bus import Keys
from safety.machine import Role

if TYPE_CHECKING:  # pragma: no cover
    import zenoh

    from safety.settings import AccessSettings, BusSettings

_REPO = Path(__file__).resolve().parent.parent

# every message type of the Zenoh 1.x ACL
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


class AccessError(ValueError):
    """Credentials that cannot be read or do not validate."""


class UserCredential(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    # ':' separates user and password in Zenoh's dictionary file, so neither may contain it
    user: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-\.]+$")
    password: str = Field(min_length=12, max_length=256, pattern=r"^[^:\s]+$")


class Credentials(BaseModel):
    """One user per role (``[operator]``, ``[safety]``, ``[service]`` tables)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    operator: UserCredential
    safety: UserCredential
    service: UserCredential

    def of(self, role: Role) -> UserCredential:
        return getattr(self, role.value)

    def dictionary(self) -> str:
        """Zenoh usrpwd dictionary (``user:password`` lines)."""
        return "".join(f"{self.of(r).user}:{self.of(r).password}\n" for r in Role)


def resolve_path(path: str | Path) -> Path:
    """Relative paths are relative to the repository (where config/ is)."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else _REPO / p


def load_credentials(path: str | Path) -> Credentials:
    """Read and validate a credentials file.

    Raises
    ------
    AccessError
        missing file (with the command that makes one), bad TOML, or a field
        that does not validate (named).
    """
    p = resolve_path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise AccessError(
            f"credentials file {p} not found; make one with `rtctl credentials --out {p}`"
        ) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # a non-UTF-8 file is not TOML either
        raise AccessError(f"credentials file {p} is not valid TOML: {exc}") from None
    try:
        return Credentials.model_validate(data)
    except ValidationError as err:
        parts = [f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in err.errors()]
        raise AccessError(f"credentials file {p}: " + "; ".join(parts)) from None


def credentials_for(config, path: str | Path | None = None) -> "Credentials | None":
    """The credentials a node of ``config`` logs in with (None when [bus.access] is off).

    ``path`` overrides ``[bus.access] credentials_file`` (a ``--credentials`` option).
    """
    if not config.bus.access.enabled:
        return None
    return load_credentials(path or config.bus.access.credentials_file)


def generate_credentials(path: str | Path, force: bool = False) -> Path:
    """Write fresh random passwords (mode 0600); refuse to overwrite unless ``force``."""
    p = resolve_path(path)
    if p.exists() and not force:
        raise AccessError(f"{p} exists; pass --force to replace it (every node then needs the new file)")
    p.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# Zenoh users of the seed robot; generated by `rtctl credentials`. Never commit this file.\n"]
    for role in Role:
        lines.append(f'\n[{role.value}]\nuser = "{role.value}"\npassword = "{secrets.token_urlsafe(24)}"\n')
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.writelines(lines)
    os.chmod(p, 0o600)
    return p


def _role_puts(access: "AccessSettings") -> dict[Role, list[str]]:
    return {
        Role.OPERATOR: access.operator_put,
        Role.SAFETY: access.safety_put,
        Role.SERVICE: access.service_put,
    }


def roles_by_key(keys: Keys, access: "AccessSettings") -> dict[str, frozenset[Role]]:
    """Which roles may put on each exact (wildcard-free) key: what the gateway checks against."""
    out: dict[str, set[Role]] = {}
    for role, suffixes in _role_puts(access).items():
        for s in suffixes:
            if "*" not in s:
                out.setdefault(f"{keys.prefix}/{s}", set()).add(role)
    return {k: frozenset(v) for k, v in out.items()}


def acl_config(keys: Keys, access: "AccessSettings", credentials: Credentials) -> dict[str, Any]:
    """The ``access_control`` section of the service's Zenoh config (default deny)."""
    everything = [f"{keys.prefix}/**"]
    rules: list[dict[str, Any]] = [
        # everyone may subscribe and query; the service's own subscribers and tokens must reach everyone
        {
            "id": "subscribe",
            "messages": ["declare_subscriber", "declare_liveliness_subscriber"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": everything,
        },
        {
            "id": "query",
            "messages": ["query", "liveliness_query"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": everything,
        },
        # what the service sends: publications, replies, tokens and its own queryables (seed/safety/state)
        {
            "id": "receive",
            "messages": ["put", "delete", "reply", "liveliness_token", "declare_queryable"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": everything,
        },
    ]
    policies = []
    for role, suffixes in _role_puts(access).items():
        rid = f"{role.value}_put"
        rules.append(
            {
                "id": rid,
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{keys.prefix}/{s}" for s in suffixes],
            }
        )
        tid = f"{role.value}_token"
        rules.append(
            {
                "id": tid,
                "messages": ["liveliness_token"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [keys.alive(f"{role.value}/**")],
            }
        )
        own = [rid, tid]
        if role is Role.SERVICE:  # machine-side nodes serve queries (seed/ar/scene)
            rules.append(
                {
                    "id": "service_serve",
                    "messages": ["declare_queryable", "reply"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": everything,
                }
            )
            own.append("service_serve")
        policies.append(
            {
                "id": f"{role.value}_policy",
                "subjects": [role.value],
                "rules": ["subscribe", "query", "receive", *own],
            }
        )
    subjects = [{"id": r.value, "usernames": [credentials.of(r).user]} for r in Role]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def node_token_key(keys: Keys, role: Role, node: str) -> str:
    """Liveliness key of a node of ``role``: ``<prefix>/alive/<role>/<node>``."""
    if not node or "/" in node or "*" in node:
        raise ValueError(f"node name must be a single key chunk without '*', got {node!r}")
    return keys.alive(f"{role.value}/{node}")


def session_json5(
    bus: "BusSettings",
    role: Role,
    credentials: Credentials | None,
    dictionary_file: str | None = None,
) -> dict[str, Any]:
    """The keys this module adds to ``rtctl.bus.zenoh_config`` for a node of ``role``."""
    keys = Keys(bus.key_prefix)
    extra: dict[str, Any] = {
        "scouting/gossip/enabled": bool(bus.gossip_scouting),
        "transport/link/tx/lease": int(round(bus.lease_s * 1000)),
    }
    if bus.access.enabled:
        if credentials is None:
            raise AccessError("access control is on ([bus.access] enabled) but no credentials were given")
        auth: dict[str, Any] = {"user": credentials.of(role).user, "password": credentials.of(role).password}
        if role is Role.SERVICE and dictionary_file is not None:
            auth["dictionary_file"] = dictionary_file
            extra["access_control"] = acl_config(keys, bus.access, credentials)
        extra["transport/auth/usrpwd"] = auth
    return extra


def open_session(
    bus: "BusSettings",
    role: Role,
    credentials: Credentials | None = None,
    *,
    enforce: bool | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
) -> "zenoh.Session":
    """Open a Zenoh session for a node of ``role``.

    Parameters
    ----------
    bus : BusSettings
    role : Role
    credentials : Credentials, optional
        needed when ``bus.access.enabled``; default: read ``bus.access.credentials_file``.
    enforce : bool, optional
        this session checks peers' passwords and applies the ACL (default:
        ``role is Role.SERVICE``; only the service's session enforces).
    listen, connect : list of str, optional
        endpoints; default: ``bus.listen``/``bus.connect`` if set, else the
        enforcing node listens on ``bus.service_endpoints`` and others connect there.
    """
    import zenoh

    from rtctl.bus import zenoh_config

    if enforce is None:
        enforce = role is Role.SERVICE
    if bus.access.enabled and credentials is None:
        credentials = load_credentials(bus.access.credentials_file)
    if listen is None:
        listen = list(bus.listen) or (list(bus.service_endpoints) if enforce else [])
    if connect is None:
        connect = list(bus.connect) or ([] if enforce else list(bus.service_endpoints))
    if not (enforce and bus.access.enabled):
        extra = session_json5(bus, role, credentials)
        return zenoh.open(zenoh_config(bus, listen=listen, connect=connect, extra_json5=extra))
    # the dictionary exists on disk (0600, private directory) only while the session opens
    with tempfile.TemporaryDirectory(prefix="rtctl-zenoh-") as tmp:
        dict_path = os.path.join(tmp, "users.txt")
        fd = os.open(dict_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(credentials.dictionary())  # type: ignore[union-attr]
        extra = session_json5(bus, Role.SERVICE if role is Role.SERVICE else role, credentials, dict_path)
        if role is not Role.SERVICE:  # an enforcing non-service node (tests): same ACL
            extra["transport/auth/usrpwd"]["dictionary_file"] = dict_path
            extra["access_control"] = acl_config(Keys(bus.key_prefix), bus.access, credentials)
        return zenoh.open(zenoh_config(bus, listen=listen, connect=connect, extra_json5=extra))


def describe_acl(acl: Mapping[str, Any]) -> str:
    """Readable summary of an ACL (for `rtctl credentials --show-acl`)."""
    return json.dumps(acl, indent=2)
