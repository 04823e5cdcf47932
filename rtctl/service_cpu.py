"""Keep the service's threads on the control loop's CPU (``[loop] pin_service_threads``).

The service is one Python process: its Zenoh callback threads (a stop's decode and latch), the
audit writer and the telemetry share one interpreter lock with the loop thread.  Left to the OS,
a normal-priority thread of the service that holds the lock can run on the other CPU, where the
simulator's (or any other) real-time threads preempt it; every thread that needs the lock, the
stop's callback and then the loop, waits until it runs again.  On the loop's CPU the only threads
above it are the loop's own, which sleep for most of each period, and that CPU does not halt
while the loop holds its wake-up latency request (``rtctl.cpu_latency``).

Measured with ``rtctl bench stop`` (200 trials a run, idle machine apart from other engineers'
work): put -> stop latched by the service p99 1.2-3.1 ms over 9 runs pinned, 2.5-3.7 ms over 8
runs not (safety/NOTES.md, "the stop path taken apart").

ur-rtde's receive threads are left out: they poll every 0.1 ms at the loop's priority and would
compete with the loop (:meth:`rtctl.arm.ArmAdapter.connect` starts them on every CPU).
"""

from __future__ import annotations

import logging
import os

from .rt_threads import pin_process, restore_masks

log = logging.getLogger(__name__)


class ServiceCpuPinning:
    """Pin on :meth:`apply`, give every thread its mask back on :meth:`restore` (in-process services,
    tests)."""

    def __init__(self, loop_settings, exclude_thread_ids: set[int]):
        self.cpu = int(loop_settings.cpu_affinity)
        self.enabled = bool(loop_settings.pin_service_threads) and 0 <= self.cpu < (os.cpu_count() or 1)
        self.exclude = set(exclude_thread_ids)
        self._saved: dict[int, set[int]] = {}

    def apply(self) -> int:
        """Pin the process's threads (but the excluded ones) to the loop's CPU; returns how many."""
        if not self.enabled:
            return 0
        self._saved = pin_process({self.cpu}, self.exclude, "service thread")
        log.info("%d service threads on CPU %d with the control loop", len(self._saved), self.cpu)
        return len(self._saved)

    def restore(self) -> None:
        restore_masks(self._saved)
        self._saved = {}
