"""The recorded stop cause is the one that halted the arm, and a stop command during or after
another stop is recorded as such and halts the arm again (the service's parts, scripted fake arm)."""

from __future__ import annotations

import json

import pytest

from rtctl.config import load_config
from rtctl.fake_arm import FakeArm, FakeClock
from rtctl.loop import ControlLoop
from rtctl.pacer import Pacer
from rtctl.service import Service
from rtctl.targeting import Targeting
from safety.machine import StopReason
from safety.reactions import ArmReactions

COMMAND = StopReason("stop_command", "stop from safety_officer 'desk'", "safety_officer")


@pytest.fixture
def rig(tmp_path):
    """The service's composition root on a scripted arm and a manual clock (no bus, nothing to target)."""
    cfg = load_config(overrides={"loop": {"realtime_priority": 0, "max_state_age_s": 0.1}})
    clock = FakeClock()
    arm = FakeArm(clock)
    service = Service(cfg, Targeting(cfg, None), None, arm=arm, clock=clock,
                      audit_path=str(tmp_path / "audit.jsonl"))
    loop, sup = service.loop, service.supervision
    loop.pacer = Pacer(loop.period_s, clock=clock, sleep=clock.sleep)
    loop.run_for(0.02)
    yield loop, arm, clock, sup
    service.close()


def _stop_records(tmp_path) -> list[dict]:
    lines = (tmp_path / "audit.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == "stop"]


def _run(loop, n):
    c0 = loop.stats.cycles
    loop.run(lambda: loop.stats.cycles < c0 + n)


def test_a_stop_command_arriving_while_the_loop_halts_on_a_stale_stream(rig, tmp_path):
    loop, arm, clock, sup = rig
    # the stop command is latched (with its flag) by a bus thread in the middle of the loop's own halt
    loop.on_stop.insert(0, lambda rec: sup.latch.request(COMMAND))
    arm.frozen_time_s = clock()
    loop.run_until(lambda: loop.halted, timeout_s=1.0)
    _run(loop, 5)
    sup.close()
    stops = _stop_records(tmp_path)
    assert [s["code"] for s in stops] == ["arm_state_stale", "stop_command"], stops
    assert "ms old" in stops[0]["message"]
    assert "already stopped: halt sent again" in stops[1]["message"]
    assert arm.names().count("servo_stop") >= 2  # the command's own halt was sent too


def test_a_stop_command_after_a_stop_halts_the_arm_again(rig, tmp_path):
    loop, arm, clock, sup = rig
    arm.frozen_time_s = clock()
    loop.run_until(lambda: loop.halted, timeout_s=1.0)
    assert arm.names().count("servo_stop") == 1
    sup.latch.request(COMMAND)
    _run(loop, 3)
    assert arm.names().count("servo_stop") >= 2  # sent again (twice is safe: flag and supervisor)
    sup.close()
    assert [s["code"] for s in _stop_records(tmp_path)] == ["arm_state_stale", "stop_command"]


class _LaggingArm(FakeArm):
    """After the loop's own stall, the first reading is the one from before it (the receive thread
    has not drained the packages that arrived meanwhile); ``frozen`` freezes the stream for good."""

    def __init__(self, clock):
        super().__init__(clock)
        self.lag_once_time_s: float | None = None

    def read_state(self):
        if self.lag_once_time_s is not None:
            self.frozen_time_s, self.lag_once_time_s = self.lag_once_time_s, None
            st = super().read_state()
            self.frozen_time_s = None
            return st
        return super().read_state()


def _stalling_loop(cfg):
    clock = FakeClock()
    arm = _LaggingArm(clock)
    loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop), clock=clock)
    stall = {"s": 0.0}

    def sleep(seconds):  # the process is descheduled during one sleep for stall["s"] more
        if stall["s"] and stall.get("lag", True):
            arm.lag_once_time_s = clock()  # the next reading is from before the stall
        clock.sleep(seconds + stall["s"])
        stall["s"] = 0.0

    loop.pacer = Pacer(loop.period_s, clock=clock, sleep=sleep)
    return loop, arm, clock, stall


def test_the_loops_own_stall_is_not_a_stale_stream():
    cfg = load_config(overrides={"loop": {"realtime_priority": 0, "max_state_age_s": 0.1}})
    loop, arm, clock, stall = _stalling_loop(cfg)
    loop.run_for(0.05)
    for _ in range(3):  # three 120 ms stalls of the loop itself, the stream is fine
        stall["s"] = 0.12
        _run(loop, 20)
    assert loop.stats.stops == [], loop.stats.stops
    assert loop.reactions.reactions[1].deferrals == 3  # the arm-state age reaction


def test_a_frozen_stream_is_still_stopped_after_a_stall_one_cycle_later():
    cfg = load_config(overrides={"loop": {"realtime_priority": 0, "max_state_age_s": 0.1}})
    loop, arm, clock, stall = _stalling_loop(cfg)
    loop.run_for(0.05)
    arm.frozen_time_s = clock()
    stall.update(s=0.12, lag=False)
    c0 = loop.stats.cycles
    loop.run_until(lambda: loop.halted, timeout_s=1.0)
    assert [s.code for s in loop.stats.stops] == ["arm_state_stale"]
    assert loop.stats.stops[0].cycle - c0 <= 2  # the verdict left to the next cycle, once


def test_each_halt_is_audited_with_the_time_from_its_detection_to_servostop(rig, tmp_path):
    loop, arm, clock, sup = rig
    asked = clock()
    sup.latch.request(COMMAND)  # a bus thread latches the safety officer's stop now
    _run(loop, 3)
    rec = loop.stats.stops[0]
    assert rec.code == "stop_command" and rec.servo_stop_sent and rec.asked_s == asked
    # on the manual clock: the flag is taken at the top of the next cycle, at most one period later
    assert 0.0 <= rec.asked_to_sent_ms <= loop.period_s * 1000.0
    sup.close()
    halts = [r for r in map(json.loads, (tmp_path / "audit.jsonl").read_text().splitlines())
             if r["code"] == "halt_sent"]
    assert len(halts) == 1 and halts[0]["details"]["code"] == "stop_command"
    assert halts[0]["details"]["servo_stop_sent"] is True
    assert halts[0]["details"]["asked_to_sent_ms"] == pytest.approx(rec.asked_to_sent_ms)


def test_a_halt_on_a_dead_link_is_audited_as_no_servostop(rig, tmp_path):
    loop, arm, clock, sup = rig
    arm.connected = False  # the controller went away: nothing is sent on a dead link
    loop.run_until(lambda: loop.halted, timeout_s=1.0)
    rec = loop.stats.stops[0]
    assert not rec.servo_stop_sent and "servo_stop" not in arm.names()
    sup.close()
    halts = [r for r in map(json.loads, (tmp_path / "audit.jsonl").read_text().splitlines())
             if r["code"] == "halt_sent"]
    assert halts and halts[0]["details"]["servo_stop_sent"] is False
    assert "controller halts the arm" in halts[0]["message"]
