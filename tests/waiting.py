"""Bounded waits for a condition a test cannot be told about: state in another process, file or socket.

Where the test owns an event (a ``threading.Event``, a queue, ``ControlLoop.wait_until``) it waits on
that.  A simulator's registers read over its dashboard, a child's audit log, a controller's input
registers filled by its socket thread have no event to wait on: :func:`wait_until` looks again every
``interval_s`` until a deadline, so a test on a loaded machine waits as long as it must, no longer,
and fails naming what it waited for.

A plain module (tests/ is on sys.path: pytest puts the root conftest's folder there); scripts started
by tests put tests/ on their path themselves.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

# between two looks: short against every timeout that uses it, long enough to leave the CPU to the
# process being watched on a 2-core machine
POLL_INTERVAL_S = 0.01


def wait_until(
    predicate: Callable[[], T],
    timeout_s: float,
    what: str = "condition",
    *,
    interval_s: float = POLL_INTERVAL_S,
    detail: Callable[[], str] | None = None,
) -> T:
    """Call ``predicate()`` until it returns something truthy, and return that.

    After ``timeout_s`` without it: AssertionError ``"<what> not within <timeout_s> s"`` plus
    ``detail()`` when given (the last value seen, the stops in an audit log).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            extra = detail() if detail is not None else ""
            raise AssertionError(f"{what} not within {timeout_s} s{extra}")
        time.sleep(interval_s)
