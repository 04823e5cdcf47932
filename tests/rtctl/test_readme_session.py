"""README's three-terminal session, as processes: `rtctl sim`, `rtctl run`, `rtctl send` (operator and
safety)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (rootdir conftest)
from waiting import wait_until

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


def test_desk_session_select_arm_go_stop_reset(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    creds = generate_credentials(tmp_path / "credentials.toml")
    with SimulatorProcess() as sim:
        override = tmp_path / "desk.toml"
        # README's desk.toml, with the simulator tests' tolerance for a stalled stream (SIM_TEST_OVERRIDE:
        # the arm-state age); a fresh-clone run once stopped here on a 102 ms old arm state against the
        # default 100 ms
        state_age_s = SIM_TEST_OVERRIDE["loop"]["max_state_age_s"]
        desk = (REPO / "config/examples/desk.toml").read_text().replace("127.0.0.2", sim.host)
        assert "[loop]" not in desk
        override.write_text(desk + f"\n[loop]\nmax_state_age_s = {state_age_s}\n"
                            + f'\n[bus]\nservice_endpoints = ["tcp/127.0.0.1:{port}"]\n'
                            f'[bus.access]\ncredentials_file = "{creds}"\n'
                            f'[safety]\naudit_path = "{tmp_path / "audit.jsonl"}"\n')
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
            deadline = time.monotonic() + 20
            while (r := send("operator", "arm")).returncode != 0:  # until the service has seen the token
                assert time.monotonic() < deadline, r.stdout + r.stderr + _stops(tmp_path / "audit.jsonl")
            go = send("operator", "go")
            # a refusal here once came under load, from stopped: name the stop (the audit log has it)
            assert go.returncode == 0, go.stdout + go.stderr + _stops(tmp_path / "audit.jsonl")
            # the simulator is another process: its state is read over the dashboard, no event to wait on
            stops = lambda: _stops(tmp_path / "audit.jsonl")  # noqa: E731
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
