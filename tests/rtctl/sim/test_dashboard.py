"""Dashboard replies of the simulator, exact where ur-rtde 1.6.5 relies on them
(its dashboard client's parsing), and the `sim ...` fault-injection commands.

The replies are asked of an in-process ControllerSimulator that is not started (no sockets, no
physics thread); one test checks the same over a real dashboard socket.
"""

from __future__ import annotations

import json
import re
import socket

import pytest

from rtctl.config import load_config
from rtctl.sim.controller import ControllerSimulator
from rtctl.sim.process import free_loopback_host
from rtctl.sim.rtde_protocol import (
    PAUSED,
    PLAYING,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE,
    SAFETY_ROBOT_ESTOP,
    STOPPED,
)


def _sim(**settings) -> ControllerSimulator:
    s = load_config(overrides={"simulator": {"realtime_priority": 0, **settings}}).simulator
    return ControllerSimulator(s)


def _play(sim: ControllerSimulator) -> None:
    """A control script arrives (as ur-rtde uploads it)."""
    sim._program_received("def rtde_control():\n  reg_offset_int = 0\n  sync()\nend\n")
    assert sim.runtime_state == PLAYING


def test_polyscope_version_has_four_numbers_and_serial_is_digits():
    sim = _sim()
    assert re.search(r"\d+\.\d+\.\d+\.\d+", sim.dashboard_command("PolyscopeVersion"))
    assert sim.dashboard_command("PolyscopeVersion").startswith("URSoftware 5.15.0.0")
    assert sim.dashboard_command("get serial number").isdigit()


def test_remote_control_and_stop_replies():
    sim = _sim()
    assert "true" in sim.dashboard_command("is in remote control")
    _play(sim)
    assert sim.dashboard_command("stop") == "Stopped"
    assert sim.runtime_state == STOPPED
    assert sim.dashboard_command("programState") == "STOPPED rtde_control"


