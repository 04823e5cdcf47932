"""Real-time priority for threads that libraries start inside this process.

ur-rtde's receive threads and Zenoh's runtime threads are created by native
code at normal priority.  The control loop runs at SCHED_FIFO; a command or
a state update that waits in a normal-priority thread behind CPU-bound work
(a speech model training, a flood of messages) reaches the loop late.  These
helpers find such threads by id or by name and give them SCHED_FIFO (best
effort: needs CAP_SYS_NICE; without it they stay as they are).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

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


def all_cpus() -> set[int]:
    """Every CPU of this machine, whatever the calling thread's own mask is."""
    return set(range(os.cpu_count() or 1))


@contextlib.contextmanager
def spawn_mask(cpus: set[int]) -> Iterator[None]:
    """Run the block with the calling thread on ``cpus``: threads it creates inherit that mask.

    For libraries that start threads inside a call (ur-rtde's connect): a caller pinned to the loop's
    CPU would otherwise hand its pinning on to them.  The caller's own mask is restored afterwards.
    """
    saved = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, cpus)
    except (OSError, ValueError) as exc:
        log.debug("spawn mask %s not applied (%s)", sorted(cpus), exc)
    try:
        yield
    finally:
        os.sched_setaffinity(0, saved)


def pin_process(cpus: set[int], exclude: set[int] = frozenset(), what: str = "thread") -> dict[int, set[int]]:
    """Put every thread of this process on ``cpus`` (the calling one too), except ``exclude``.

    Threads started later inherit the mask of the thread that starts them, so the process stays on
    ``cpus`` unless a starter widens its own mask (:func:`spawn_mask`).  Returns each changed
    thread's previous mask, for :func:`restore_masks`.  Best effort: a thread that ended or refuses
    is skipped.
    """
    saved: dict[int, set[int]] = {}
    for tid in thread_ids() - set(exclude):
        try:
            before = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cpus)
            saved[tid] = before
        except (OSError, ValueError) as exc:
            log.debug("%s %d not pinned to CPUs %s (%s)", what, tid, sorted(cpus), exc)
    return saved


def restore_masks(saved: dict[int, set[int]]) -> None:
    """Give threads the masks :func:`pin_process` recorded (threads that ended are skipped)."""
    for tid, mask in saved.items():
        try:
            os.sched_setaffinity(tid, mask)
        except (OSError, ValueError):
            continue  # the thread has ended since it was pinned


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
