"""`rtctl bench faults` in CI: every fault kind injected while a needle moves, on the running system.

One campaign process runs every fault (one deployment each); each fault kind is then its own test
case on the campaign's JSON, so a failure names the fault.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (rootdir conftest)

from rtctl.bench_faults import FAULTS
from rtctl.config_file import write_toml

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> dict[str, dict]:
    tmp = tmp_path_factory.mktemp("faults")
    # the simulator tests' tolerance for a stalled stream on a loaded machine (conftest)
    override = write_toml(tmp / "loaded.toml", SIM_TEST_OVERRIDE)
    out = tmp / "faults.json"
    run = subprocess.run(
        [sys.executable, "-m", "rtctl.cli", "bench", "faults", "--config", str(override), "--json", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=1500,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert out.exists(), run.stdout + run.stderr
    return {row["fault"]: row for row in json.loads(out.read_text())["trials"]}


@pytest.mark.parametrize("name", list(FAULTS))
def test_fault_is_detected_the_arm_brakes_within_the_configured_deceleration_and_the_audit_is_complete(
    campaign, name
):
    row = campaign[name]
    assert not row.get("error"), row
    assert row["audit_complete"], row
    if FAULTS[name].must_stop:
        assert row["stopped"], f"{name}: no stop ({row})"
        assert row["message"], row
        if row.get("braking_mm") is not None:
            assert row["braking_mm"] <= row["braking_allowed_mm"], row
    else:
        assert not row["stopped"], f"{name} must not stop the arm: {row['message']}"
    if name == "service_killed":
        assert row.get("restart_state") == "stopped", row
    else:
        assert row["service_alive"], row