def test_unlock_is_refused_during_the_hold_off_with_the_controllers_words():
    sim = _sim(unlock_delay_s=60.0)
    _play(sim)
    assert sim.sim_command("protective-stop test") == "ok protective stop"
    assert sim.safety_mode == SAFETY_PROTECTIVE and sim.runtime_state == PAUSED
    assert sim.dashboard_command("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
    reply = sim.dashboard_command("unlock protective stop")
    assert reply.startswith("Cannot unlock protective stop until 5s after occurrence")
    assert sim.safety_mode == SAFETY_PROTECTIVE  # refused: nothing changed


def test_unlock_after_the_hold_off_releases():
    sim = _sim(unlock_delay_s=0.0)
    _play(sim)
    sim.sim_command("protective-stop")
    assert sim.dashboard_command("unlock protective stop") == "Protective stop releasing"
    assert sim.safety_mode == SAFETY_NORMAL
    assert sim.dashboard_command("safetystatus") == "Safetystatus: NORMAL"
    assert not sim.arm.halted


def test_script_is_refused_while_protective_stopped():
    sim = _sim(unlock_delay_s=60.0)
    sim.sim_command("protective-stop")
    sim._program_received("def rtde_control():\n  sync()\nend\n")
    assert sim.runtime_state != PLAYING
    assert any("refused" in text for _, text in sim.events)


def test_mode_and_power_replies():
    sim = _sim()
    assert sim.dashboard_command("robotmode") == "Robotmode: RUNNING"
    assert sim.dashboard_command("power off") == "Powering off"
    assert sim.dashboard_command("robotmode") == "Robotmode: POWER_OFF"
    assert sim.dashboard_command("power on") == "Powering on"
    assert sim.dashboard_command("brake release") == "Brake releasing"
    assert sim.dashboard_command("robotmode") == "Robotmode: RUNNING"
    assert sim.dashboard_command("close safety popup") == "closing safety popup"
    assert sim.dashboard_command("running") == "Program running: false"


def test_unknown_dashboard_command():
    assert _sim().dashboard_command("make coffee") == "could not understand: 'make coffee'"


def test_state_and_peaks_are_json():
    sim = _sim()
    state = json.loads(sim.sim_command("state"))
    assert state["runtime_state"] == STOPPED and state["safety_mode"] == SAFETY_NORMAL
    assert len(state["tcp_pose"]) == 6 and len(state["q_rad"]) == 6
    assert json.loads(sim.sim_command("peaks reset")) == {"peak_speed_m_s": 0.0, "peak_accel_m_s2": 0.0}
    assert json.loads(sim.sim_command("io-log")) == []


def test_fault_commands_set_the_faults():
    sim = _sim()
    assert sim.sim_command("refuse on") == "ok refuse on" and sim.faults.refuse_connections
    assert sim.sim_command("refuse off") == "ok refuse off" and not sim.faults.refuse_connections
    assert sim.sim_command("latency 40 10").startswith("ok latency 40.0 ms jitter 10.0 ms")
    assert sim.faults.latency_s == pytest.approx(0.040) and sim.faults.jitter_s == pytest.approx(0.010)
    assert sim.sim_command("freeze 0.5") == "ok frozen for 0.5 s"


def test_estop_and_release():
    sim = _sim()
    _play(sim)
    assert sim.sim_command("estop") == "ok estop"
    assert sim.safety_mode == SAFETY_ROBOT_ESTOP and sim.runtime_state == STOPPED and sim.arm.halted
    assert sim.dashboard_command("safetystatus") == "Safetystatus: ROBOT_EMERGENCY_STOP"
    assert sim.sim_command("estop release") == "ok estop released"
    assert sim.safety_mode == SAFETY_NORMAL and not sim.arm.halted


def test_guide_needs_teach_mode():
    sim = _sim()
    assert sim.sim_command("guide 0.1 0.2 0.3") == "error: not in teach mode"
    sim.arm.teach(True)
    assert sim.sim_command("guide 0.1 0.2 0.3") == "ok guiding"


@pytest.mark.parametrize(
    "line,words",
    [
        ("freeze abc", "could not convert"),
        ("freeze -1", "not a finite non-negative number"),
        ("freeze nan", "not a finite non-negative number"),
        ("latency", "index out of range"),
        ("guide 0.1", "guide needs X Y Z"),
        ("warp 9", "unknown sim command 'warp'"),
        ("", "empty sim command"),
    ],
)
def test_bad_sim_commands_are_errors_and_change_nothing(line, words):
    sim = _sim()
    before = (sim.faults.freeze_until_s, sim.faults.latency_s, sim.faults.jitter_s)
    reply = sim.sim_command(line)
    assert reply.startswith("error:") and words in reply
    assert (sim.faults.freeze_until_s, sim.faults.latency_s, sim.faults.jitter_s) == before


def test_dashboard_socket_greets_and_answers_line_by_line():
    host = free_loopback_host()
    settings = load_config(overrides={"simulator": {"host": host, "realtime_priority": 0}}).simulator
    with ControllerSimulator(settings) as sim:
        with socket.create_connection((host, sim.dashboard_port), timeout=5.0) as s:
            f = s.makefile("rwb", buffering=0)
            assert f.readline() == b"Connected: Universal Robots Dashboard Server\n"
            f.write(b"robotmode\n")
            assert f.readline() == b"Robotmode: RUNNING\n"
            f.write(b"sim peaks\n")
            assert json.loads(f.readline()) == {"peak_speed_m_s": 0.0, "peak_accel_m_s2": 0.0}
            f.write(b"quit\n")
            assert f.readline() == b"Disconnected\n"
            assert f.readline() == b""  # the server closes after quit


def test_teach_mode_changes_are_written_to_the_event_log():
    from rtctl.sim.controller import CMD_END_TEACH, CMD_TEACH

    sim = _sim()
    _play(sim)
    sim._start_command(CMD_TEACH)
    sim._start_command(CMD_END_TEACH)
    texts = [text for _, text in sim.events]
    assert "teach mode on (arm TEACH)" in texts and "teach mode off (arm IDLE)" in texts
    assert texts.index("teach mode on (arm TEACH)") < texts.index("teach mode off (arm IDLE)")


def test_a_stalled_physics_thread_is_written_to_the_event_log():
    """A real controller never stalls; the simulator says when it was held off (here: its lock, 0.15 s)."""
    import threading
    import time

    host = free_loopback_host()
    settings = load_config(overrides={"simulator": {"host": host, "realtime_priority": 0}}).simulator
    with ControllerSimulator(settings) as sim:
        assert not any("physics ran" in text for _, text in sim.events)
        with sim.lock:  # the physics thread waits for this lock: a stall of 0.15 s, far above 20 ms
            threading.Event().wait(0.15)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not any("physics ran" in t for _, t in sim.events):
            threading.Event().wait(0.01)
        stalls = [text for _, text in sim.events if "physics ran" in text]
    assert stalls, "no stall event after holding the physics off for 0.15 s"
    late_ms = float(re.search(r"ran (\d+) ms late", stalls[0]).group(1))
    assert late_ms >= 100.0  # >= 0.15 s less the period in flight, with margin


def test_a_failing_physics_tick_is_a_protective_stop_and_the_stream_goes_on(monkeypatch):
    """A simulator bug once killed the physics thread and left clients reconnecting forever."""
    import threading
    import time

    host = free_loopback_host()
    settings = load_config(overrides={"simulator": {"host": host, "realtime_priority": 0}}).simulator
    with ControllerSimulator(settings) as sim:
        calls = {"n": 0}
        real_step = sim.arm.step

        def step_once_broken(dt, now_s):
            calls["n"] += 1
            if calls["n"] == 1:
                raise ValueError("broken tick")
            return real_step(dt, now_s)

        monkeypatch.setattr(sim.arm, "step", step_once_broken)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and calls["n"] < 50:
            threading.Event().wait(0.01)
        texts = [text for _, text in sim.events]
        state = (sim.safety_mode, calls["n"])
    assert "simulator fault: ValueError('broken tick')" in texts
    assert state[0] == SAFETY_PROTECTIVE
    assert state[1] >= 50  # the physics kept ticking after the fault
