"""`rtctl bench faults` in CI: every fault kind injected while a needle moves, on the running system.

One campaign process runs every fault (one deployment each); each fault kind is then its own test
case on the campaign's JSON, so a failure names the fault.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_runner import run_bench  # a module beside this test

from rtctl.bench_faults import FAULTS

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> dict[str, dict]:
    data, _ = run_bench("faults", [], tmp_path_factory.mktemp("faults"), timeout_s=1500)
    return {row["fault"]: row for row in data["trials"]}


# Known open, named so that none is forgotten (each must pass once fixed):
OPEN = {
    "rtde_dropped": "ur-rtde 1.6.5 segfaults in its own reconnect threads after a dropped connection: the "
    "stop happens, then the service process dies (a process boundary around ur-rtde is the fix)",
    "rtde_delayed": "a stream delayed by twice the state-age limit: the loop halts the arm (servoStop about "
    "300 ms after the delay starts) but no stopped state reaches the bus within the wait; not found yet",
    "service_killed": "a service restarted after kill -9 comes up idle, not stopped with the reason",
}

# the open faults that fail on every run (strict: a pass means it was fixed); the others fail on some
# runs only (ur-rtde's segfault after a drop came in 2 of 3 runs; the delayed stream's stop state is
# seen on some runs) and are not strict
ALWAYS = {"service_killed"}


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
    else:
        assert not row["stopped"], f"{name} must not stop the arm: {row['message']}"
    if name == "service_killed":
        assert row.get("restart_state") == "stopped", row
    else:
        assert row["service_alive"], row
