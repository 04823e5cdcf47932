"""`rtctl bench soak` in its CI form (2 minutes): procedures go on, nothing is lost, the service stays up."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_runner import run_bench  # a module beside this test

REPO = Path(__file__).resolve().parents[3]


@pytest.mark.integration
def test_two_minute_soak_loses_no_command_and_no_audit_record(tmp_path):
    data, run = run_bench("soak", ["--minutes", "2", "--voice-every", "4"], tmp_path, timeout_s=600)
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
