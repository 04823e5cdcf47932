"""Roles on a real Zenoh bus (peers on loopback, multicast off): ACL at ingress, passwords, liveliness."""

from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from rtctl.protocol.bus import AccessError, AccessSettings, BusSettings, Credentials, Keys, Role, open_session
from rtctl.protocol.language import CommandLanguage
from safety.access import (
    acl_config,
    generate_credentials,
    load_credentials,
    open_service_session,
    roles_by_key,
)
from safety.gateway import CommandIntake
from safety.liveliness import PresenceTracker, declare_node_token, watch
from safety.machine import SafetyState
from safety.reactions import SafetyConsoleReaction, StopLatch

REPO = Path(__file__).resolve().parents[2]
KEYS = Keys()
TIMEOUT_S = 10.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- pure parts
def test_generate_and_load_credentials(tmp_path):
    path = generate_credentials(tmp_path / "credentials.toml")
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    creds = load_credentials(path)
    assert {creds.of(r).user for r in Role} == {"operator", "safety", "service"}
    assert len({creds.of(r).password for r in Role}) == 3
    with pytest.raises(AccessError, match="exists"):
        generate_credentials(path)
    assert load_credentials(generate_credentials(path, force=True)) != creds


def test_bad_credentials_named(tmp_path):
    with pytest.raises(AccessError, match="rtctl credentials"):
        load_credentials(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[operator]\nuser = "op"\npassword = "short"\n[safety]\nuser="s"\npassword="x:yyyyyyyyyyyyy"\n'
    )
    bad.chmod(0o600)
    with pytest.raises(AccessError) as err:
        load_credentials(bad)
    msg = str(err.value)
    assert "operator.password" in msg and "safety.password" in msg and "service" in msg


def test_example_credentials_file_validates():
    creds = load_credentials(REPO / "config" / "credentials.example.toml", require_private=False)
    assert creds.of(Role.SAFETY).user == "safety"


@pytest.mark.parametrize("mode", [0o644, 0o604, 0o640, 0o660, 0o606])
def test_credentials_readable_by_others_refused_with_the_fix(tmp_path, mode):
    path = generate_credentials(tmp_path / "credentials.toml")
    load_credentials(path)  # 0600 as written
    path.chmod(mode)
    with pytest.raises(AccessError) as err:
        load_credentials(path)
    msg = str(err.value)
    assert str(path) in msg and f"{mode:04o}" in msg and f"chmod 600 {path}" in msg
    path.chmod(0o600)
    assert load_credentials(path).of(Role.SAFETY).user == "safety"


def test_credentials_created_private_even_with_a_permissive_umask(tmp_path):
    old = os.umask(0)
    try:
        path = generate_credentials(tmp_path / "sub" / "credentials.toml")
        assert oct(path.stat().st_mode & 0o777) == "0o600"
        forced = generate_credentials(path, force=True)
        assert oct(forced.stat().st_mode & 0o777) == "0o600"
    finally:
        os.umask(old)


def test_passwords_never_in_repr_or_errors(tmp_path):
    creds = load_credentials(generate_credentials(tmp_path / "credentials.toml"))
    shown = " ".join([repr(creds), str(creds), repr(creds.of(Role.SAFETY)), str(creds.model_fields_set)])
    assert creds.secrets() and not any(p in shown for p in creds.secrets())
    bad = tmp_path / "bad.toml"
    fd = os.open(bad, os.O_WRONLY | os.O_CREAT, 0o600)
    secret = "pass:word-with-colon-xyz"  # invalid (':'): the error names the field, never the value
    with os.fdopen(fd, "w") as fh:
        fh.write(f'[operator]\nuser = "o"\npassword = "{secret}"\n'
                 f'[safety]\nuser = "s"\npassword = "{"s" * 12}"\n'
                 f'[service]\nuser = "v"\npassword = "{"v" * 12}"\n')
    with pytest.raises(AccessError) as err:
        load_credentials(bad)
    assert "operator.password" in str(err.value) and secret not in str(err.value)


def test_acl_generated_from_config():
    creds = load_credentials(REPO / "config" / "credentials.example.toml", require_private=False)
    acl = acl_config(KEYS, AccessSettings(), creds)
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["operator_put"]["key_exprs"] == ["seed/voice/command", "seed/console/command"]
    assert rules["safety_put"]["key_exprs"] == ["seed/safety/stop", "seed/safety/reset"]
    assert rules["operator_token"]["key_exprs"] == ["seed/alive/operator/**"]
    policy = {p["id"]: p for p in acl["policies"]}
    assert "safety_put" not in policy["operator_policy"]["rules"]
    assert roles_by_key(KEYS, AccessSettings())["seed/safety/reset"] == frozenset({Role.SAFETY})


