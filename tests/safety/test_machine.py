"""The supervisor's table: every (state, event) pair accepted or refused, every guard, the halt-first rule."""

from __future__ import annotations

import itertools

import pytest

from rtctl.protocol.bus import Role
from safety.machine import GUARDS, TABLE, SafetyEvent, SafetyState, StopReason, allowed_pairs

PAIRS = list(itertools.product(SafetyState, SafetyEvent))
ALLOWED = allowed_pairs()


def _ask(rig, event, inputs, role=Role.SAFETY):
    if event is SafetyEvent.STOP:
        return rig.supervisor.stop(StopReason("test_stop", "stop asked by the test", "test"))
    return rig.supervisor.request(event, inputs, role=role)


def test_table_covers_the_design():
    assert set(ALLOWED) == {
        (SafetyState.IDLE, SafetyEvent.ARM),
        (SafetyState.ARMED, SafetyEvent.DISARM),
        (SafetyState.ARMED, SafetyEvent.GO),
        (SafetyState.MOVING, SafetyEvent.ARRIVED),
        (SafetyState.IDLE, SafetyEvent.STOP),
        (SafetyState.ARMED, SafetyEvent.STOP),
        (SafetyState.MOVING, SafetyEvent.STOP),
        (SafetyState.STOPPED, SafetyEvent.STOP),
        (SafetyState.STOPPED, SafetyEvent.RESET),
    }
    for row in TABLE:
        for g in row.guards:
            assert g in GUARDS, f"row {row} names unknown guard {g}"


@pytest.mark.parametrize("state,event", [p for p in PAIRS if p in ALLOWED], ids=lambda v: v.value)
def test_allowed_pair_is_accepted(state, event, make_rig, drive_to, ready):
    rig = make_rig()
    drive_to(rig, state)
    out = _ask(rig, event, ready())
    row = ALLOWED[(state, event)]
    assert out.accepted, out
    assert rig.supervisor.state is (row.dest or state)
    assert out.source is state and out.state is rig.supervisor.state
    if event is SafetyEvent.STOP:
        assert len(rig.halts) == 1 and rig.halts[0].code == "test_stop"
        assert [r[0] for r in rig.records] == ["stop"]
    else:
        assert rig.halts == []
        assert [r[0] for r in rig.records] == ["transition"]
        assert rig.records[0][3]["from"] == state.value and rig.records[0][3]["to"] == row.dest.value


@pytest.mark.parametrize("state,event", [p for p in PAIRS if p not in ALLOWED], ids=lambda v: v.value)
def test_other_pair_is_refused_with_reason_and_no_change(state, event, make_rig, drive_to, ready):
    rig = make_rig()
    drive_to(rig, state)
    before = rig.supervisor.snapshot
    out = _ask(rig, event, ready())
    assert not out.accepted
    assert out.code == f"{event.value}_in_{state.value}"
    assert out.message.startswith(f"{event.value} refused in {state.value}:") and len(out.message) > 25
    assert rig.supervisor.state is state and out.state is state
    assert rig.supervisor.snapshot is before
    assert rig.halts == []
    assert rig.records == [
        ("refusal", out.code, out.message, {"state": state.value, "event": event.value, "role": "safety"})
    ]


# how to make each guard fail: mutate the inputs, or ask as another role
FAILING = {
    "arm_connected": lambda i: setattr(i, "arm_connected", False),
    "arm_running": lambda i: setattr(i, "arm_running", False),
    "no_protective_stop": lambda i: setattr(i, "protective_stopped", True),
    "no_emergency_stop": lambda i: setattr(i, "emergency_stopped", True),
    "registration_valid": lambda i: setattr(i, "registration_valid", False),
    "no_fault": lambda i: setattr(i, "fault_active", True),
    "audit_writable": lambda i: setattr(i, "audit_writable", False),
    "safety_console_present": lambda i: setattr(i, "safety_console_alive", False),
    "target_selected": lambda i: setattr(i, "target_selected", False),
    "target_reachable": lambda i: setattr(i, "target_reachable", False),
    "motion_finished": lambda i: setattr(i, "motion_finished", False),
}
GUARDED = [(row, src, g) for row in TABLE for src in row.sources for g in row.guards]


