"""Fixed-rate pacing for the control loop (after ros2_control's sleeping policies).

The pacer keeps an absolute schedule ``next += period``.  A cycle that ends
after the next deadline is an overrun: the missed wake-ups are skipped (the
schedule jumps to the next grid point in the future) and never bunched, so
the arm never receives a burst of catch-up commands.  It sleeps only for the
remaining time of the current period, never a whole period blindly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class PacerStats:
    cycles: int = 0
    overruns: int = 0  # cycles whose work ran past the next deadline
    skipped: int = 0  # wake-ups skipped because of overruns
    consecutive_overruns: int = 0
    max_consecutive_overruns: int = 0


class Pacer:
    """Wait for the next period boundary.

    Parameters
    ----------
    period_s : float
    clock, sleep : injectable for tests (defaults: time.monotonic, time.sleep).
    """

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = float(period_s)
        self._clock = clock
        self._sleep = sleep
        self._next = clock()
        self.stats = PacerStats()

    def start(self) -> float:
        """(Re)start the schedule now; returns the first cycle's start time."""
        self._next = self._clock()
        return self._next

    def wait(self) -> bool:
        """Sleep until the next cycle starts; True when this cycle was on time, False after an overrun."""
        self.stats.cycles += 1
        self._next += self.period_s
        now = self._clock()
        if now > self._next:
            missed = int((now - self._next) // self.period_s) + 1
            self._next += missed * self.period_s
            s = self.stats
            s.overruns += 1
            s.skipped += missed
            s.consecutive_overruns += 1
            s.max_consecutive_overruns = max(s.max_consecutive_overruns, s.consecutive_overruns)
            on_time = False
        else:
            self.stats.consecutive_overruns = 0
            on_time = True
        delay = self._next - self._clock()
        if delay > 0:
            self._sleep(delay)
        return on_time

    @property
    def deadline(self) -> float:
        """Start time of the cycle in progress (clock units)."""
        return self._next
