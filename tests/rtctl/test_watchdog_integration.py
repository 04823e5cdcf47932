"""Killing the control-loop process (kill -9, mid-motion) halts the simulated arm through the RTDE
watchdog: the controller stops the program (runtime_state leaves PLAYING), the TCP comes to rest
and no servoL arrives any more."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from motion_rig import CONDITION_TIMEOUT_S, at_rest, poll, wait_sim_time

pytestmark = pytest.mark.integration

CLIENT = Path(__file__).with_name("fault_client.py")
REPO = Path(__file__).resolve().parents[2]


def test_killing_the_loop_process_halts_the_arm_through_the_watchdog(sim, sim_override, tmp_path, config_for):
    cfg = config_for(sim)
    report = tmp_path / "stream.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    with open(tmp_path / "stream.log", "wb") as log:
        child = subprocess.Popen(
            [sys.executable, str(CLIENT), "stream", str(sim_override), sim.host, str(report)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=REPO,
        )
    try:
        # the child reports once the arm moves (imports + connect take a few seconds on a loaded machine)
        poll(
            lambda: report.exists() and json.loads(report.read_text()),
            bool,
            timeout_s=60.0,
            what="the loop process streaming",
        )
        assert json.loads(report.read_text()).get("moving"), (tmp_path / "stream.log").read_text()[-2000:]
        moving = sim.state()
        assert moving["runtime_state"] == 2 and moving["tcp_speed_m_s"] > 0.01, moving
        assert moving["watchdog_min_hz"] == cfg.arm.watchdog_min_frequency_hz
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=CONDITION_TIMEOUT_S)
        # within 1/f of the last input the controller stops the program and brakes the arm
        stopped = poll(
            sim.state,
            lambda s: s["runtime_state"] != 2,
            timeout_s=1.0 / cfg.arm.watchdog_min_frequency_hz + CONDITION_TIMEOUT_S,
            what="program stopped by the watchdog",
        )
        events = [text for _, text in json.loads(sim.sim("events"))]
        assert any(text.startswith("program stopped: RTDE watchdog") for text in events), events
        rest = poll(sim.state, at_rest, what="TCP at rest")
        assert rest["mode"] in ("idle", "halted")
        later = wait_sim_time(sim, 0.3)
        assert later["servo_commands"] == rest["servo_commands"] == stopped["servo_commands"]
        assert later["tcp_pose"] == rest["tcp_pose"]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=CONDITION_TIMEOUT_S)