@pytest.mark.parametrize("row,source,guard", GUARDED, ids=lambda v: getattr(v, "value", None) or str(v)[:12])
def test_each_guard_refuses_alone(row, source, guard, make_rig, drive_to, ready):
    rig = make_rig()
    drive_to(rig, source)
    inputs, role = ready(), Role.SAFETY
    if guard == "safety_officer":
        role = Role.OPERATOR
    else:
        FAILING[guard](inputs)
    out = rig.supervisor.request(row.event, inputs, role=role)
    assert not out.accepted
    assert out.code == GUARDS[guard].code
    assert GUARDS[guard].sentence in out.message
    assert rig.supervisor.state is source
    assert rig.halts == []
    assert [r[:2] for r in rig.records] == [("refusal", out.code)]


def test_safety_console_guard_off_when_not_required(make_rig, drive_to, ready):
    rig = make_rig(require_safety_console=False)
    i = ready()
    i.safety_console_alive = False
    assert rig.supervisor.request(SafetyEvent.ARM, i).accepted


def test_reset_only_by_safety_officer_and_only_when_recovered(make_rig, drive_to, ready):
    rig = make_rig()
    drive_to(rig, SafetyState.STOPPED)
    i = ready()
    for role in (Role.OPERATOR, Role.SERVICE):
        out = rig.supervisor.request(SafetyEvent.RESET, i, role=role)
        assert (out.accepted, out.code) == (False, "not_safety_officer")
    i.protective_stopped = True
    out = rig.supervisor.request(SafetyEvent.RESET, i, role=Role.SAFETY)
    assert (out.accepted, out.code, rig.supervisor.state) == (False, "protective_stop", SafetyState.STOPPED)
    i.protective_stopped = False
    assert rig.supervisor.request(SafetyEvent.RESET, i, role=Role.SAFETY).accepted
    assert rig.supervisor.state is SafetyState.IDLE


def test_halt_runs_first_with_state_already_stopped(make_rig, drive_to, ready):
    rig = make_rig()
    drive_to(rig, SafetyState.MOVING)
    seen = []

    def halt(reason):
        seen.append((rig.supervisor.state, len(rig.records), reason.code))

    rig.supervisor._halt = halt
    rig.supervisor.stop(StopReason("operator_stop", "stop", "voice"))
    assert seen == [(SafetyState.STOPPED, 0, "operator_stop")]  # nothing recorded before the halt
    assert rig.records[0][:2] == ("stop", "operator_stop")
    assert rig.supervisor.last_stop.code == "operator_stop"


def test_failing_halt_still_leaves_stopped_and_records_fault(make_rig, drive_to, ready):
    rig = make_rig()
    drive_to(rig, SafetyState.MOVING)

    def halt(reason):
        raise ConnectionError("socket closed")

    rig.supervisor._halt = halt
    out = rig.supervisor.stop(StopReason("x", "x", "test"))
    assert out.state is SafetyState.STOPPED and rig.supervisor.state is SafetyState.STOPPED
    assert rig.supervisor.halt_failed
    assert ("fault", "halt_failed") in [r[:2] for r in rig.records]
    # the arm can still be reset once recovered; a later halt that works clears the flag
    rig.supervisor._halt = rig.halts.append
    rig.supervisor.stop(StopReason("again", "again", "test"))
    assert not rig.supervisor.halt_failed and len(rig.halts) == 1


def test_stop_while_stopped_sends_halt_again_without_transition(make_rig, drive_to, ready):
    rig = make_rig()
    drive_to(rig, SafetyState.STOPPED)
    version = rig.supervisor.snapshot.version
    rig.supervisor.stop(StopReason("second", "second stop", "safety_officer"))
    assert len(rig.halts) == 1
    assert rig.supervisor.snapshot.version == version
    assert rig.records[0][0] == "stop" and "halt sent again" in rig.records[0][2]


def test_no_auto_transitions(make_rig, drive_to, ready):
    rig = make_rig()
    model = rig.supervisor._model
    assert not any(name.startswith("to_") for name in dir(model))
    with pytest.raises(AttributeError, match="to_moving"):
        model.trigger("to_moving")
    assert rig.supervisor.state is SafetyState.IDLE


def test_snapshot_changes_on_transitions_only(make_rig, drive_to, ready):
    rig = make_rig()
    s0 = rig.supervisor.snapshot
    rig.supervisor.request(SafetyEvent.GO, ready())  # refused
    assert rig.supervisor.snapshot is s0
    rig.supervisor.request(SafetyEvent.ARM, ready())
    s1 = rig.supervisor.snapshot
    assert (s1.state, s1.code, s1.version) == (SafetyState.ARMED, "arm", s0.version + 1)
