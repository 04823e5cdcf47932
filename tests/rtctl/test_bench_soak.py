"""`rtctl bench soak` in its CI form (2 minutes): procedures go on, nothing is lost, the service stays up."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (rootdir conftest)

from rtctl.config_file import write_toml

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.integration
def test_two_minute_soak_loses_no_command_and_no_audit_record(tmp_path):
    # the simulator tests' tolerance for a stalled stream on a loaded machine (conftest)
    override = write_toml(tmp_path / "loaded.toml", SIM_TEST_OVERRIDE)
    out = tmp_path / "soak.json"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtctl.cli",
            "bench",
            "soak",
            "--minutes",
            "2",
            "--voice-every",
            "4",
            "--config",
            str(override),
            "--json",
            str(out),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert out.exists(), run.stdout + run.stderr
    data = json.loads(out.read_text())
    assert data["error"] is None, data["error"]
    assert data["service_alive"] and data["service_exit_code"] == 0, data["service_output_tail"]
    assert data["commands_lost"] == 0, data["lost_seqs"]
    assert data["audit_verified"], data["audit_verify_message"]
    outcomes = data["outcomes"]
    # the procedures went on: needles reached their targets or were stopped on purpose and reset
    assert outcomes.get("completed", 0) + outcomes.get("stopped_by_safety_officer", 0) >= 2, (
        outcomes,
        data["unasked_stop_reasons"],
    )
    assert outcomes.get("selected_by_voice", 0) >= 1, data["voice_errors"]
    assert run.returncode == 0, run.stdout
