"""From outside the process: needle sequences on `rtctl run` + `rtctl sim` arrive, and none ends in a
stale-stream stop that the machine did not cause (README's desk setup with the simulator tests' arm-state
age limit, config/examples/loaded-machine.toml; tests/rtctl/stale_stops.py is the longer measurement at
the default 100 ms).

A stop is the machine's, not the service's, when the simulator itself logged its physics running late
by most of the limit meanwhile (it then sends no state for that long: safety/NOTES.md on the kernel's
real-time budget); such a motion is tried once more.
"""

from __future__ import annotations

import json
import re

import pytest
from service_rig import ServiceRig  # tests/rtctl is on sys.path (pytest's rootdir-relative prepend)

from rtctl.demo_service import MACHINE_STALL_STOPS

MOTIONS = 4
MACHINE_STALL_FRACTION = 0.8  # a simulator stall of 80 % of the limit counts as the machine's
MOTION_TIMEOUT_S = 60.0


def _simulator_stall_ms(rig: ServiceRig) -> float:
    """The longest physics stall (ms) the simulator has logged so far."""
    late = [float(m.group(1)) for _, text in json.loads(rig.sim.sim("events"))
            if (m := re.search(r"physics ran (\d+(?:\.\d+)?) ms late", text))]
    return max(late, default=0.0)


def _one_motion(rig: ServiceRig, target: str) -> tuple[str, str]:
    """(outcome code, message): "arrived", or the stop's code, reset afterwards."""
    since = len(rig.events)
    try:
        rig.go(target)
    except AssertionError:  # a stop before the arm moved: named below by its event
        pass
    ev = rig.wait_event(lambda e: e.kind == "stop" or (e.kind == "transition" and e.code == "arrived"),
                        since=since, timeout_s=MOTION_TIMEOUT_S, what="arrival or stop")
    if ev.kind != "stop":
        return "arrived", ""
    n = len(rig.states)
    rig.reset()
    rig.wait_state("idle", since=max(0, n - 1))
    return ev.code, ev.message


@pytest.mark.integration
def test_needle_sequences_arrive_without_a_stale_stream_stop(tmp_path):
    rig = ServiceRig(tmp_path)
    limit_ms = rig.cfg.loop.max_state_age_s * 1000.0
    outcomes: list[tuple[str, str, bool]] = []  # (code, message, the machine's stall)
    try:
        for i in range(MOTIONS):
            for _attempt in range(2):  # a motion the machine stopped is tried once more
                stall_before_ms = _simulator_stall_ms(rig)
                code, message = _one_motion(rig, ("FG2", "FG3")[i % 2])
                stall_ms = _simulator_stall_ms(rig)
                machine = (code in MACHINE_STALL_STOPS and stall_ms > stall_before_ms
                           and stall_ms >= MACHINE_STALL_FRACTION * limit_ms)
                outcomes.append((code, message, machine))
                if not machine:
                    break
    finally:
        rig.close()
    service_stops = [o for o in outcomes if o[0] != "arrived" and not o[2]]
    assert not service_stops, f"stops the machine did not cause: {service_stops}"
    arrived = sum(code == "arrived" for code, _m, _s in outcomes)
    assert arrived == MOTIONS, f"{arrived} of {MOTIONS} motions arrived: {outcomes}"
