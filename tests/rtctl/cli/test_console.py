"""`rtctl console`: typed commands reach the service, state changes and refusals show as they happen."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading

import pytest
from test_send import REPO, TIMEOUT_S, ServiceRig  # noqa: E402

from rtctl.cli.console import describe_event, describe_state
from rtctl.protocol.bus import Role
from rtctl.protocol.messages import EventMessage, SafetyStateMessage, encode
from safety.machine import SafetyState
from safety.supervision import Supervision  # noqa: F401  (the service side the console talks to)


def test_describe_state_and_events():
    st = encode(SafetyStateMessage(state="armed", reason="idle -> armed on arm", code="arm", since_s=1.0))
    assert describe_state(st) == "[state] ARMED  (idle -> armed on arm)"
    assert "undecodable" in describe_state(b"{}")
    ref = EventMessage(
        time_s=1.0,
        kind="refusal",
        code="go_in_idle",
        message="go refused in idle: arm first",
        details={"sender": "me", "seq": 1},
    )
    assert describe_event(encode(ref), "me") == "[REFUSED] go refused in idle: arm first  <go_in_idle>"
    assert describe_event(encode(ref), "someone-else") is None  # other consoles' refusals are theirs
    stop = ref.model_copy(update={"kind": "stop", "code": "stop_command", "message": "stop from voice"})
    assert describe_event(encode(stop), "someone-else") == "[STOP] stop from voice"


class ConsoleProcess:
    def __init__(self, rig: ServiceRig, role: str):
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rtctl.cli",
                "console",
                "--role",
                role,
                "--config",
                str(rig.override),
                "--sender",
                f"test-{role}",
            ],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, text: str) -> None:
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def expect(self, needle: str) -> list[str]:
        seen = []
        while True:
            try:
                line = self.lines.get(timeout=TIMEOUT_S)
            except queue.Empty:
                raise AssertionError(f"{needle!r} not printed; got {seen}") from None
            seen.append(line)
            if needle in line:
                return seen

    def close(self) -> int:
        self.proc.stdin.close()
        return self.proc.wait(TIMEOUT_S)


@pytest.fixture
def rig(tmp_path):
    r = ServiceRig(tmp_path)  # require_safety_console on: arming needs the safety console
    yield r
    r.close()


@pytest.mark.integration
def test_operator_and_safety_consoles_drive_the_supervisor(rig):
    op = ConsoleProcess(rig, "operator")
    try:
        op.expect("connected as operator")
        op.send("arm")
        op.expect("no safety console")  # the refusal, shown as it happens
        sf = ConsoleProcess(rig, "safety")
        try:
            sf.expect("connected as safety")
            # the service must have seen the safety console's liveliness token before arming can pass
            tracker = rig.sup.tracker
            while not tracker.alive(Role.SAFETY):
                tracker.changed.clear()
                if not tracker.alive(Role.SAFETY):
                    assert tracker.changed.wait(TIMEOUT_S), "the safety console's token never arrived"
            op.send("arm")
            op.expect("[state] ARMED")
            op.send("alpha alpha three")
            op.expect("active selection AA3")
            op.send("reset")
            op.expect("[not sent] reset is the safety officer's command")
            op.send("go")
            op.expect("[state] MOVING")
            assert rig.sup.dispatcher.selection.target == "AA3"
            sf.send("stop")
            sf.expect("[state] STOPPED")
            op.expect("[STOP]")
            assert rig.sup.supervisor.state is SafetyState.STOPPED and rig.halts
            sf.send("reset")
            sf.expect("[state] IDLE")
        finally:
            assert sf.close() == 0
        # the safety console's token went away with it
        tracker = rig.sup.tracker
        while tracker.alive(Role.SAFETY):
            tracker.changed.clear()
            if tracker.alive(Role.SAFETY):
                assert tracker.changed.wait(TIMEOUT_S), "the safety console's token did not go away"
    finally:
        assert op.close() == 0
