"""`rtctl send ROLE COMMAND` against a real service session (Supervision) on loopback."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from rtctl.cli.console import CommandComposer, ConsoleError
from rtctl.cli.send import outcome_of
from rtctl.config import load_config
from rtctl.protocol.bus import Keys
from rtctl.protocol.language import CommandLanguage
from rtctl.protocol.messages import CommandMessage, SafetyMessage, decode
from safety.access import generate_credentials, load_credentials, open_service_session
from safety.machine import SafetyState
from safety.supervision import Supervision

REPO = Path(__file__).resolve().parents[3]
KEYS = Keys()
TIMEOUT_S = 20.0


def test_composer_operator_and_safety():
    op = CommandComposer("operator", KEYS, CommandLanguage(), "c1", first_seq=10)
    out = op.compose("  alpha alpha three ")
    msg = decode(CommandMessage, out.payload)
    assert (out.key, msg.text, msg.seq, msg.sender) == (KEYS.console_command, "AA3", 11, "c1")
    for bad, needle in (("reset", "safety officer"), ("dance", "not a command"), ("", "empty")):
        with pytest.raises(ConsoleError, match=needle):
            op.compose(bad)
    assert op.seq == 11  # nothing sent, nothing consumed
    sf = CommandComposer("safety", KEYS, CommandLanguage(), "s1", first_seq=0)
    out = sf.compose("stop pedal pressed")
    assert out.key == KEYS.safety_stop and decode(SafetyMessage, out.payload).reason == "pedal pressed"
    assert sf.compose("reset").key == KEYS.safety_reset
    with pytest.raises(ConsoleError, match="only stop and reset"):
        sf.compose("arm")


def test_default_seq_survives_restarts():
    a = CommandComposer("operator", KEYS, CommandLanguage(), "c").compose("arm").seq
    b = CommandComposer("operator", KEYS, CommandLanguage(), "c").compose("arm").seq
    assert b > a  # wall-clock microseconds: a restarted console is never taken for a replay


def test_outcome_matching():
    from rtctl.protocol.messages import EventMessage

    ev = EventMessage(
        time_s=1.0, kind="refusal", code="go_in_idle", message="go refused", details={"sender": "s", "seq": 5}
    )
    assert outcome_of(ev, "s", 5) == (False, "REFUSED: go refused <go_in_idle>")
    assert outcome_of(ev, "s", 6) is None and outcome_of(ev, "x", 5) is None
    admitted = ev.model_copy(update={"kind": "info", "code": "admitted"})
    assert outcome_of(admitted, "s", 5) is None


class ServiceRig:
    """The service's safety side on a free port, with a stand-in loop thread that keeps the arm 'ready'."""

    def __init__(self, tmp_path: Path, **safety):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.creds_path = generate_credentials(tmp_path / "credentials.toml")
        self.override = tmp_path / "override.toml"
        self.override.write_text(
            f'[bus]\nservice_endpoints = ["tcp/127.0.0.1:{port}"]\n'
            f'[bus.access]\ncredentials_file = "{self.creds_path}"\n'
        )
        self.cfg = load_config(self.override, overrides={"safety": safety} if safety else None)
        self.session = open_service_session(self.cfg.bus, load_credentials(self.creds_path))
        self.halts = []
        self.sup = Supervision(
            self.cfg, self.session, self.halts.append, audit_path=str(tmp_path / "audit.jsonl")
        )
        self.sup.start_publisher(rate_hz=200.0)
        i = self.sup.inputs
        i.arm_connected = i.arm_running = i.registration_valid = True
        i.input_times_s = {"robot_state": 0.0, "registration": 0.0}
        self._stop = threading.Event()
        self._loop = threading.Thread(target=self._run, daemon=True)
        self._loop.start()

    def _run(self):
        while not self._stop.wait(0.002):
            self.sup.cycle(0.0)

    def cli(self, *args, stdin=None, **kw):
        return subprocess.run(
            [sys.executable, "-m", "rtctl.cli", *args, "--config", str(self.override)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
            input=stdin,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
            **kw,
        )

    def close(self):
        self._stop.set()
        self._loop.join(5.0)
        self.sup.close()
        self.session.close()


@pytest.fixture
def service(tmp_path):
    rig = ServiceRig(tmp_path, require_safety_console=False)
    yield rig
    rig.close()


@pytest.mark.integration
def test_send_reports_acceptance_and_refusal(service):
    r = service.cli("send", "operator", "go")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "REFUSED" in r.stdout and "go_in_idle" in r.stdout
    r = service.cli("send", "operator", "arm")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "accepted" in r.stdout and service.sup.supervisor.state is SafetyState.ARMED
    r = service.cli("send", "operator", "alpha", "bravo", "three")
    assert r.returncode == 0 and service.sup.dispatcher.selection.target == "AB3"


@pytest.mark.integration
def test_send_safety_stop_and_reset(service):
    r = service.cli("send", "safety", "stop", "--reason", "pedal")
    assert r.returncode == 0, r.stdout + r.stderr
    assert (
        service.sup.supervisor.state is SafetyState.STOPPED and service.halts[-1].source == "safety_officer"
    )
    r = service.cli("send", "operator", "reset")
    assert r.returncode == 2 and "safety officer" in r.stdout
    r = service.cli("send", "safety", "reset")
    assert r.returncode == 0, r.stdout + r.stderr
    assert service.sup.supervisor.state is SafetyState.IDLE


@pytest.mark.integration
def test_send_without_service(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    creds = generate_credentials(tmp_path / "credentials.toml")
    override = tmp_path / "o.toml"
    override.write_text(
        f'[bus]\nservice_endpoints = ["tcp/127.0.0.1:{port}"]\n[bus.access]\ncredentials_file = "{creds}"\n'
    )
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtctl.cli",
            "send",
            "operator",
            "arm",
            "--wait-s",
            "0.5",
            "--config",
            str(override),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert r.returncode == 3 and "no service" in r.stdout
    assert json.loads(json.dumps(r.stdout))  # printable
