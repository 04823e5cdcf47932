"""README's three-terminal session, as processes: `rtctl sim`, `rtctl run`, `rtctl send` (operator and
safety)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from sim_tolerances import SIM_TEST_OVERRIDE, flat_sections  # tests/ is on sys.path (rootdir conftest)
from waiting import wait_until

from rtctl.config_file import write_toml
from rtctl.protocol.bus import Role, open_session
from rtctl.sim.process import SimulatorProcess
from safety.access import generate_credentials, load_credentials
from safety.liveliness import declare_node_token

REPO = Path(__file__).resolve().parents[2]
MOVE_TIMEOUT_S = 20.0  # go -> the simulated arm moving, on a loaded 2-core machine
REST_TIMEOUT_S = 5.0  # stop -> at rest: braking takes well under a second


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rtctl.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env=dict(os.environ, PYTHONPATH=str(REPO)))


@pytest.mark.integration
def _stops(audit_path) -> str:
    """The stop, fault and transition records of the service's audit log (for a failure message)."""
    if not audit_path.exists():
        return f"\n(no audit log at {audit_path})"
    kinds = ('"kind":"stop"', '"kind":"fault"', '"kind":"transition"')  # the log's compact JSON
    lines = [ln for ln in audit_path.read_text().splitlines() if any(k in ln for k in kinds)]
    return "\naudit stops / faults / transitions:\n" + "\n".join(lines[-10:])


def _sim_events(sim: SimulatorProcess) -> str:
    """The simulator's last events (a watchdog or protective stop is told there), for a failure message."""
    try:
        events = json.loads(sim.sim("events"))[-10:]
        return "\nsimulator events:\n" + "\n".join(f"{t:.3f} {e}" for t, e in events)
    except (OSError, ValueError) as exc:
        return f"\n(simulator events not read: {exc})"


def test_desk_session_select_arm_go_stop_reset(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    creds = generate_credentials(tmp_path / "credentials.toml")
    sim_cfg = write_toml(tmp_path / "sim.toml", {"simulator": SIM_TEST_OVERRIDE["simulator"]})
    with SimulatorProcess(config=str(sim_cfg)) as sim:
        # README's desk.toml with the simulator tests' tolerances for a loaded machine layered over it
        # (SIM_TEST_OVERRIDE: the arm-state age and the RTDE watchdog; a CI run once lost the control
        # script to a 100 ms stall under the default 10 Hz watchdog, a stop in idle before 'arm')
        desk = tomllib.loads((REPO / "config/examples/desk.toml").read_text().replace("127.0.0.2", sim.host))
        assert "loop" not in desk and "watchdog_min_frequency_hz" not in desk["arm"]
        sections = flat_sections(desk)
        for name, table in SIM_TEST_OVERRIDE.items():
            sections[name] = {**sections.get(name, {}), **table}
        sections["bus"] = {"service_endpoints": [f"tcp/127.0.0.1:{port}"]}
        sections["bus.access"] = {"credentials_file": str(creds)}
        sections["safety"] = {"audit_path": str(tmp_path / "audit.jsonl")}
        override = write_toml(tmp_path / "desk.toml", sections)
        reg = _cli("register", "--from-files", "config/plans/markers_plan.csv",
                   "config/plans/markers_robot_demo.csv", "--json")
        assert reg.returncode == 0, reg.stderr
        (tmp_path / "reg.json").write_text(reg.stdout)
        service = subprocess.Popen(
            [sys.executable, "-m", "rtctl.cli", "run", "--config", str(override), "--plan",
             "config/plans/demo_plan.toml", "--registration", str(tmp_path / "reg.json")],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=dict(os.environ, PYTHONPATH=str(REPO)))
        try:
            assert "service up" in service.stdout.readline()
            # the safety officer's console is present (arming needs it)
            from rtctl.config import load_config
            from rtctl.protocol.bus import Keys

            cfg = load_config(override)
            sf = open_session(cfg.bus, Role.SAFETY, load_credentials(creds))
            token = declare_node_token(sf, Keys(cfg.bus.key_prefix), Role.SAFETY, "desk")
            send = lambda *a: _cli("send", *a, "--config", str(override))  # noqa: E731
            assert send("operator", "FG2").returncode == 0
            stops = lambda: _stops(tmp_path / "audit.jsonl") + _sim_events(sim)  # noqa: E731
            deadline = time.monotonic() + 20
            while (r := send("operator", "arm")).returncode != 0:  # until the service has seen the token
                assert time.monotonic() < deadline, r.stdout + r.stderr + stops()
            go = send("operator", "go")
            # a refusal here once came under load, from stopped: name the stop (the audit log has it)
            assert go.returncode == 0, go.stdout + go.stderr + stops()
            # the simulator is another process: its state is read over the dashboard, no event to wait on
            speed = lambda: sim.state()["tcp_speed_m_s"]  # noqa: E731
            wait_until(lambda: speed() > 0, MOVE_TIMEOUT_S, "the arm moving", detail=stops)
            assert send("safety", "stop").returncode == 0
            wait_until(lambda: speed() == 0, REST_TIMEOUT_S, "the arm at rest", detail=stops)
            assert send("operator", "reset").returncode != 0  # only the safety officer resets
            assert send("safety", "reset").returncode == 0
            token.undeclare()
            sf.close()
        finally:
            service.terminate()
            out, _ = service.communicate(timeout=20)
        assert service.returncode == 0, out
        verify = _cli("audit", "verify", str(tmp_path / "audit.jsonl"))
        assert verify.returncode == 0, verify.stdout + verify.stderr
