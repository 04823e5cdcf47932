"""The service's probe hook: the loop reports each servoStop it sends and the first servoL towards each
goal, on its own clock (scripted fake arm, manual clock); the jog stand-in keeps go / stop trials in
their box."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import load_config
from rtctl.fake_arm import HOME_POSE, FakeArm, FakeClock
from rtctl.jog_targeting import JogTargeting
from rtctl.loop import ControlLoop
from rtctl.motion import offset_pose
from rtctl.pacer import Pacer
from rtctl.probe import CommandPathProbe
from safety.reactions import ArmReactions

JOG_BOX_TOL_M = 1e-9  # m: the goal is computed, not measured


class Recorder(CommandPathProbe):
    def __init__(self, clock, arm):
        self.clock, self.arm, self.events = clock, arm, []

    def stop_issued(self, t_s):
        self.events.append(("issued", t_s, self.arm.names().count("servo_stop")))

    def stop_returned(self, t_s):
        self.events.append(("returned", t_s, self.arm.names().count("servo_stop")))

    def goal_servo_sent(self, t_s):
        self.events.append(("goal_servo", t_s, self.arm.names().count("servo_l")))


@pytest.fixture
def rig():
    cfg = load_config(overrides={"loop": {"realtime_priority": 0}})
    clock = FakeClock()
    arm = FakeArm(clock)
    probe = Recorder(clock, arm)
    loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop), clock=clock, probe=probe)
    loop.pacer = Pacer(loop.period_s, clock=clock, sleep=clock.sleep)
    loop.run_for(0.01)
    return loop, arm, clock, probe


def test_the_probe_sees_the_first_servo_of_each_goal_and_every_stop_around_its_call(rig):
    loop, arm, clock, probe = rig
    loop.post(lambda: loop.move_to(offset_pose(HOME_POSE, [0.01, 0.01, 0.01])))
    loop.run_for(0.02)
    goal = [e for e in probe.events if e[0] == "goal_servo"]
    assert len(goal) == 1 and goal[0][2] == 1  # after the first servoL of the motion, once
    loop.post(lambda: loop.move_to(offset_pose(HOME_POSE, [0.02, 0.01, 0.01])))  # a new goal mid-motion
    loop.run_for(0.01)
    assert len([e for e in probe.events if e[0] == "goal_servo"]) == 2
    loop.request_stop("stop_command", "the safety officer stops")
    loop.run_for(0.01)
    stops = [e for e in probe.events if e[0] in ("issued", "returned")]
    assert [e[0] for e in stops[:2]] == ["issued", "returned"]
    assert stops[0][2] == 0 and stops[1][2] == 1  # before and after the one servoStop call
    assert stops[0][1] <= stops[1][1]
    loop.request_stop("stop_command", "again while stopped")  # a repeated halt is reported too
    loop.run_for(0.01)
    assert [e[0] for e in probe.events if e[0] in ("issued", "returned")][2:4] == ["issued", "returned"]


def test_jog_targeting_alternates_between_home_and_home_plus_offset():
    jog = JogTargeting((0.008, 0.005, 0.003))
    home = np.array(HOME_POSE, dtype=float)
    first = jog.sequence_for(None, home)
    away = home[:3] + (0.008, 0.005, 0.003)
    np.testing.assert_allclose(first.steps[-1].end_m, away, atol=JOG_BOX_TOL_M)
    part_way = home.copy()
    part_way[:3] += 0.3 * (away - home[:3])  # stopped a third of the way: still the far pose
    np.testing.assert_allclose(jog.sequence_for(None, part_way).steps[-1].end_m, away, atol=JOG_BOX_TOL_M)
    near_away = home.copy()
    near_away[:3] = away - 0.001
    back = jog.sequence_for(None, near_away).steps[-1].end_m
    np.testing.assert_allclose(back, home[:3], atol=JOG_BOX_TOL_M)
    assert jog.check(None) is None and jog.plan_active(None) is None and jog.goes == 3
    with pytest.raises(ValueError, match="offset_m"):
        JogTargeting((0.01, float("nan"), 0.0))
