"""Helpers of the motion-core integration tests (real ur-rtde against `rtctl sim` children).

A plain module (imported by the test modules next to it), not a conftest: helpers, not fixtures."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
from waiting import wait_until  # tests/ is on sys.path (rootdir conftest; fault_client.py puts it there)

# waiting on conditions: generous deadlines, since the machine is shared and loaded
CONDITION_TIMEOUT_S = 5.0


@contextmanager
def connected_loop(cfg, *, record_cycles: int = 0) -> Iterator:
    """Connect an ArmAdapter, start its ControlLoop thread at once (the RTDE watchdog runs from connect),
    yield (arm, loop); shut the loop down and disconnect afterwards."""
    from rtctl.arm import ArmAdapter
    from rtctl.loop import ControlLoop
    from safety.reactions import ArmReactions

    arm = ArmAdapter.from_config(cfg)
    # built before connect: no gap after it
    loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop), record_cycles=record_cycles)
    arm.connect()
    loop.start()
    try:
        assert loop.wait_until(lambda lp: lp.state is not None, CONDITION_TIMEOUT_S), "no arm state"
        yield arm, loop
    finally:
        loop.shutdown()
        arm.disconnect()


def poll(
    fetch: Callable[[], object],
    predicate: Callable[[object], bool],
    timeout_s: float = CONDITION_TIMEOUT_S,
    what: str = "condition",
):
    """Call ``fetch()`` until ``predicate(value)`` holds; return the value (AssertionError on timeout).

    ``fetch`` reads the simulator over its dashboard (another process): there is no event to wait on."""
    last: list[object] = [None]

    def holds() -> bool:
        last[0] = fetch()
        return bool(predicate(last[0]))

    wait_until(holds, timeout_s, f"{what} reached", detail=lambda: f"; last value: {last[0]!r}")
    return last[0]


class DashboardLine:
    """One persistent dashboard connection (line protocol): it survives ``sim refuse on``, which
    refuses new connections, so a test can always undo the fault."""

    def __init__(self, host: str, timeout_s: float = CONDITION_TIMEOUT_S):
        import socket

        self.sock = socket.create_connection((host, 29999), timeout=timeout_s)
        self.f = self.sock.makefile("rwb", buffering=0)
        self.f.readline()  # greeting

    def ask(self, line: str) -> str:
        self.f.write((line + "\n").encode())
        return self.f.readline().decode().strip()

    def close(self) -> None:
        self.sock.close()


REST_SPEED_M_S = 1e-6  # 1 um/s: a servo target held still converges to this within a few time constants
# "no further motion" after a stop: drift below 1 um (an arm left holding its last servo target
# still converges on it by nanometres)
NO_MOTION_MM = 1e-3


def at_rest(state: dict) -> bool:
    """The simulated TCP does not move (`sim state`)."""
    return state["tcp_speed_m_s"] < REST_SPEED_M_S


def halted_at_rest(state: dict) -> bool:
    """At rest and no longer servoing: stopped (servoStop done, program stopped or protective stop)."""
    return at_rest(state) and state["mode"] in ("idle", "halted")


def wait_sim_time(sim, seconds: float) -> dict:
    """Let ``seconds`` of controller time pass (a condition on the simulator's clock, not a sleep)."""
    t0 = sim.state()["time_s"]
    return poll(sim.state, lambda s: s["time_s"] >= t0 + seconds, what=f"{seconds} s of simulator time")


def distance_mm(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a)[:3] - np.asarray(b)[:3]) * 1000.0)
