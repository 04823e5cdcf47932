"""How the control loop's thread is scheduled: real-time priority, CPU pinning, the garbage collector.

OS plumbing with no domain knowledge; :meth:`rtctl.loop.ControlLoop.run` holds both for as long as
cycles run.
"""

from __future__ import annotations

import gc
import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)

__all__ = ["GC_EVERY_CYCLES", "collect_young", "loop_thread_scheduling", "young_generations_only"]

GC_EVERY_CYCLES = 500  # young-generation collection once a second at 500 Hz


@contextmanager
def loop_thread_scheduling(realtime_priority: int, cpu_affinity: int) -> Iterator[int | None]:
    """Real-time priority and CPU pinning of the calling thread while the block runs ([loop] values).

    Yields the CPU the thread is pinned to, or None.  Needs CAP_SYS_NICE (root on this machine);
    without it the loop runs at normal priority and says so once.  SCHED_FIFO is safe here because the
    loop sleeps for most of every period.  Undone on exit: a process that a caller starts afterwards
    from this thread would otherwise inherit SCHED_FIFO and the pinning (a CPU "load" at real-time
    priority).  Applied on every run: a restarted loop gets a new thread.
    """
    saved = (os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0))
    pinned = None
    if cpu_affinity >= 0:
        try:
            os.sched_setaffinity(0, {cpu_affinity})
            pinned = cpu_affinity
        except (OSError, ValueError) as exc:
            log.warning("could not pin the control loop to CPU %d: %s", cpu_affinity, exc)
    # Zenoh callback threads must not hold the GIL for the default 5 ms while the loop waits
    sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
    if realtime_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
            log.info("control loop thread at SCHED_FIFO priority %d", realtime_priority)
        except (OSError, AttributeError) as exc:
            log.warning("no real-time priority for the control loop (%s); running at normal priority", exc)
    try:
        yield pinned
    finally:
        policy, param, cpus = saved
        try:
            os.sched_setscheduler(0, policy, param)
            os.sched_setaffinity(0, cpus)
        except OSError as exc:
            log.warning("could not restore the calling thread's scheduling after the loop: %s", exc)


@contextmanager
def young_generations_only() -> Iterator[None]:
    """No full collections while the block runs: what exists is frozen, automatic collection is off.

    The cyclic collector's full passes over every object took 50-70 ms here (a loop keeping 30 k cycle
    records); the loop calls :func:`collect_young` in a cycle's slack instead, and its hot path makes
    no reference cycles.
    """
    was_enabled = gc.isenabled()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def collect_young(cycle: int) -> None:
    """Collect generation 0 once every :data:`GC_EVERY_CYCLES` cycles, generation 1 every 30 of those."""
    if cycle % GC_EVERY_CYCLES == 0:
        gc.collect(1 if cycle % (30 * GC_EVERY_CYCLES) == 0 else 0)
