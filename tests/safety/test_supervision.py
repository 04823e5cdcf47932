"""Supervision on a real service session: a peer's commands reach the supervisor, events come back."""

from __future__ import annotations

import json
import queue
import socket
import threading

import pytest

from rtctl.config import load_config
from rtctl.protocol.bus import Keys, Role, open_session
from rtctl.protocol.messages import EventMessage, SafetyStateMessage, decode
from safety.access import generate_credentials, load_credentials, open_service_session
from safety.audit import verify_file
from safety.machine import SafetyEvent, SafetyState
from safety.supervision import Supervision

KEYS = Keys()
TIMEOUT_S = 10.0


def _ready(sup):
    i = sup.inputs
    i.arm_connected = i.arm_running = i.registration_valid = True
    i.input_times_s = {"robot_state": 0.0, "registration": 0.0}


def test_loop_side_without_bus(tmp_path):
    cfg = load_config(overrides={"safety": {"require_safety_console": False}})
    halts, flags = [], []
    sup = Supervision(cfg, None, halts.append, stop_flag=flags.append, audit_path=str(tmp_path / "a.jsonl"))
    _ready(sup)
    for seq, text in enumerate(["arm", "AA3", "go"], start=1):
        sup.intake.admit(KEYS.console_command, json.dumps({"seq": seq, "text": text}))
    res = sup.cycle(0.0)
    assert [d.code for d in res.decisions] == ["ok", "selection", "ok"]
    assert res.decisions[-1].start_motion.target == "AA3"
    assert sup.supervisor.state is SafetyState.MOVING
    # a stop command raises the loop's flag on the calling thread, before any cycle
    sup.intake.admit(KEYS.safety_stop, json.dumps({"seq": 1, "reason": "pedal"}))
    assert [f.code for f in flags] == ["stop_command"]
    sup.on_loop_stop("stop_command", "loop halted on the flag")  # the loop's observer
    assert sup.supervisor.state is SafetyState.STOPPED
    assert sup.supervisor.last_stop.source == "safety_officer"
    assert sup.cycle(0.0).stop is None  # the latched stop was consumed, nothing fires twice
    sup.intake.admit(KEYS.safety_reset, json.dumps({"seq": 2}))
    d = sup.cycle(0.0).decisions[0]
    assert (d.accepted, d.event) == (True, SafetyEvent.RESET)
    sup.close()
    report = verify_file(tmp_path / "a.jsonl")
    assert report.ok and report.kinds["transition"] == 3 and report.kinds["stop"] == 1


def test_loop_stop_without_command(tmp_path):
    cfg = load_config()
    sup = Supervision(cfg, None, lambda r: None, audit_path=str(tmp_path / "a.jsonl"))
    sup.on_loop_stop("arm_state_stale", "the stream froze")
    assert sup.supervisor.last_stop.code == "arm_state_stale" and sup.supervisor.last_stop.source == "loop"
    sup.close()


@pytest.mark.integration
def test_commands_over_zenoh_and_events_back(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = load_config(
        overrides={
            "bus": {"service_endpoints": [f"tcp/127.0.0.1:{port}"]},
            "safety": {"require_safety_console": False},
        }
    )
    creds = load_credentials(generate_credentials(tmp_path / "credentials.toml"))
    service = open_service_session(cfg.bus, creds)
    sup = Supervision(cfg, service, lambda r: None, audit_path=str(tmp_path / "audit.jsonl"))
    sup.start_publisher(rate_hz=200.0)
    _ready(sup)
    stop_loop = threading.Event()

    def fake_loop():
        while not stop_loop.wait(0.002):
            sup.cycle(0.0)

    loop = threading.Thread(target=fake_loop, daemon=True)
    loop.start()
    operator = open_session(cfg.bus, Role.OPERATOR, creds)
    try:
        events: queue.Queue = queue.Queue()
        states: queue.Queue = queue.Queue()
        operator.declare_subscriber(
            KEYS.events, lambda s: events.put(decode(EventMessage, s.payload.to_bytes()))
        )
        operator.declare_subscriber(
            KEYS.safety_state, lambda s: states.put(decode(SafetyStateMessage, s.payload.to_bytes()))
        )
        pub = operator.declare_publisher(KEYS.console_command)
        ready = threading.Event()
        pub.declare_matching_listener(lambda st: st.matching and ready.set())
        assert pub.matching_status.matching or ready.wait(TIMEOUT_S)
        pub.put(json.dumps({"seq": 1, "text": "go", "sender": "t"}))
        pub.put(json.dumps({"seq": 2, "text": "arm", "sender": "t"}))
        seen = []
        while len(seen) < 4:
            e = events.get(timeout=TIMEOUT_S)
            if e.details.get("sender") == "t":
                seen.append((e.kind, e.code, e.details["seq"]))
        # per command: admitted at intake (Zenoh thread), then decided by the loop
        assert sorted(seen, key=lambda e: e[2]) == [
            ("info", "admitted", 1),
            ("refusal", "go_in_idle", 1),
            ("info", "admitted", 2),
            ("transition", "arm", 2),
        ]
        st = states.get(timeout=TIMEOUT_S)
        while st.state != "armed":
            st = states.get(timeout=TIMEOUT_S)
        # the current state can also be asked for
        replies = list(operator.get(KEYS.safety_state, timeout=TIMEOUT_S))
        assert decode(SafetyStateMessage, replies[0].ok.payload.to_bytes()).state == "armed"
    finally:
        stop_loop.set()
        loop.join(TIMEOUT_S)
        operator.close()
        sup.close()
        service.close()
    assert verify_file(tmp_path / "audit.jsonl").ok
