"""Real-time promotion of library threads found by name (rtctl.rt_threads)."""

import os
import threading

import pytest

from rtctl.rt_threads import NamedThreadPromoter, thread_ids, thread_name


def _named_thread(name: str):
    """A thread whose kernel name (comm) is ``name``, parked until the returned event is set."""
    ready, release = threading.Event(), threading.Event()
    tid: list[int] = []

    def body():
        tid.append(threading.get_native_id())
        with open(f"/proc/self/task/{tid[0]}/comm", "w") as fh:
            fh.write(name)
        ready.set()
        release.wait(10.0)

    t = threading.Thread(target=body, daemon=True)
    t.start()
    assert ready.wait(5.0)
    return tid[0], release, t


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
def test_matching_threads_are_promoted_once_and_others_left_alone():
    tid, release, t = _named_thread("rx-probe")
    other, release_other, t_other = _named_thread("worker-probe")
    try:
        assert tid in thread_ids() and thread_name(tid) == "rx-probe"
        promoter = NamedThreadPromoter(("rx-probe",), priority=1, what="test")
        try:
            n = promoter.scan()
        except PermissionError:  # pragma: no cover - scan itself never raises; kept for clarity
            pytest.skip("no permission")
        if os.sched_getscheduler(tid) != os.SCHED_FIFO:
            pytest.skip("no CAP_SYS_NICE here: threads stay at normal priority (logged)")
        assert n >= 1
        assert os.sched_getparam(tid).sched_priority == 1
        assert os.sched_getscheduler(other) == os.SCHED_OTHER  # the name did not match
        assert promoter.scan() == 0  # seen already
    finally:
        release.set()
        release_other.set()
        t.join(5)
        t_other.join(5)


def test_priority_zero_promotes_nothing():
    tid, release, t = _named_thread("rx-zero")
    try:
        assert NamedThreadPromoter(("rx-zero",), priority=0).scan() == 0
        assert os.sched_getscheduler(tid) == os.SCHED_OTHER
    finally:
        release.set()
        t.join(5)
