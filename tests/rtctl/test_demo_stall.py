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
