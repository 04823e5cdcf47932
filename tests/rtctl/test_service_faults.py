"""`rtctl run` under a failing controller, from outside: the simulator and the service are processes,
the test speaks to the service as its consoles do (Zenoh peers on loopback, passwords and ACL).

The controller vanishing or dropping its connection is a stop with a reason; the service stays up,
keeps answering on seed/safety/state and publishing on seed/events, and a reset by the safety
officer brings the arm back once the controller is there again.
"""

from __future__ import annotations

import os
import signal
import time

import pytest
from service_rig import ServiceRig

from rtctl.sim.process import SimulatorProcess

pytestmark = pytest.mark.integration


@pytest.fixture
def rig(tmp_path):
    r = ServiceRig(tmp_path)
    yield r
    r.close()


def test_controller_killed_mid_motion_is_a_stop_and_the_service_stays_up(rig):
    rig.go()
    n = len(rig.events)
    rig.sim.proc.kill()
    rig.sim.proc.wait(10)
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop after the controller vanished")
    assert stop.code in ("arm_disconnected", "arm_state_stale"), stop
    st = rig.wait_state("stopped")
    assert st.code == stop.code
    assert rig.alive(), rig.log_text()
    # the bus side stays live: the state answers, the safety officer's stop is recorded
    q = rig.query_state()
    assert q is not None and q.state == "stopped"
    n = len(rig.events)
    rig.stop("after the controller vanished")
    rig.wait_event(lambda e: e.kind == "stop" and "already stopped" in e.message, since=n,
                   what="the safety officer's stop recorded while stopped")
    assert rig.alive(), rig.log_text()
    # a reset while the controller is still away says what to do, and the state stays stopped
    n = len(rig.events)
    rig.reset()
    why = rig.wait_event(lambda e: e.kind == "stop" and e.code == "arm_not_ready", since=n,
                         what="the reset's answer while the controller is away")
    assert "unreachable" in why.message and "reset again" in why.message, why
    assert rig.query_state().state == "stopped"
    # the controller comes back (same address): a reset reconnects, and the arm moves again
    sim_config = rig.sim.config
    rig.sim = SimulatorProcess(host=rig.sim.host, config=sim_config).start(timeout_s=90)
    n = len(rig.events)
    rig.reset()
    rig.wait_event(lambda e: e.code == "arm_recovered", since=n, what="the arm recovered after the reset")
    assert rig.query_state().state == "idle", rig.describe()
    rig.go("FG3")
    assert rig.alive(), rig.log_text()
    # and the service ends cleanly (ur-rtde's dead interfaces are never destroyed)
    rig.service.terminate()
    assert rig.service.wait(30) == 0, rig.log_text()
    # the service's last word; a console's liveliness may still be recorded leaving as the bus closes
    assert "service_stop" in [r["code"] for r in rig.audit_records()[-3:]], rig.audit_records()[-3:]


