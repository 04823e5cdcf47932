"""ControlLoop against a scripted fake arm and a fake clock: stop-first cycle, built-in reactions,
limit checks before sending, overrun streaks, pulses.  (The real ur-rtde + simulator runs are in
test_loop_integration.py and test_faults_integration.py.)"""

from __future__ import annotations

import os
import struct

import numpy as np
import pytest

from rtctl.arm import ArmError
from rtctl.config import load_config
from rtctl.fake_arm import HOME_POSE, FakeArm, FakeClock
from rtctl.loop import ControlLoop
from rtctl.motion import offset_pose
from rtctl.pacer import Pacer
from safety.reactions import ArmReactions

HOME = HOME_POSE


@pytest.fixture
def cfg():
    return load_config(
        overrides={
            "limits": {"max_speed_m_s": 0.05},
            "stop": {"deceleration_m_s2": 1.5},
            "loop": {"realtime_priority": 0},
        }
    )


@pytest.fixture
def rig(cfg):
    clock = FakeClock()
    arm = FakeArm(clock)
    loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop), clock=clock)
    loop.pacer = Pacer(loop.period_s, clock=clock, sleep=clock.sleep)  # no real sleeping
    loop.run_for(0.01)  # a few idle cycles: state read, watchdog kicked
    return loop, arm, clock


def _cycles(loop: ControlLoop, n: int) -> None:
    c0 = loop.stats.cycles
    loop.run(lambda: loop.stats.cycles < c0 + n)


def test_idle_loop_reads_and_kicks_the_watchdog_every_cycle(rig):
    loop, arm, _ = rig
    names = arm.names()
    assert names.count("read_state") == loop.stats.cycles == names.count("kick_watchdog")
    assert "servo_l" not in names and not loop.stats.stops


def test_no_watchdog_kick_while_the_arm_stream_is_late_and_kicks_again_once_fresh(rig, cfg):
    # ur-rtde's kickWatchdog spins until the (late) stream shows the script ready: never sent then
    loop, arm, clock = rig
    arm.frozen_time_s = clock()
    mark = len(arm.calls)
    _cycles(loop, 500)  # 1 s of a frozen stream while idle
    late = arm.names()[mark:]
    limit_cycles = cfg.loop.max_state_age_s / loop.period_s
    # kicks only while the stream was younger than the limit
    assert late.count("kick_watchdog") <= limit_cycles + 1
    assert loop.kicks_withheld >= 500 - limit_cycles - 1
    assert [st.code for st in loop.stats.stops] == ["arm_state_stale"]  # the halt, as before
    arm.frozen_time_s = None
    mark = len(arm.calls)
    _cycles(loop, 50)
    assert "kick_watchdog" in arm.names()[mark:]  # halted, and fed again


def test_move_streams_one_servo_per_cycle_and_arrives(rig, cfg):
    loop, arm, _ = rig
    goal = offset_pose(HOME, [0.02, 0.0, 0.0])
    loop.move_to(goal)
    assert loop.run_until(lambda: not loop.moving, timeout_s=5.0)
    targets = arm.servo_targets()
    assert len(targets) == loop.stats.servo_commands
    np.testing.assert_allclose(targets[-1], goal, atol=1e-9)
    steps = np.linalg.norm(np.diff(np.array(targets)[:, :3], axis=0), axis=1)
    assert steps.max() <= cfg.limits.max_speed_m_s * loop.period_s * (1 + 1e-6)
    assert not loop.stats.stops


def test_a_requested_stop_is_the_first_thing_the_next_cycle_does(rig, cfg):
    loop, arm, _ = rig
    loop.move_to(offset_pose(HOME, [0.05, 0.0, 0.0]))
    _cycles(loop, 50)
    loop.request_stop("operator_stop", "test stop")
    mark = len(arm.calls)
    _cycles(loop, 1)
    assert arm.calls[mark] == ("servo_stop", cfg.stop.deceleration_m_s2)  # before even reading the state
    assert loop.halted and [s.code for s in loop.stats.stops] == ["operator_stop"]
    assert loop.stats.stops[0].reason == "test stop"


