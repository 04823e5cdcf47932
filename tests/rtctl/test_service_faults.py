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
        "loop_starved", "script_not_running", "arm_state_stale", "overrun_streak", "stale_robot_state"
    ), stop
    rig.wait_event(lambda e: e.kind == "stop" or e.kind == "transition", since=n)
    n = len(rig.events)
    rig.reset()
    done = rig.wait_event(lambda e: e.code == "arm_recovered", since=n, what="the arm recovered after the reset")
    assert "uploaded the control script again" in done.message, done
    assert rig.query_state().state == "idle", rig.describe()
    rig.go("FG3")
    assert not [e for e in rig.events[n:] if e.kind == "stop"], rig.describe()


def test_dropped_connection_never_freezes_the_bus_side(rig):
    rig.go()
    n = len(rig.events)
    assert rig.sim.sim("drop").startswith("ok")
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop after the dropped connection")
    assert rig.alive(), rig.log_text()
    q = rig.query_state()
    assert q is not None and q.state == "stopped", q
    n = len(rig.events)
    rig.stop("after the drop")
    rig.wait_event(lambda e: e.kind == "stop" and "already stopped" in e.message, since=n,
                   what="the safety officer's stop recorded while stopped")
    assert rig.alive(), rig.log_text()


@pytest.mark.xfail(reason="ur-rtde 1.6.5 segfaults in its own reconnect threads after a dropped connection "
                   "(seen with no call from the caller at all): needs the adapter in a process of its own",
                   strict=False)
def test_reset_after_a_dropped_connection_brings_the_arm_back(rig):
    rig.go()
    n = len(rig.events)
    assert rig.sim.sim("drop").startswith("ok")
    rig.wait_event(lambda e: e.kind == "stop", since=n, what="a stop after the dropped connection")
    n = len(rig.events)
    rig.reset()
    rig.wait_event(lambda e: e.code == "arm_recovered", since=n, what="the arm recovered after the reset")
    rig.go("FG3")
    assert rig.alive(), rig.log_text()
