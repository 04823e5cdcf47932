"""Real-time priority for threads that libraries start inside this process.

ur-rtde's receive threads and Zenoh's runtime threads are created by native
code at normal priority.  The control loop runs at SCHED_FIFO; a command or
a state update that waits in a normal-priority thread behind CPU-bound work
(a speech model training, a flood of messages) reaches the loop late.  These
helpers find such threads by id or by name and give them SCHED_FIFO (best
effort: needs CAP_SYS_NICE; without it they stay as they are).
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

# zenoh 1.x names its runtime threads after the pools: app, acc(ept), net, rx, tx (checked with 1.10.2);
# subscriber callbacks run on rx threads
ZENOH_THREAD_PREFIXES = ("rx-", "tx-", "net-", "acc-", "app-")


def thread_ids() -> set[int]:
    """Kernel thread ids of this process (empty when /proc is not there)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:  # not Linux
        return set()


def thread_name(tid: int) -> str:
    """The kernel name (comm) of thread ``tid`` of this process, or "" when it has ended."""
    try:
        with open(f"/proc/self/task/{tid}/comm") as fh:
            return fh.read().strip()
    except OSError:
        return ""


def promote_threads(tids: set[int], priority: int, what: str = "thread") -> set[int]:
    """SCHED_FIFO ``priority`` for the given threads; returns the ids that were promoted."""
    done = set()
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done.add(tid)
        except (OSError, AttributeError) as exc:
            log.debug("%s %d left at normal priority (%s)", what, tid, exc)
    return done


class NamedThreadPromoter:
    """Promote threads whose names start with one of ``prefixes``, including ones started later.

    Zenoh starts its rx / tx threads lazily, when the first link comes up, so
    :meth:`scan` is called again from time to time (the service's publisher
    thread does it once a second); each thread is promoted once.
    """

    def __init__(self, prefixes: tuple[str, ...], priority: int, what: str = "thread"):
        self.prefixes = tuple(prefixes)
        self.priority = int(priority)
        self.what = what
        self._seen: set[int] = set()

    def scan(self) -> int:
        """Promote matching threads not seen before; returns how many were promoted now."""
        if self.priority <= 0:
            return 0
        new = {t for t in thread_ids() - self._seen if thread_name(t).startswith(self.prefixes)}
        self._seen |= new
        done = promote_threads(new, self.priority, self.what)
        if done:
            log.info("%d %s threads at SCHED_FIFO priority %d", len(done), self.what, self.priority)
        return len(done)
