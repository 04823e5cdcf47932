"""What a program outside the service sees of it on the bus: safety states, events, robot state.

Used by the benchmarks that drive the running service (fuzz, soak, faults): every reading carries the
observer's ``time.monotonic()`` at arrival (one system-wide clock on Linux, comparable with the
simulator's ``sim stop-times``).
"""

from __future__ import annotations

import math
import queue
import threading
import time

import numpy as np

from rtctl.protocol.messages import EventMessage, MessageError, RobotStateMessage, SafetyStateMessage, decode


class ServiceObserver:
    """Subscribers of seed/safety/state, seed/events and seed/robot/state on ``session``.

    Attributes
    ----------
    transitions : list of dict
        ``{"t", "state", "code", "reason"}`` per seed/safety/state message, in arrival order.
    events : list of dict
        ``{"t", "kind", "code", "message"}`` per seed/events message.
    loop_samples : list of (t s, cycles, overruns)
        the loop's counters from seed/robot/state.
    corrections_mm : list of float
        norm of the breathing correction in each robot state, mm.
    """

    def __init__(self, session, keys):
        self.states: queue.Queue[str] = queue.Queue()
        self.transitions: list[dict] = []
        self.events: list[dict] = []
        self.loop_samples: list[tuple[float, float, float]] = []
        self.corrections_mm: list[float] = []
        self.changed = threading.Condition()

        def on_state(sample):
            try:
                msg = decode(SafetyStateMessage, sample.payload.to_bytes())
            except MessageError:
                return
            with self.changed:
                self.transitions.append(
                    {"t": time.monotonic(), "state": msg.state, "code": msg.code, "reason": msg.reason}
                )
                self.changed.notify_all()
            self.states.put(msg.state)

        def on_event(sample):
            try:
                msg = decode(EventMessage, sample.payload.to_bytes())
            except MessageError:
                return
            with self.changed:
                self.events.append(
                    {"t": time.monotonic(), "kind": msg.kind, "code": msg.code, "message": msg.message}
                )
                self.changed.notify_all()

        def on_robot(sample):
            try:
                msg = decode(RobotStateMessage, sample.payload.to_bytes())
            except MessageError:
                return
            self.loop_samples.append(
                (time.monotonic(), msg.loop.get("cycles", math.nan), msg.loop.get("overruns", math.nan))
            )
            self.corrections_mm.append(float(np.linalg.norm(msg.correction_mm)))

        self._subs = [
            session.declare_subscriber(keys.safety_state, on_state),
            session.declare_subscriber(keys.events, on_event),
            session.declare_subscriber(keys.robot_state, on_robot),
        ]

    def drain(self) -> None:
        """Forget the states seen so far (the next :meth:`wait_state` waits for a new one)."""
        while not self.states.empty():
            self.states.get_nowait()

    def wait_state(self, wanted: set[str], timeout_s: float) -> str | None:
        """The first new state in ``wanted`` within ``timeout_s`` (None: not seen)."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                state = self.states.get(timeout=left)
            except queue.Empty:
                return None
            if state in wanted:
                return state
        return None

    def transition_after(self, t0: float, state: str) -> dict | None:
        """The first transition to ``state`` that arrived at or after ``t0``."""
        return next((t for t in self.transitions if t["t"] >= t0 and t["state"] == state), None)

    def wait_event(self, predicate, timeout_s: float) -> dict | None:
        """The first event (already seen or arriving within ``timeout_s``) for which ``predicate`` holds."""
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while True:
                hit = next((e for e in self.events if predicate(e)), None)
                left = deadline - time.monotonic()
                if hit is not None or left <= 0:
                    return hit
                self.changed.wait(left)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closed
                pass