def test_after_a_stop_nothing_moves_until_cleared(rig):
    loop, arm, _ = rig
    loop.move_to(offset_pose(HOME, [0.05, 0.0, 0.0]))
    _cycles(loop, 20)
    loop.request_stop("operator_stop", "test stop")
    _cycles(loop, 1)
    n = len(arm.servo_targets())
    with pytest.raises(ArmError) as info:
        loop.move_to(offset_pose(HOME, [0.0, 0.01, 0.0]))
    assert info.value.code == "command_failed"
    loop.request_stop("operator_stop", "again")  # a second request while halted records nothing new
    _cycles(loop, 100)
    assert len(arm.servo_targets()) == n
    assert len(loop.stats.stops) == 1
    assert "kick_watchdog" in arm.names()[-100:]  # still alive for the watchdog
    loop.clear_halt()
    goal = offset_pose(arm.pose, [0.0, 0.005, 0.0])
    loop.move_to(goal)
    assert loop.run_until(lambda: not loop.moving, timeout_s=5.0)
    np.testing.assert_allclose(arm.pose, goal, atol=1e-9)


@pytest.mark.parametrize(
    "fault,code,words",
    [
        ("protective", "protective_stop", "protective stop"),
        ("estop", "emergency_stop", "emergency stop"),
        ("not_running", "script_not_running", "control script stopped"),
        ("disconnected", "arm_disconnected", "connection to the arm controller was lost"),
        ("read_error", "arm_disconnected", "reading the arm state failed"),
        ("frozen", "arm_state_stale", "ms old"),
    ],
)
def test_arm_faults_stop_with_a_code_and_no_further_servo(rig, fault, code, words):
    loop, arm, _ = rig
    loop.move_to(offset_pose(HOME, [0.05, 0.0, 0.0]))
    _cycles(loop, 30)
    if fault == "protective":
        arm.protective = True
    elif fault == "estop":
        arm.estop = True
    elif fault == "not_running":
        arm.running = False
    elif fault == "disconnected":
        arm.connected = False
    elif fault == "read_error":
        arm.read_error = ArmError("disconnected", "socket closed")
    elif fault == "frozen":
        arm.frozen_time_s = arm.clock()
    n = len(arm.servo_targets())
    _cycles(loop, 200)  # 0.4 s: longer than max_state_age_s
    assert [s.code for s in loop.stats.stops] == [code]
    assert words in loop.stats.stops[0].reason
    sent_after = len(arm.servo_targets()) - n
    if fault == "frozen":  # a stale stream is only known as such after max_state_age_s
        assert sent_after <= round(loop.config.loop.max_state_age_s / loop.period_s) + 1
    else:
        assert sent_after == 0


def test_stale_state_limit_is_the_configured_age(rig, cfg):
    loop, arm, clock = rig
    arm.frozen_time_s = clock()
    t0 = clock()
    loop.run_until(lambda: loop.halted, timeout_s=2.0)
    stop = loop.stats.stops[0]
    assert stop.code == "arm_state_stale"
    age = stop.time_s - t0
    assert cfg.loop.max_state_age_s < age <= cfg.loop.max_state_age_s + 2 * loop.period_s


def test_a_target_jump_is_refused_before_it_is_sent(rig, cfg):
    loop, arm, _ = rig
    loop.move_to(offset_pose(HOME, [0.02, 0.0, 0.0]))
    _cycles(loop, 20)
    jump = np.array([0.0, 0.0, 0.005])  # 5 mm correction appears at once (limit max_step_m = 2 mm)
    loop.correction_provider = lambda now: jump
    _cycles(loop, 5)
    assert [s.code for s in loop.stats.stops] == ["limit_violation"]
    assert "jumps" in loop.stats.stops[0].reason
    for t in arm.servo_targets():
        assert t[2] < HOME[2] + 0.001  # the jumped target never reached the arm


def test_a_goal_outside_the_workspace_stops_at_the_box(rig, cfg):
    loop, arm, _ = rig
    ws = cfg.workspace
    goal = HOME.copy()
    goal[2] = ws.z_min_m - 0.02  # 20 mm below the box
    arm.pose[2] = ws.z_min_m + 0.003  # start close to the floor of the box so that the run is short
    _cycles(loop, 2)
    loop.move_to(goal)
    loop.run_until(lambda: loop.halted, timeout_s=5.0)
    assert [s.code for s in loop.stats.stops] == ["limit_violation"]
    assert "outside the workspace box" in loop.stats.stops[0].reason
    assert arm.servo_targets() and all(ws.contains(t[:3]) for t in arm.servo_targets())


