"""`rtctl demo` tells a stall of the simulated controller (the machine's fault) from a service fault."""

from __future__ import annotations

import json

from rtctl.demo_service import _stall_of


class _Sim:
    def __init__(self, events):
        self._events = events

    def sim(self, line: str) -> str:
        assert line == "events"
        return json.dumps(self._events)


def test_a_physics_stall_in_the_event_log_is_reported():
    sim = _Sim([[0.1, "program rtde_control started"],
                [25.9, "simulator physics ran 110 ms late (descheduled)"],
                [26.0, "simulator physics ran 24 ms late (descheduled)"]])
    assert _stall_of(sim) == ("simulator physics ran 110 ms late (descheduled); "
                              "simulator physics ran 24 ms late (descheduled)")


def test_without_a_stall_there_is_nothing_to_blame_on_the_machine():
    sim = _Sim([[0.1, "program rtde_control started"], [5.6, "program stopped: stopScript"],
                [5.7, "protective stop: TCP acceleration 10.31 m/s^2 above the controller limit 10.0 m/s^2"]])
    assert _stall_of(sim) is None


def test_the_service_part_runs_once_more_after_a_stall_and_then_goes_on():
    from rtctl.cli.demo import run_service_part
    from rtctl.demo_service import SimulatorStalled

    said, calls = [], []

    def attempt():
        calls.append(1)
        if len(calls) == 1:
            raise SimulatorStalled("arm_state_stale: ...; simulator: physics ran 50 ms late")

    assert run_service_part(attempt, said.append) == 0
    assert len(calls) == 2 and "Once more on a fresh controller" in said[0]


def test_a_stop_ends_the_demo_with_a_sentence_and_exit_1_not_a_traceback(capsys):
    from rtctl.cli.demo import run_service_part
    from rtctl.demo_service import SimulatorStalled

    def stopped():
        raise RuntimeError("the service stopped (stale_registration: registration is 501 ms old)")

    assert run_service_part(stopped, lambda _: None) == 1
    assert "demo stopped: the service stopped (stale_registration" in capsys.readouterr().out

    def stalls():
        raise SimulatorStalled("loop_starved: ...")

    assert run_service_part(stalls, lambda _: None) == 1
    out = capsys.readouterr().out
    assert "stalled the simulated controller twice" in out and "loaded-machine.toml" in out
