"""The service from outside: `rtctl sim` and `rtctl run` as processes, the test as Zenoh peers.

:class:`ServiceRig` starts a simulator and the service (README's desk setup, the simulator tests'
tolerances), opens a safety-officer session (with its liveliness token) and an operator session,
and collects everything the service publishes on seed/events and seed/safety/state.  Tests drive
it as the consoles would and wait on what comes back (events with timeouts, never sleeps).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (rootdir conftest)

from rtctl.config_file import write_toml
from rtctl.protocol.bus import Keys, Role, open_session
from rtctl.protocol.messages import (
    CommandMessage,
    EventMessage,
    SafetyMessage,
    SafetyStateMessage,
    decode,
    encode,
)
from rtctl.sim.process import SimulatorProcess
from safety.access import generate_credentials, load_credentials
from safety.liveliness import declare_node_token

REPO = Path(__file__).resolve().parents[2]
TIMEOUT_S = 30.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rtctl.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env=dict(os.environ, PYTHONPATH=str(REPO)))


class ServiceRig:
    """Simulator + `rtctl run` child processes; safety and operator sessions of the test.

    ``sections`` are extra config sections merged over the simulator tests' override.
    """

    def __init__(self, tmp_path: Path, **sections):
        self.tmp_path = tmp_path
        self.audit_path = tmp_path / "audit.jsonl"
        creds = generate_credentials(tmp_path / "credentials.toml")
        cfg: dict[str, dict] = {k: dict(v) for k, v in SIM_TEST_OVERRIDE.items()}
        cfg.setdefault("safety.staleness", {})["check_registration"] = False
        cfg["template"] = {"insertion_speed_mm_s": 10.0}
        cfg["bus"] = {"service_endpoints": [f"tcp/127.0.0.1:{_free_port()}"]}
        cfg["bus.access"] = {"credentials_file": str(creds)}
        cfg["safety"] = {"audit_path": str(self.audit_path)}
        for name, table in sections.items():
            cfg.setdefault(name.replace("__", "."), {}).update(table)
        self.service: subprocess.Popen | None = None
        self.sf = self.op = self.token = self._log_file = None
        self._subs: list = []
        self.sim = SimulatorProcess(config=str(write_toml(tmp_path / "sim.toml", SIM_TEST_OVERRIDE))).start()
        try:
            self._bring_up(tmp_path, cfg, creds)
        except BaseException:  # a rig that never came up stops what it started (no leaked processes)
            self.close()
            raise

    def _bring_up(self, tmp_path: Path, cfg: dict[str, dict], creds: Path) -> None:
        cfg.setdefault("arm", {})["host"] = self.sim.host
        self.override = write_toml(tmp_path / "service.toml", cfg)
        from rtctl.config import load_config

        self.cfg = load_config(self.override)
        self.keys = Keys(self.cfg.bus.key_prefix)
        reg = _cli("register", "--from-files", "config/plans/markers_plan.csv",
                   "config/plans/markers_robot_demo.csv", "--json")
        assert reg.returncode == 0, reg.stderr
        (tmp_path / "reg.json").write_text(reg.stdout)
        self.events: list[EventMessage] = []
        self.states: list[SafetyStateMessage] = []
        self._cond = threading.Condition()
        self.service_log = tmp_path / "service.log"
        self._log_file = open(self.service_log, "wb")
        self.creds = load_credentials(creds)
        self.seq = int(time.time() * 1000)  # increasing across service restarts
        self._start_process()  # first: the test's sessions connect to its endpoint
        self.sf = open_session(self.cfg.bus, Role.SAFETY, self.creds)
        self.op = open_session(self.cfg.bus, Role.OPERATOR, self.creds)
        self._subs = [
            self.sf.declare_subscriber(self.keys.events, self._on_event),
            self.sf.declare_subscriber(self.keys.safety_state, self._on_state),
        ]
        self.token = declare_node_token(self.sf, self.keys, Role.SAFETY, "test-console")
        self._wait_up()

    # ------------------------------------------------------------------ processes
    def _start_process(self) -> None:
        self.service = subprocess.Popen(
            [sys.executable, "-m", "rtctl.cli", "run", "--config", str(self.override), "--plan",
             "config/plans/demo_plan.toml", "--registration", str(self.tmp_path / "reg.json")],
            cwd=REPO, stdout=self._log_file, stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONPATH=str(REPO), PYTHONFAULTHANDLER="1"))

    def restart(self, kill: bool) -> None:
        """End the service (SIGKILL when ``kill``, else SIGTERM: a clean shutdown) and start it again on
        the same config, plan, registration and audit log; returns once it answers again."""
        assert self.service is not None
        if kill:
            self.service.kill()
        else:
            self.service.terminate()
        self.service.wait(timeout=30)
        self._start_process()
        self._wait_up()

    def _wait_up(self) -> None:
        deadline = time.monotonic() + TIMEOUT_S
        # up once its queryable answers both sessions (it prints "service up" before it listens)
        while self.query_state(1.0) is None or self.query_state(1.0, self.op) is None:
            assert self.alive(), self.log_text()
            assert time.monotonic() < deadline, (
                "the service never answered on seed/safety/state\n" + self.log_text()
            )

    def log_text(self) -> str:
        return self.service_log.read_text(errors="replace")[-4000:]

    def alive(self) -> bool:
        return self.service is not None and self.service.poll() is None

    # ------------------------------------------------------------------ bus
    def _on_event(self, sample) -> None:
        msg = decode(EventMessage, sample.payload.to_bytes())
        with self._cond:
            self.events.append(msg)
            self._cond.notify_all()

    def _on_state(self, sample) -> None:
        msg = decode(SafetyStateMessage, sample.payload.to_bytes())
        with self._cond:
            self.states.append(msg)
            self._cond.notify_all()

    def say(self, text: str, sender: str = "test-op") -> None:
        self.seq += 1
        self.op.put(self.keys.console_command, encode(CommandMessage(seq=self.seq, text=text, sender=sender)))

    def safety(self, key: str, reason: str = "", sender: str = "test-safety") -> None:
        self.seq += 1
        self.sf.put(key, encode(SafetyMessage(seq=self.seq, reason=reason, sender=sender)))

    def stop(self, reason: str = "", sender: str = "test-safety") -> None:
        self.safety(self.keys.safety_stop, reason, sender)

    def reset(self) -> None:
        self.safety(self.keys.safety_reset)

    def query_state(self, timeout_s: float = 2.0, session=None) -> SafetyStateMessage | None:
        """seed/safety/state through the service's queryable (None: no answer in ``timeout_s``)."""
        for reply in (session or self.sf).get(self.keys.safety_state, timeout=timeout_s):
            try:
                return decode(SafetyStateMessage, reply.ok.payload.to_bytes())
            except Exception:  # an error reply
                return None
        return None

    def wait_event(self, pred, timeout_s: float = TIMEOUT_S, what: str = "an event", since: int = 0):
        """The first event (index >= ``since``) for which ``pred`` holds."""
        return self._wait(self.events, pred, timeout_s, what, since)

    def wait_state(self, want: str, timeout_s: float = TIMEOUT_S, since: int = 0) -> SafetyStateMessage:
        return self._wait(self.states, lambda s: s.state == want, timeout_s, f"safety state {want}", since)

    def _wait(self, items: list, pred, timeout_s: float, what: str, since: int):
        deadline = time.monotonic() + timeout_s
        i = since
        with self._cond:
            while True:
                while i < len(items):
                    if pred(items[i]):
                        return items[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {what} within {timeout_s} s; events:\n{self.describe()}")
                self._cond.wait(left)

    def describe(self) -> str:
        tail = [f"{e.kind} {e.code}: {e.message}" for e in self.events[-25:]]
        try:
            sim_events = "\n".join(str(e) for e in json.loads(self.sim.sim("events"))[-12:])
        except Exception as exc:  # the simulator may be gone
            sim_events = f"(simulator unreachable: {exc})"
        return ("\n".join(tail) + f"\n--- simulator events ---\n{sim_events}"
                + f"\n--- service log ---\n{self.log_text()}")

    def go(self, target: str = "FG2", timeout_s: float = TIMEOUT_S) -> None:
        """Select, arm (once the service sees the safety console), go; returns once the arm moves."""
        self.say(target)
        deadline = time.monotonic() + timeout_s
        while True:  # until the service has seen the safety console's token
            n = len(self.events)
            self.say("arm")
            ev = self.wait_event(lambda e: e.code in ("arm",) or e.kind == "refusal", since=n,
                                 what="arm accepted or refused")
            if ev.code in ("arm", "arm_in_armed"):  # armed now (after an arrival it stays armed)
                break
            assert time.monotonic() < deadline, self.describe()
            time.sleep(0.1)  # the liveliness token takes a moment to reach the service (poll, bounded)
        n = len(self.events)
        self.say("go")
        self.wait_event(lambda e: e.code == "go", since=n, what="go accepted")
        deadline = time.monotonic() + timeout_s
        while self.sim.state()["tcp_speed_m_s"] < 0.005:
            assert time.monotonic() < deadline, "the arm never moved\n" + self.describe()
            time.sleep(0.02)

    def audit_records(self) -> list[dict]:
        return [json.loads(ln) for ln in self.audit_path.read_text().splitlines() if ln.strip()]

    def close(self) -> None:
        """End what the rig started (also after a start that failed half-way)."""
        try:
            if self.token is not None:
                self.token.undeclare()
            for s in self._subs:
                s.undeclare()
        finally:
            if self.service is not None and self.service.poll() is None:
                self.service.terminate()
                try:
                    self.service.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    self.service.kill()
                    self.service.wait(timeout=5)
            for closable in (self._log_file, self.sf, self.op):
                if closable is not None:
                    closable.close()
            self.sim.stop()