# ---------------------------------------------------------------- real peers
@pytest.fixture
def bus_rig(tmp_path):
    """A service session (enforcing auth + ACL) on a free loopback port: (bus, creds, service, peer)."""
    creds = load_credentials(generate_credentials(tmp_path / "credentials.toml"))
    bus = BusSettings(service_endpoints=[f"tcp/127.0.0.1:{free_port()}"])
    service = open_service_session(bus, creds)
    opened = []

    def peer(role, credentials=creds):
        s = open_session(bus, role, credentials)
        opened.append(s)
        return s

    yield bus, creds, service, peer
    for s in opened:
        s.close()
    service.close()


def _wait_matching(publisher) -> None:
    """Block until the publisher knows a subscriber (the service's), or fail."""
    ready = threading.Event()
    listener = publisher.declare_matching_listener(lambda status: status.matching and ready.set())
    if publisher.matching_status.matching:
        ready.set()
    assert ready.wait(TIMEOUT_S), "the service's subscriber never became visible"
    listener.undeclare()


@pytest.mark.integration
def test_operator_put_on_safety_keys_is_dropped_at_ingress(bus_rig):
    bus, creds, service, peer = bus_rig
    got: queue.Queue = queue.Queue()
    sub = service.declare_subscriber(
        f"{KEYS.prefix}/**", lambda s: got.put((str(s.key_expr), s.payload.to_string()))
    )
    operator = peer(Role.OPERATOR)
    console = operator.declare_publisher(KEYS.console_command)
    _wait_matching(console)
    operator.put(KEYS.safety_stop, "operator stop")
    operator.put(KEYS.safety_reset, "operator reset")
    operator.put(KEYS.robot_state, "operator forging state")
    console.put("sentinel")  # same session and link: FIFO behind the three puts above
    seen = []
    while True:
        key, payload = got.get(timeout=TIMEOUT_S)
        seen.append(key)
        if payload == "sentinel":
            break
    assert seen == [KEYS.console_command]
    # the safety officer's session may put there
    safety = peer(Role.SAFETY)
    stop = safety.declare_publisher(KEYS.safety_stop)
    _wait_matching(stop)
    stop.put("officer stop")
    assert got.get(timeout=TIMEOUT_S) == (KEYS.safety_stop, "officer stop")
    sub.undeclare()


@pytest.mark.integration
def test_operator_reset_never_reaches_the_gateway(bus_rig):
    bus, creds, service, peer = bus_rig
    records = []
    intake = CommandIntake(
        KEYS,
        CommandLanguage(),
        StopLatch(),
        lambda *r: records.append(r),
        roles_by_key=roles_by_key(KEYS, bus.access),
    )
    subs = [service.declare_subscriber(k, intake.on_sample) for k in intake.keys_listened]
    operator = peer(Role.OPERATOR)
    console = operator.declare_publisher(KEYS.console_command)
    _wait_matching(console)
    operator.put(KEYS.safety_reset, json.dumps({"seq": 1, "reason": "operator tries"}))
    operator.put(KEYS.safety_stop, json.dumps({"seq": 2}))
    console.put(json.dumps({"seq": 3, "text": "AA3"}))
    req = intake.inbox.get(timeout=TIMEOUT_S)
    assert (req.seq, req.text, req.role) == (3, "AA3", Role.OPERATOR)
    assert [r[3]["seq"] for r in records] == [3]  # the reset and stop never arrived
    assert not intake.latch
    for s in subs:
        s.undeclare()


@pytest.mark.integration
def test_wrong_password_delivers_nothing(bus_rig):
    bus, creds, service, peer = bus_rig
    got: queue.Queue = queue.Queue()
    sub = service.declare_subscriber(f"{KEYS.prefix}/**", lambda s: got.put(s.payload.to_string()))
    data = creds.model_dump()
    data["operator"]["password"] = "not-the-password-at-all"
    intruder = peer(Role.OPERATOR, Credentials.model_validate(data))
    # nor can a wrong or a missing login read the command keys
    anonymous = open_session(bus.model_copy(update={"access": AccessSettings(enabled=False)}), Role.OPERATOR)
    read: queue.Queue = queue.Queue()
    intruder_subs = [s.declare_subscriber(f"{KEYS.prefix}/**", lambda x: read.put(x.payload.to_string()))
                     for s in (intruder, anonymous)]
    intruder.put(KEYS.console_command, "from intruder")
    anonymous.put(KEYS.console_command, "from anonymous")
    # control: a correct session connected after the intruder is admitted and delivers
    operator = peer(Role.OPERATOR)
    console = operator.declare_publisher(KEYS.console_command)
    _wait_matching(console)
    intruder.put(KEYS.console_command, "from intruder")
    console.put("from operator")
    assert got.get(timeout=TIMEOUT_S) == "from operator"
    assert list(intruder.info.peers_zid()) == [] and list(anonymous.info.peers_zid()) == []
    assert [str(z) for z in service.info.peers_zid()] == [str(operator.zid())]
    assert got.empty()
    # the service publishes on a command key too (a legitimate reader gets it): the intruders read nothing
    reader = peer(Role.SAFETY)
    seen: queue.Queue = queue.Queue()
    reader_sub = reader.declare_subscriber(KEYS.console_command, lambda x: seen.put(x.payload.to_string()))
    probe = service.declare_publisher(KEYS.console_command)
    _wait_matching(probe)
    probe.put("service-side sentinel")
    assert seen.get(timeout=TIMEOUT_S) == "service-side sentinel"
    # what they read is only what they put themselves (Zenoh delivers a session's puts to its own subscribers)
    assert set(read.queue) <= {"from intruder", "from anonymous"}
    for s in (*intruder_subs, reader_sub):
        s.undeclare()
    anonymous.close()
    sub.undeclare()


