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

Credentials live in ``[bus.access] credentials_file`` (TOML, git-ignored,
mode 0600: one that other users may read is refused; ``rtctl credentials``
writes a fresh one, ``config/credentials.example.toml`` shows the shape).
The service (and the router) write the Zenoh dictionary to a private
temporary file only while their session opens.

Several machines (``[bus.router] endpoints`` set): Zenoh authenticates and
applies the ACL per link, so through a router the service would only see
the router.  Hence every node, the service included, opens its link to the
router (``rtctl router``), which checks each node's user/password and
applies the per-user ACL above (the same rules, a ``headset`` user for the
AR bridge added); the service listens on nothing and applies its own ACL to
its one link, whose subject is the router's Zenoh id: over it only the keys
other hosts' nodes may put arrive (operator and safety commands, the
relayed machine-side keys), never the service's own state, events or plan,
and only operator/safety/service liveliness tokens.  The gateway still
takes a request's role from the key it arrived on (``roles_by_key``), which
the router's ACL reserves per user.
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

from pydantic import ValidationError

from rtctl.protocol.bus import (
    AccessError,
    AccessSettings,
    BusSettings,
    Credentials,
    Keys,
    Role,
    open_session,
    private_dictionary_file,
    zenoh_config,
)

if TYPE_CHECKING:  # pragma: no cover
    import zenoh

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


