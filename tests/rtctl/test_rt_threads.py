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


needs_two_cpus = pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs")


@needs_two_cpus
def test_pin_process_pins_all_but_the_excluded_and_restores_their_masks():
    from rtctl.rt_threads import pin_process, restore_masks

    kept, release_kept, t_kept = _named_thread("urrtde-probe")
    moved, release_moved, t_moved = _named_thread("zenoh-probe")
    before = {tid: os.sched_getaffinity(tid) for tid in (0, kept, moved)}
    try:
        saved = pin_process({1}, exclude={kept}, what="test")
        assert os.sched_getaffinity(moved) == {1}
        assert os.sched_getaffinity(0) == {1}  # the calling thread too: threads it starts inherit it
        assert os.sched_getaffinity(kept) == before[kept]  # excluded: untouched
        assert kept not in saved and moved in saved
        started = []
        t = threading.Thread(target=lambda: started.append(os.sched_getaffinity(0)))
        t.start()
        t.join(5)
        assert started == [{1}]
        restore_masks(saved)
        assert os.sched_getaffinity(moved) == before[moved]
        assert os.sched_getaffinity(0) == before[0]
    finally:
        os.sched_setaffinity(0, before[0])
        for r in (release_kept, release_moved):
            r.set()
        t_kept.join(5)
        t_moved.join(5)


@needs_two_cpus
def test_spawn_mask_widens_for_the_block_only():
    from rtctl.rt_threads import all_cpus, spawn_mask

    caller = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {1})
    try:
        seen = []
        with spawn_mask(all_cpus()):
            t = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))
            t.start()
            t.join(5)
        assert seen == [all_cpus()]  # a thread started inside gets every CPU
        assert os.sched_getaffinity(0) == {1}  # the caller's own pinning is back
    finally:
        os.sched_setaffinity(0, caller)


def test_service_pinning_is_off_without_a_loop_cpu_or_when_disabled():
    from types import SimpleNamespace

    from rtctl.service_cpu import ServiceCpuPinning

    before = os.sched_getaffinity(0)
    for settings in (
        SimpleNamespace(cpu_affinity=-1, pin_service_threads=True),
        SimpleNamespace(cpu_affinity=1, pin_service_threads=False),
        SimpleNamespace(cpu_affinity=(os.cpu_count() or 1) + 4, pin_service_threads=True),  # no such CPU
    ):
        p = ServiceCpuPinning(settings, set())
        assert p.apply() == 0
        assert os.sched_getaffinity(0) == before
        p.restore()


@needs_two_cpus
def test_service_pinning_applies_and_restores():
    from types import SimpleNamespace

    from rtctl.service_cpu import ServiceCpuPinning

    before = os.sched_getaffinity(0)
    p = ServiceCpuPinning(SimpleNamespace(cpu_affinity=1, pin_service_threads=True), set())
    try:
        assert p.apply() >= 1
        assert os.sched_getaffinity(0) == {1}
    finally:
        p.restore()
    assert os.sched_getaffinity(0) == before
