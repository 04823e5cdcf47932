"""Each stop reaction alone, then the supervisor running them every cycle."""

from __future__ import annotations

import threading

import pytest

from rtctl.config import load_config
from safety.machine import SafetyState, StopReason
from safety.reactions import (
    ArmConnectionReaction,
    ArmSafetyStopReaction,
    AuditTrailReaction,
    CommandStopReaction,
    OverrunStreakReaction,
    SafetyConsoleReaction,
    StaleInputReaction,
    StopLatch,
    default_reactions,
    reaction_names,
)

NOW_S = 1000.0


def test_latch_burst_becomes_one_stop_and_empties(ready):
    latch = StopLatch()
    r = CommandStopReaction(latch)
    assert r.evaluate(ready(), NOW_S) is None
    latch.request(StopReason("a", "first", "voice"))
    latch.request(StopReason("b", "second", "safety_officer"))
    assert r.evaluate(ready(), NOW_S).code == "a"
    assert latch.extra_taken == 1
    assert r.evaluate(ready(), NOW_S) is None
    assert r.active_in == frozenset(SafetyState)


def test_latch_from_many_threads_loses_nothing():
    latch = StopLatch()
    n_threads, per_thread = 4, 500

    def push():
        for k in range(per_thread):
            latch.request(StopReason("s", str(k), "t"))

    threads = [threading.Thread(target=push) for _ in range(n_threads)]
    for t in threads:
        t.start()
    taken = 0
    while any(t.is_alive() for t in threads) or latch:
        if latch.take() is not None:
            taken += 1
    for t in threads:
        t.join()
    assert taken + latch.extra_taken == n_threads * per_thread


def test_arm_safety_stop(ready):
    r, i = ArmSafetyStopReaction(), ready()
    assert r.evaluate(i, NOW_S) is None
    i.protective_stopped = True
    assert r.evaluate(i, NOW_S).code == "protective_stop"
    i.emergency_stopped = True  # the stronger one is named
    assert r.evaluate(i, NOW_S).code == "emergency_stop"
    assert SafetyState.IDLE in r.active_in and SafetyState.STOPPED not in r.active_in


def test_arm_connection(ready):
    r, i = ArmConnectionReaction(), ready()
    assert r.evaluate(i, NOW_S) is None
    i.arm_connected = False
    assert r.evaluate(i, NOW_S).code == "arm_disconnected"
    assert r.active_in == {SafetyState.ARMED, SafetyState.MOVING}


def test_overrun_streak(ready):
    r, i = OverrunStreakReaction(max_consecutive=3), ready()
    i.overrun_streak = 2
    assert r.evaluate(i, NOW_S) is None
    i.overrun_streak = 3
    reason = r.evaluate(i, NOW_S)
    assert reason.code == "overrun_streak" and "3 consecutive" in reason.message
    with pytest.raises(ValueError, match="max_consecutive"):
        OverrunStreakReaction(0)


def test_audit_trail_while_armed_or_moving(ready):
    r, i = AuditTrailReaction(), ready()
    assert r.evaluate(i, NOW_S) is None
    i.audit_writable = False
    reason = r.evaluate(i, NOW_S)
    assert reason.code == "audit_unwritable" and "no motion without an audit trail" in reason.message
    assert r.active_in == {SafetyState.ARMED, SafetyState.MOVING}


def test_safety_console_only_while_moving(ready):
    r, i = SafetyConsoleReaction(), ready()
    assert r.evaluate(i, NOW_S) is None
    i.safety_console_alive = False
    assert r.evaluate(i, NOW_S).code == "safety_console_lost"
    assert r.active_in == {SafetyState.MOVING}


def test_stale_input(ready):
    r, i = StaleInputReaction("registration", max_age_s=0.5), ready()
    i.input_times_s = {"registration": NOW_S - 0.4}
    assert r.evaluate(i, NOW_S) is None
    i.input_times_s = {"registration": NOW_S - 0.6}
    reason = r.evaluate(i, NOW_S)
    assert reason.code == "stale_registration" and "600.0 ms old" in reason.message
    i.input_times_s = {}
    assert "never received" in r.evaluate(i, NOW_S).message
    with pytest.raises(ValueError, match="max_age_s"):
        StaleInputReaction("x", 0.0)


def test_default_reactions_follow_config():
    cfg = load_config()
    names = reaction_names(default_reactions(cfg, StopLatch()))
    assert names[0] == "command_stop"  # the stop flag is checked first
    assert "safety_console" in names and "stale_registration" in names
    cfg = load_config(
        overrides={"safety": {"require_safety_console": False, "staleness": {"check_registration": False}}}
    )
    names = reaction_names(default_reactions(cfg, StopLatch()))
    assert "safety_console" not in names and "stale_registration" not in names
    assert "stale_robot_state" in names


@pytest.fixture
def cycling(make_rig, drive_to):
    """A supervisor with the default reactions, and its latch."""
    latch = StopLatch()
    rig = make_rig()
    rig.supervisor.reactions = tuple(default_reactions(load_config(), latch))
    return rig, latch


@pytest.mark.parametrize(
    "spoil,code",
    [
        (lambda i, latch: latch.request(StopReason("stop_command", "stop", "voice")), "stop_command"),
        (lambda i, latch: setattr(i, "protective_stopped", True), "protective_stop"),
        (lambda i, latch: setattr(i, "arm_connected", False), "arm_disconnected"),
        (lambda i, latch: setattr(i, "overrun_streak", 10), "overrun_streak"),
        (lambda i, latch: setattr(i, "audit_writable", False), "audit_unwritable"),
        (lambda i, latch: setattr(i, "safety_console_alive", False), "safety_console_lost"),
        (lambda i, latch: i.input_times_s.pop("robot_state"), "stale_robot_state"),
        (lambda i, latch: i.input_times_s.__setitem__("registration", NOW_S - 5.0), "stale_registration"),
    ],
)
def test_each_source_stops_a_moving_arm_in_one_cycle(cycling, drive_to, ready, spoil, code):
    rig, latch = cycling
    drive_to(rig, SafetyState.MOVING)
    i = ready()
    i.input_times_s = {"robot_state": NOW_S, "registration": NOW_S}
    assert rig.supervisor.cycle(i, NOW_S) is None
    spoil(i, latch)
    reason = rig.supervisor.cycle(i, NOW_S)
    assert reason is not None and reason.code == code
    assert rig.supervisor.state is SafetyState.STOPPED
    assert [h.code for h in rig.halts] == [code]
    # stopped: the condition persists but nothing fires again (no halt per cycle, no audit flood)
    if code != "stop_command":
        assert rig.supervisor.cycle(i, NOW_S) is None
        assert len(rig.halts) == 1


def test_moving_only_reactions_are_quiet_when_armed(cycling, drive_to, ready):
    rig, latch = cycling
    drive_to(rig, SafetyState.ARMED)
    i = ready()
    i.safety_console_alive = False
    i.input_times_s = {}
    assert rig.supervisor.cycle(i, NOW_S) is None
    assert rig.supervisor.state is SafetyState.ARMED


def test_stop_command_in_stopped_halts_again(cycling, drive_to, ready):
    rig, latch = cycling
    drive_to(rig, SafetyState.STOPPED)
    latch.request(StopReason("stop_command", "again", "safety_officer"))
    assert rig.supervisor.cycle(ready(), NOW_S).code == "stop_command"
    assert len(rig.halts) == 1 and rig.supervisor.state is SafetyState.STOPPED
    assert not latch  # nothing stale survives into the next reset
