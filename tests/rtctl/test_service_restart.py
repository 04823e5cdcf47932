"""A service restarted after a run that never shut down (kill -9 mid-motion) comes up stopped, says why on
the bus, and continues the audit chain; only the safety officer's reset brings it back.  A service restarted
after a clean shutdown comes up idle, as before."""

from __future__ import annotations

import pytest
from service_rig import ServiceRig

from safety.audit import verify_file

pytestmark = pytest.mark.integration


@pytest.fixture
def rig(tmp_path):
    r = ServiceRig(tmp_path)
    yield r
    r.close()


def test_a_restart_after_kill_9_comes_up_stopped_with_the_reason_and_the_chain_continues(rig):
    rig.go()
    before = rig.audit_records()
    rig.restart(kill=True)
    state = rig.query_state()
    assert state is not None and state.state == "stopped", rig.describe()
    assert state.code == "unclean_restart", state
    assert "without shutting down" in state.reason and "safety officer resets" in state.reason, state
    # the operator cannot arm before the safety officer has reset
    n = len(rig.events)
    rig.say("arm")
    refused = rig.wait_event(lambda e: e.kind == "refusal", since=n, what="arm refused while stopped")
    assert refused.code == "arm_in_stopped", refused
    n = len(rig.events)
    rig.reset()
    rig.wait_event(lambda e: e.code == "reset" and e.kind == "transition", since=n, what="the reset")
    assert rig.query_state().state == "idle"
    # one chain across both runs: seq goes on, the new run's first record says how the last one ended
    report = verify_file(rig.audit_path)
    assert report.ok, report
    after = rig.audit_records()
    assert [r["seq"] for r in after] == list(range(len(after)))
    start = next(r for r in after[len(before):] if r["code"] == "service_start")
    assert start["details"]["previous_run_clean"] is False, start
    stop = next(r for r in after[len(before):] if r["kind"] == "stop")
    assert stop["code"] == "unclean_restart", stop


def test_a_restart_after_a_clean_shutdown_comes_up_idle(rig):
    rig.restart(kill=False)
    state = rig.query_state()
    assert state is not None and state.state == "idle", rig.describe()
    records = rig.audit_records()
    start = [r for r in records if r["code"] == "service_start"][-1]
    assert start["details"]["previous_run_clean"] is True, start