def resolve_path(path: str | Path) -> Path:
    """Relative paths are relative to the repository (where config/ is)."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else _REPO / p


def check_private(p: Path, st: os.stat_result) -> None:
    """Refuse a credentials file that users other than its owner may read or write.

    Raises
    ------
    AccessError
        naming the file, its mode and the fix.
    """
    import stat

    if not stat.S_ISREG(st.st_mode):
        raise AccessError(f"credentials file {p} is not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise AccessError(
            f"credentials file {p} is readable or writable by other users (mode {mode:04o}); "
            f"make it private with `chmod 600 {p}` (and change the passwords with "
            f"`rtctl credentials --force --out {p}` if others may have read them)"
        )


def load_credentials(path: str | Path, *, require_private: bool = True) -> Credentials:
    """Read and validate a credentials file.

    ``require_private=False`` only for the committed example
    (``config/credentials.example.toml``, world-readable by design).

    Raises
    ------
    AccessError
        missing file (with the command that makes one), a file other users
        may read (with the chmod that fixes it), bad TOML, or a field that
        does not validate (named).
    """
    p = resolve_path(path)
    try:
        with open(p, "rb") as fh:
            if require_private:
                check_private(p, os.fstat(fh.fileno()))  # the opened file itself, not a path raced after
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
    for user in [r.value for r in Role] + ["headset"]:
        lines.append(f'\n[{user}]\nuser = "{user}"\npassword = "{secrets.token_urlsafe(24)}"\n')
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.writelines(lines)
    os.chmod(p, 0o600)
    return p


def _role_puts(access: AccessSettings) -> dict[Role, list[str]]:
    return {
        Role.OPERATOR: access.operator_put,
        Role.SAFETY: access.safety_put,
        Role.SERVICE: access.service_put,
    }


def roles_by_key(keys: Keys, access: AccessSettings) -> dict[str, frozenset[Role]]:
    """Which roles may put on each exact (wildcard-free) key: what the gateway checks against."""
    out: dict[str, set[Role]] = {}
    for role, suffixes in _role_puts(access).items():
        for s in suffixes:
            if "*" not in s:
                out.setdefault(f"{keys.prefix}/{s}", set()).add(role)
    return {k: frozenset(v) for k, v in out.items()}


def acl_config(keys: Keys, access: AccessSettings, credentials: Credentials) -> dict[str, Any]:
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
    if credentials.headset is not None:
        # the AR bridge: reads everything, serves the AR scene (a queryable), puts nothing
        rules.append(
            {
                "id": "headset_serve",
                "messages": ["declare_queryable", "reply"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [keys.ar_scene],
            }
        )
        subjects.append({"id": "headset", "usernames": [credentials.headset.user]})
        policies.append(
            {
                "id": "headset_policy",
                "subjects": ["headset"],
                "rules": ["subscribe", "query", "receive", "headset_serve"],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def relayed_puts(keys: Keys, bus: BusSettings) -> list[str]:
    """Keys that may arrive at the service over its link to the router (puts of other hosts' nodes)."""
    suffixes = [*bus.access.operator_put, *bus.access.safety_put, *bus.router.relayed_service_put]
    return [f"{keys.prefix}/{s}" for s in suffixes]


def service_acl_via_router(keys: Keys, bus: BusSettings, credentials: Credentials) -> dict[str, Any]:
    """The service's ACL when it sits behind a router: the desk ACL plus a policy for the router's link.

    The router authenticated each node and applied the per-user ACL
    (:func:`acl_config`); on its one link to the service everything arrives
    under the router's Zenoh id.  That link may carry only what other
    hosts' nodes put (:func:`relayed_puts`) and operator, safety and
    service liveliness tokens: a forged robot/state, safety/state, event or
    plan never reaches the service's subscribers, whatever the router does.
    """
    acl = acl_config(keys, bus.access, credentials)
    acl["rules"] = [
        *acl["rules"],
        {
            "id": "relayed_put",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": relayed_puts(keys, bus),
        },
        {
            "id": "relayed_token",
            "messages": ["liveliness_token"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.alive(f"{r.value}/**") for r in Role],
        },
    ]
    acl["subjects"] = [*acl["subjects"], {"id": "router", "zids": [bus.router.zid]}]
    acl["policies"] = [
        *acl["policies"],
        {
            "id": "router_policy",
            "subjects": ["router"],
            "rules": ["subscribe", "query", "receive", "relayed_put", "relayed_token"],
        },
    ]
    return acl


def service_access_control(bus: BusSettings, credentials: Credentials) -> dict[str, Any]:
    """The service session's ACL: :func:`acl_config`, behind a router :func:`service_acl_via_router`."""
    keys = Keys(bus.key_prefix)
    if bus.router.endpoints:
        return service_acl_via_router(keys, bus, credentials)
    return acl_config(keys, bus.access, credentials)


def open_service_session(
    bus: BusSettings,
    credentials: Credentials | None = None,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
) -> "zenoh.Session":
    """Open the service's enforcing session: peers' passwords checked, :func:`service_access_control` applied.

    ``credentials`` default: read ``[bus.access] credentials_file`` (when access control is on).
    """
    if bus.access.enabled and credentials is None:
        credentials = load_credentials(bus.access.credentials_file)
    acl = service_access_control(bus, credentials) if credentials is not None and bus.access.enabled else None
    return open_session(
        bus, Role.SERVICE, credentials, enforce=True, listen=listen, connect=connect, access_control=acl
    )


def router_listen(bus: BusSettings) -> list[str]:
    """Where the router listens: ``[bus.router] listen``, else the port of each endpoint on every address."""
    if bus.router.listen:
        return list(bus.router.listen)
    out = []
    for e in bus.router.endpoints:
        proto, _, rest = e.partition("/")
        out.append(f"{proto}/0.0.0.0:{rest.rsplit(':', 1)[1]}")
    return sorted(set(out))


def open_router(
    bus: BusSettings, credentials: Credentials | None, *, listen: list[str] | None = None
) -> "zenoh.Session":
    """Open the Zenoh router of a several-machine deployment (``rtctl router``).

    Router mode, Zenoh id ``[bus.router] zid`` (the service trusts that id's
    link), every node's user/password checked against the credentials (a
    wrong or missing one: the link is refused, nothing is delivered), and
    the per-user ACL of :func:`acl_config` on every link.
    """
    import zenoh

    listen = router_listen(bus) if listen is None else listen
    if not listen:
        raise AccessError("the router needs [bus.router] endpoints (or listen) to listen on")
    extra: dict[str, Any] = {
        "mode": "router",
        "id": bus.router.zid,
        "scouting/gossip/enabled": False,
        "transport/link/tx/lease": int(round(bus.lease_s * 1000)),
    }
    if not bus.access.enabled:
        return zenoh.open(zenoh_config(bus, listen=listen, connect=[], extra_json5=extra))
    if credentials is None:
        credentials = load_credentials(bus.access.credentials_file)
    extra["access_control"] = acl_config(Keys(bus.key_prefix), bus.access, credentials)
    with tempfile.TemporaryDirectory(prefix="rtctl-zenoh-router-") as tmp:
        extra["transport/auth/usrpwd"] = {"dictionary_file": private_dictionary_file(tmp, credentials)}
        return zenoh.open(zenoh_config(bus, listen=listen, connect=[], extra_json5=extra))


def describe_acl(acl: Mapping[str, Any]) -> str:
    """Readable summary of an ACL (for `rtctl credentials --show-acl`)."""
    return json.dumps(acl, indent=2)