def test_consecutive_overruns_stop_the_arm(rig, cfg):
    loop, arm, _ = rig
    loop.move_to(offset_pose(HOME, [0.05, 0.0, 0.0]))
    _cycles(loop, 10)
    arm.work_s = 1.5 * loop.period_s  # every cycle now misses its deadline
    c0 = loop.stats.cycles
    loop.run_until(lambda: loop.halted, timeout_s=5.0)
    stop = loop.stats.stops[0]
    assert stop.code == "overrun_streak"
    assert f"{cfg.loop.max_consecutive_overruns} in a row" in stop.reason
    # stopped in the cycle after the N-th overrun in a row (that cycle overran as well)
    assert stop.cycle - c0 == cfg.loop.max_consecutive_overruns


def test_occasional_overruns_are_counted_but_do_not_stop(rig, cfg):
    loop, arm, _ = rig
    loop.move_to(offset_pose(HOME, [0.05, 0.0, 0.0]))
    for _ in range(5):
        arm.work_s = 1.5 * loop.period_s
        _cycles(loop, cfg.loop.max_consecutive_overruns - 1)
        arm.work_s = 0.0
        _cycles(loop, 2)
    assert not loop.stats.stops
    assert loop.stats.overruns >= 5 * (cfg.loop.max_consecutive_overruns - 1)
    assert loop.stats.skipped >= loop.stats.overruns  # missed wake-ups skipped, not run late


def test_a_failing_hook_stops_and_a_failing_observer_does_not_undo_it(rig):
    loop, arm, _ = rig
    seen = []
    loop.on_stop.append(lambda rec: (_ for _ in ()).throw(RuntimeError("observer broke")))
    loop.on_stop.append(seen.append)

    def hook(lp, state, now):
        raise ValueError("supervisor bug")

    loop.hooks.append(hook)
    loop.move_to(offset_pose(HOME, [0.05, 0.0, 0.0]))
    _cycles(loop, 2)
    assert loop.halted and loop.stats.stops[0].code == "hook_failed"
    assert [r.code for r in seen] == ["hook_failed"]


def test_pulse_output_rises_now_and_falls_after_the_time(rig):
    loop, arm, clock = rig
    t0 = clock()
    loop.post(lambda: loop.pulse_output(3, 0.2))
    _cycles(loop, 1)
    assert ("set_digital_out", 3, True) in arm.calls and arm.digital == 1 << 3
    assert loop.pulses_pending
    loop.run_until(lambda: not loop.pulses_pending, timeout_s=1.0)
    assert arm.digital == 0
    assert clock() - t0 == pytest.approx(0.2, abs=2 * loop.period_s)


def test_failing_correction_provider_stops_instead_of_ending_the_loop(rig):
    """A provider that raises (e.g. wall clock stepped back) halts with a code; the loop keeps running."""
    loop, arm, _ = rig

    def broken(now_s):
        raise ValueError("time went backwards")

    loop.correction_provider = broken
    loop.move_to(offset_pose(HOME, [0.01, 0.0, 0.0]))
    _cycles(loop, 3)
    assert loop.halted and loop.stats.stops[-1].code == "correction_failed"
    assert "time went backwards" in loop.stats.stops[-1].reason
    assert "servo_l" not in arm.names()  # nothing reached the arm with a broken correction


def test_the_cpu_wake_latency_request_is_held_exactly_while_cycles_run(rig, tmp_path, monkeypatch):
    import rtctl.cpu_latency as cpu_latency
    import rtctl.loop as loop_module

    loop, _, _ = rig
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    made: list[cpu_latency.CpuLatencyRequest] = []

    class Recorded(cpu_latency.CpuLatencyRequest):
        def __init__(self, latency_us, cpu=None):
            super().__init__(latency_us, cpu=None, device=str(dev))
            made.append(self)

    monkeypatch.setattr(loop_module, "CpuLatencyRequest", Recorded)
    held_during: list[bool] = []
    loop.hooks.append(lambda lp, st, now: held_during.append(made[-1].held))
    _cycles(loop, 3)
    assert held_during == [True, True, True]
    assert dev.read_bytes() == struct.pack("=i", loop.config.loop.cpu_wake_latency_us)
    assert len(made) == 1 and not made[0].held  # released when run() returns