def test_reset_after_the_rtde_watchdog_stopped_the_script_brings_the_arm_back(rig):
    """The service paused past the RTDE watchdog (1/3 Hz in the test config): the controller stops
    the control script; the safety officer's reset uploads it again and the arm can move again."""
    rig.go()
    n = len(rig.events)
    os.kill(rig.service.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        while "RTDE watchdog" not in rig.sim.sim("events"):
            assert time.monotonic() - t0 < 10, "the controller's watchdog never fired"
            time.sleep(0.05)
    finally:
        os.kill(rig.service.pid, signal.SIGCONT)
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop after the watchdog")
    # a paused service's loop stops on its own stall (loop_starved) or on what the pause did to the arm
    assert stop.code in (
        "loop_starved", "script_not_running", "arm_state_stale", "overrun_streak"
    ), stop
    rig.wait_event(lambda e: e.kind == "stop" or e.kind == "transition", since=n)
    n = len(rig.events)
    rig.reset()
    done = rig.wait_event(
        lambda e: e.code == "arm_recovered", since=n, what="the arm recovered after the reset"
    )
    assert "uploaded the control script again" in done.message, done
    assert rig.query_state().state == "idle", rig.describe()
    rig.go("FG3")
    assert not [e for e in rig.events[n:] if e.kind == "stop"], rig.describe()


def test_dropped_connection_never_freezes_the_bus_side(rig):
    rig.go()
    n = len(rig.events)
    assert rig.sim.sim("drop").startswith("ok")
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop after the dropped connection")
    # the link's loss, or what it did to the stream first on a loaded machine
    assert stop.code in ("arm_disconnected", "arm_state_stale", "script_not_running"), stop
    assert rig.alive(), rig.log_text()
    q = rig.query_state()
    assert q is not None and q.state == "stopped", q
    assert q.code == stop.code, (q, stop)
    n = len(rig.events)
    rig.stop("after the drop")
    rig.wait_event(lambda e: e.kind == "stop" and "already stopped" in e.message, since=n,
                   what="the safety officer's stop recorded while stopped")
    assert rig.alive(), rig.log_text()


def test_a_frozen_stream_stop_says_the_stream_was_late_not_the_connection_process(rig):
    """`sim freeze` mid-motion: the stale stop's sentence tells a late stream (the connection process
    kept polling ur-rtde and found no new package) from a descheduled connection process."""
    rig.go()
    n = len(rig.events)
    assert rig.sim.sim("freeze 1.5").startswith("ok")
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop after the frozen stream")
    assert stop.code == "arm_state_stale", rig.describe()
    assert "polls (last" in stop.message and "last new controller package came" in stop.message, stop
    assert "descheduled" not in stop.message, stop


def _connection_process(service_pid: int) -> int | None:
    """Pid of the service's arm connection process (`python -m rtctl.arm_child`), None when it has none."""
    kids: set[int] = set()
    for task in os.listdir(f"/proc/{service_pid}/task"):
        try:
            with open(f"/proc/{service_pid}/task/{task}/children") as fh:
                kids.update(int(p) for p in fh.read().split())
        except OSError:
            continue
    for pid in kids:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                if b"rtctl.arm_child" in fh.read():
                    return pid
        except OSError:
            continue
    return None


def _answers_for(rig, seconds: float) -> int:
    """Query seed/safety/state back to back for ``seconds`` (each query waits for its answer); every
    answer must say stopped.  Returns how many answered."""
    t_end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < t_end:
        q = rig.query_state()
        assert q is not None, "seed/safety/state stopped answering\n" + rig.log_text()
        assert q.state == "stopped", q
        n += 1
    return n


def test_reset_after_a_dropped_connection_brings_the_arm_back(rig):
    """`sim drop` mid-motion (ur-rtde 1.6.5 segfaults after it on most runs): a stop naming the RTDE
    connection on seed/events and seed/safety/state and in the audit log, the service answering on
    the bus all along, and a reset by the safety officer connects a new connection process."""
    rig.go()
    first = _connection_process(rig.service.pid)
    assert first is not None, "rtctl run has no arm connection process"
    n, n_states = len(rig.events), len(rig.states)
    assert rig.sim.sim("drop").startswith("ok")
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop after the dropped connection")
    assert stop.code == "arm_disconnected" and "connection to the arm controller" in stop.message, stop
    st = rig.wait_state("stopped", since=n_states)
    assert st.code == "arm_disconnected", st
    # ur-rtde's own reconnect threads crash within about a second when they do: the bus stays live
    assert _answers_for(rig, 3.0) >= 3
    assert rig.alive(), rig.log_text()
    assert [r for r in rig.audit_records() if r.get("code") == "arm_disconnected"], rig.audit_records()[-5:]
    n = len(rig.events)
    rig.reset()
    done = rig.wait_event(lambda e: e.code == "arm_recovered", since=n, what="the arm back after the reset")
    assert "new connection process" in done.message, done
    second = _connection_process(rig.service.pid)
    assert second is not None and second != first
    assert rig.query_state().state == "idle", rig.describe()
    rig.go("FG3")
    assert rig.alive(), rig.log_text()


def test_a_crash_in_ur_rtde_ends_only_the_connection_process(rig):
    """The connection process killed by SIGSEGV mid-motion (what ur-rtde's crash does to it): the service
    stops with the cause, stays on the bus, and a reset brings the arm back with a new process."""
    rig.go()
    child = _connection_process(rig.service.pid)
    assert child is not None
    n, n_states = len(rig.events), len(rig.states)
    os.kill(child, signal.SIGSEGV)
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop as the connection process died")
    # the loop's cause (the process ended with SIGSEGV) or the supervisor's (the link is down), whichever
    # saw it first; the reset below names the crash in any case
    assert stop.code == "arm_disconnected" and "connection" in stop.message, stop
    assert rig.wait_state("stopped", since=n_states).code == "arm_disconnected"
    assert _answers_for(rig, 1.0) >= 1
    assert rig.alive(), rig.log_text()
    n = len(rig.events)
    rig.reset()
    done = rig.wait_event(lambda e: e.code == "arm_recovered", since=n, what="the arm back after the reset")
    assert "ended with SIGSEGV" in done.message, done
    rig.go("FG3")
    assert rig.alive(), rig.log_text()