TOKEN_HOLDER = r"""
import sys, threading
from rtctl.protocol.bus import BusSettings, Keys, Role, open_session
from safety.access import load_credentials
from safety.liveliness import declare_node_token
bus = BusSettings(service_endpoints=[sys.argv[1]])
s = open_session(bus, Role.SAFETY, load_credentials(sys.argv[2]))
tok = declare_node_token(s, Keys(), Role.SAFETY, "console-under-test")
print("ready", flush=True)
threading.Event().wait()  # until killed
"""


def _wait_for(tracker: PresenceTracker, predicate) -> bool:
    while not predicate():
        tracker.changed.clear()
        if predicate():
            return True
        if not tracker.changed.wait(TIMEOUT_S):
            return predicate()
    return True


@pytest.mark.integration
def test_liveliness_loss_of_killed_safety_console_stops_a_moving_arm(
    bus_rig, tmp_path, make_rig, drive_to, ready
):
    bus, creds, service, peer = bus_rig
    tracker = PresenceTracker(KEYS)
    live = watch(service, KEYS, tracker)
    # an operator cannot pose as a safety console
    operator = peer(Role.OPERATOR)
    fake = operator.liveliness().declare_token(KEYS.alive("safety/fake"))
    own = declare_node_token(operator, KEYS, Role.OPERATOR, "op-1")
    assert _wait_for(tracker, lambda: tracker.alive(Role.OPERATOR))
    proc = subprocess.Popen(
        [sys.executable, "-c", TOKEN_HOLDER, bus.service_endpoints[0], str(tmp_path / "credentials.toml")],
        cwd=REPO,
        stdout=subprocess.PIPE,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    try:
        assert proc.stdout.readline().strip() == b"ready"
        assert _wait_for(tracker, lambda: tracker.alive(Role.SAFETY))
        assert tracker.nodes(Role.SAFETY) == ["console-under-test"]  # not "fake"

        rig = make_rig()
        rig.supervisor.reactions = (SafetyConsoleReaction(),)
        drive_to(rig, SafetyState.MOVING)
        inputs = ready()
        inputs.safety_console_alive = tracker.alive(Role.SAFETY)
        assert rig.supervisor.cycle(inputs, 0.0) is None

        proc.kill()
        proc.wait(TIMEOUT_S)
        assert _wait_for(tracker, lambda: not tracker.alive(Role.SAFETY)), "loss of the console not seen"
        inputs.safety_console_alive = tracker.alive(Role.SAFETY)
        reason = rig.supervisor.cycle(inputs, 0.0)
        assert reason.code == "safety_console_lost" and rig.supervisor.state is SafetyState.STOPPED
        assert [h.code for h in rig.halts] == ["safety_console_lost"]
    finally:
        proc.kill()
        proc.wait(TIMEOUT_S)
        fake.undeclare()
        own.undeclare()
        live.undeclare()


def test_router_acls_generated_from_config(tmp_path):
    """The router's ACL has the headset user; the service lets the router's link carry commands only."""
    from safety.access import relayed_puts, router_listen, service_acl_via_router

    creds = load_credentials(generate_credentials(tmp_path / "credentials.toml"))
    assert creds.headset is not None and len(set(creds.secrets())) == 4
    bus = BusSettings(router={"endpoints": ["tcp/169.254.77.1:7447"], "zid": "abc123"})
    acl = acl_config(KEYS, bus.access, creds)
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {p["id"]: p for p in acl["policies"]}
    assert rules["headset_serve"]["key_exprs"] == ["seed/ar/scene"]
    assert not {"operator_put", "safety_put", "service_put"} & set(policy["headset_policy"]["rules"])
    svc = service_acl_via_router(KEYS, bus, creds)
    assert {"id": "router", "zids": ["abc123"]} in svc["subjects"]
    router_rules = {p["id"]: p for p in svc["policies"]}["router_policy"]["rules"]
    relayed = {r["id"]: r for r in svc["rules"]}["relayed_put"]["key_exprs"]
    assert relayed == relayed_puts(KEYS, bus)
    assert set(relayed) == {
        "seed/voice/command", "seed/console/command", "seed/safety/stop", "seed/safety/reset",
        "seed/registration/live",
    }
    assert "service_put" not in router_rules and "service_serve" not in router_rules
    assert router_listen(bus) == ["tcp/0.0.0.0:7447"]