def test_run_pins_the_calling_thread_and_restores_its_cpus_afterwards(cfg):
    clock = FakeClock()
    cfg.loop.cpu_affinity = 0
    loop = ControlLoop(cfg, FakeArm(clock), reactions=ArmReactions.for_loop(cfg.loop), clock=clock)
    loop.pacer = Pacer(loop.period_s, clock=clock, sleep=clock.sleep)
    before = os.sched_getaffinity(0)
    during: list[set[int]] = []
    loop.hooks.append(lambda lp, st, now: during.append(os.sched_getaffinity(0)))
    loop.run_for(0.006)
    assert during and all(cpus == {0} for cpus in during)
    assert os.sched_getaffinity(0) == before  # a process started from this thread later is not pinned


def test_a_motion_started_under_a_breathing_correction_does_not_jump_by_it(rig, cfg):
    """After a stop the arm stands where target + correction put it; the next motion starts from there,
    not one correction further (the soak met 'servo target jumps 3.97 mm in one cycle' at such a go)."""
    from perception.breathing import CorrectionRamp

    loop, arm, _ = rig
    correction_m = np.array([0.0, 0.0, 0.004])  # a 4 mm breathing offset, ramped in as the service does
    ramp = CorrectionRamp(cfg.perception.breathing.max_rate_mm_s)
    loop.correction_provider = lambda now_s: ramp.update(correction_m * 1000.0, loop.period_s) / 1000.0
    loop.move_to(offset_pose(HOME, [0.02, 0.0, 0.0]))
    assert loop.run_until(lambda: not loop.moving, timeout_s=5.0)
    assert not loop.stats.stops
    np.testing.assert_allclose(ramp.value_mm / 1000.0, correction_m)  # fully ramped in by the end
    loop.request_stop("stop_command", "the safety officer stops")  # the arm halts where it stands
    _cycles(loop, 3)
    loop.clear_halt()  # reset
    before = len(arm.servo_targets())
    loop.move_to(offset_pose(HOME, [0.03, 0.0, 0.0]))  # the next go, from rest
    assert loop.run_until(lambda: not loop.moving, timeout_s=5.0)
    assert len(loop.stats.stops) == 1, loop.stats.stops[-1].reason
    targets = np.array(arm.servo_targets()[before - 1 :])[:, :3]
    assert np.linalg.norm(np.diff(targets, axis=0), axis=1).max() <= cfg.limits.max_step_m
    np.testing.assert_allclose(targets[-1], offset_pose(HOME, [0.03, 0.0, 0.0])[:3] + correction_m, atol=1e-9)


def test_a_loop_held_off_its_cpu_longer_than_the_state_age_limit_stops_a_motion(rig, cfg):
    loop, arm, clock = rig
    loop.move_to(offset_pose(HOME, [0.02, 0.0, 0.0]))
    _cycles(loop, 5)
    arm.work_s = cfg.loop.max_state_age_s + 0.05  # the process is descheduled in the middle of a cycle
    c0 = loop.stats.cycles

    def one_slow_cycle() -> bool:
        arm.work_s = 0.0 if loop.stats.cycles > c0 else arm.work_s
        return loop.stats.cycles < c0 + 3

    loop.run(one_slow_cycle)
    assert [s.code for s in loop.stats.stops] == ["loop_starved"], loop.stats.stops
    assert "ms after its previous cycle" in loop.stats.stops[0].reason


def test_a_late_cycle_while_holding_still_is_not_a_stop(rig, cfg):
    loop, arm, clock = rig
    arm.work_s = cfg.loop.max_state_age_s + 0.05
    c0 = loop.stats.cycles
    loop.run(lambda: loop.stats.cycles < c0 + 3)
    assert [s.code for s in loop.stats.stops if s.code == "loop_starved"] == []
