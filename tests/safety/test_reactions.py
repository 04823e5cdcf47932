"""Each stop reaction alone, then the supervisor running them every cycle."""

from __future__ import annotations

import threading
import types

import pytest

from rtctl.config import load_config
from rtctl.protocol.codes import STOP_CODES, StopCode
from safety.machine import SafetyState, StopReason
from safety.reactions import (
    ArmConnectionReaction,
    ArmReactions,
    ArmSafetyStopReaction,
    ArmScriptReaction,
    ArmStateAgeReaction,
    AuditTrailReaction,
    CommandStopReaction,
    LoopStarvedReaction,
    OverrunStreakReaction,
    SafetyConsoleReaction,
    StaleInputReaction,
    StopLatch,
    arm_reactions,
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
    # an arm fault stops in idle too (the table's policy): the safety officer resets before arming
    assert r.active_in == {SafetyState.IDLE, SafetyState.ARMED, SafetyState.MOVING}


def test_script_not_running(ready):
    r, i = ArmScriptReaction(), ready()
    assert r.evaluate(i, NOW_S) is None
    i.arm_running = False
    reason = r.evaluate(i, NOW_S)
    assert reason.code == "script_not_running" and "control script" in reason.message


PERIOD_S = 0.002  # 500 Hz


def test_arm_state_age_waits_one_cycle_after_a_late_wake_up_then_stops(ready):
    causes = []
    r = ArmStateAgeReaction(max_age_s=0.1, period_s=PERIOD_S, stale_cause=lambda: causes.append(1) or "late")
    i = ready()
    i.state_age_s = 0.1
    assert r.evaluate(i, NOW_S) is None  # at the limit: not yet
    i.state_age_s, i.cycle_late_s = 0.12, 0.05  # this cycle itself woke 50 ms late: its own stall
    assert r.evaluate(i, NOW_S) is None and r.deferrals == 1
    i.cycle_late_s = 0.0  # one cycle later the state is still old: the stream is late
    reason = r.evaluate(i, NOW_S)
    assert reason.code == "arm_state_stale" and "120 ms old (limit 100 ms); late" in reason.message
    assert causes == [1]  # the cause is asked only when the reaction fires
    i.state_age_s, i.cycle_late_s = 0.12, 0.0  # a stream late on an on-time cycle stops at once
    assert r.evaluate(i, NOW_S).code == "arm_state_stale" and r.deferrals == 1
    with pytest.raises(ValueError, match="max_age_s"):
        ArmStateAgeReaction(0.0, PERIOD_S)


def test_loop_starved_only_while_streaming(ready):
    r, i = LoopStarvedReaction(max_gap_s=0.1), ready()
    i.cycle_gap_s = 0.15
    assert r.evaluate(i, NOW_S) is None  # not streaming servo targets: nothing went unwatched
    i.streaming = True
    reason = r.evaluate(i, NOW_S)
    assert reason.code == "loop_starved" and "150 ms after its previous cycle" in reason.message
    i.cycle_gap_s = 0.05
    assert r.evaluate(i, NOW_S) is None
    assert r.active_in == {SafetyState.ARMED, SafetyState.MOVING}


def test_the_table_names_every_reaction_code_and_its_policy():
    cfg = load_config()
    reactions = default_reactions(cfg, StopLatch())
    assert all(isinstance(c, StopCode) and info.sentence for c, info in STOP_CODES.items())
    assert set(STOP_CODES) == set(StopCode)
    # a polled condition is checked in the states the table says, never in stopped except the command
    for r in reactions:
        assert r.active_in, r.name
        assert SafetyState.STOPPED not in r.active_in or r.name == "command_stop"
    idle = {r.name for r in reactions if SafetyState.IDLE in r.active_in}
    assert idle == {"command_stop", "arm_state_age", "arm_connection", "arm_safety_stop", "arm_script",
                    "overrun_streak"}


def test_arm_reactions_halt_a_loop_without_a_supervisor():
    class Loop:  # what ArmReactions reads of a ControlLoop
        halted, active = False, False
        state_age_s = cycle_late_s = cycle_gap_s = 0.0

        class pacer:  # noqa: N801 - the attribute path of ControlLoop.pacer.stats
            class stats:  # noqa: N801
                consecutive_overruns = 0

        def __init__(self):
            self.stops = []

        def request_stop(self, code, message):
            self.stops.append(code)

    cfg = load_config()
    hook, loop = ArmReactions.for_loop(cfg.loop), Loop()
    arm = types.SimpleNamespace(  # what ArmReactions reads of an ArmState
        connected=True, program_running=True, protective_stopped=False, emergency_stopped=False
    )
    hook(loop, arm, NOW_S)
    assert loop.stops == []
    arm.protective_stopped = True
    hook(loop, arm, NOW_S)
    assert loop.stops == ["protective_stop"]  # idle: an arm fault stops (the table's policy)
    loop.halted = True
    hook(loop, arm, NOW_S)
    assert loop.stops == ["protective_stop"]  # halted: nothing more to decide


def test_overrun_streak(ready):
    r, i = OverrunStreakReaction(max_consecutive=3), ready()
    i.overrun_streak = 2
    assert r.evaluate(i, NOW_S) is None
    i.overrun_streak = 3
    reason = r.evaluate(i, NOW_S)
    assert reason.code == "overrun_streak" and "3 in a row (limit 3)" in reason.message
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
    assert "arm_state_age" in names  # the one arm-state age limit, [loop] max_state_age_s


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
        (lambda i, latch: setattr(i, "state_age_s", 5.0), "arm_state_stale"),
        (lambda i, latch: setattr(i, "arm_running", False), "script_not_running"),
        (lambda i, latch: setattr(i, "cycle_gap_s", 5.0), "loop_starved"),
        (lambda i, latch: i.input_times_s.__setitem__("registration", NOW_S - 5.0), "stale_registration"),
    ],
)
def test_each_source_stops_a_moving_arm_in_one_cycle(cycling, drive_to, ready, spoil, code):
    rig, latch = cycling
    drive_to(rig, SafetyState.MOVING)
    i = ready()
    i.input_times_s = {"registration": NOW_S}
    i.streaming = True  # moving: the loop streams servo targets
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


def test_arm_reactions_are_quiet_while_the_loop_is_halted(ready):
    # a reset in progress: the supervisor is idle again, the loop stays halted while the arm is restored
    # (script re-uploaded, link re-made); its faults must not stop the supervisor again meanwhile
    cfg = load_config()
    reactions = arm_reactions(cfg.loop.max_state_age_s, cfg.loop.max_consecutive_overruns, PERIOD_S)
    i = ready()
    i.arm_connected, i.arm_running, i.protective_stopped = False, False, True
    i.state_age_s, i.overrun_streak = 5.0, 100
    i.loop_halted = True
    assert all(r.evaluate(i, NOW_S) is None for r in reactions)
    i.loop_halted = False  # the halt cleared with the faults still there: they stop again
    assert all(r.evaluate(i, NOW_S) is not None for r in reactions if r.name != "loop_starved")
