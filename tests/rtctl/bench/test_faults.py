"""`rtctl bench faults` in CI: every fault kind injected while a needle moves, on the running system.

One campaign process runs every fault (one deployment each); each fault kind is then its own test
case on the campaign's JSON, so a failure names the fault.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_runner import run_bench  # a module beside this test

from rtctl.bench.faults import FAULTS

REPO = Path(__file__).resolve().parents[3]
# the first case runs the whole campaign (the module fixture): about 4 min alone on the 2-core machine,
# more under load; the bench process itself is bounded by run_bench's timeout_s
pytestmark = [pytest.mark.integration, pytest.mark.timeout(1600)]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> dict[str, dict]:
    data, _ = run_bench("faults", [], tmp_path_factory.mktemp("faults"), timeout_s=1500)
    return {row["fault"]: row for row in data["trials"]}


# Known open, named so that none is forgotten (each must pass once fixed; strict when it fails on every
# run, so that a pass says it was fixed)
OPEN: dict[str, str] = {}
ALWAYS: set[str] = set()


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.xfail(reason=OPEN[n], strict=n in ALWAYS)) if n in OPEN else n
        for n in FAULTS
    ],
)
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
        # the service's record of its halt for that stop (no time asserted: the bench reports it); the
        # killed service halts nothing itself, and a full audit disk cannot take the record
        if name not in ("service_killed", "audit_disk_full"):
            assert row["servo_stop_sent"] is not None, f"{name}: no halt_sent record for {row['detected_by']}"
    else:
        assert not row["stopped"], f"{name} must not stop the arm: {row['message']}"
    if name == "service_killed":
        assert row.get("restart_state") == "stopped", row
    else:
        assert row["service_alive"], row
