"""ArmAdapter with the real ur-rtde 1.6.5 client against `rtctl sim`: connect, read, disconnect,
and a clear ArmError for each reason a connection cannot be made."""

from __future__ import annotations

import json

import numpy as np
import pytest
from motion_rig import poll

from rtctl.arm import ArmAdapter, ArmError
from rtctl.sim.process import free_loopback_host
from rtctl.tcp_nodelay import nodelay_of

pytestmark = pytest.mark.integration


def _adapter(cfg) -> ArmAdapter:
    return ArmAdapter(cfg.arm, cfg.servo, 1.0 / cfg.loop.rate_hz)


def test_connect_read_state_disconnect(shared_sim, config_for):
    cfg = config_for(shared_sim)
    before = shared_sim.state()
    arm = _adapter(cfg)
    arm.connect()
    try:
        assert arm.connected
        arm.kick_watchdog()
        s = arm.read_state()
        sim_state = shared_sim.state()
        assert s.healthy and s.program_running and s.connected
        assert (s.robot_mode, s.safety_mode, s.runtime_state) == (7, 1, 2)
        assert not s.protective_stopped and not s.emergency_stopped
        # the arm is at rest, so the streamed state equals the simulator's own (m, rad)
        np.testing.assert_allclose(s.tcp_pose, sim_state["tcp_pose"], atol=1e-9)
        np.testing.assert_allclose(s.q, sim_state["q_rad"], atol=1e-9)
        assert s.tcp_pose.shape == (6,) and s.q.shape == (6,) and s.tcp_speed.shape == (6,)
        assert sim_state["scripts_received"] == before["scripts_received"] + 1
        # Nagle is off on ur-rtde's RTDE sockets: a stop written mid-cycle is sent at once
        assert nodelay_of(cfg.arm.host, cfg.arm.rtde_port) == [1, 1, 1]
        if hasattr(arm, "arm_watchdog"):  # armed by the loop thread right before its first cycle
            arm.arm_watchdog()
            sim_state = shared_sim.state()
        assert sim_state["watchdog_min_hz"] == cfg.arm.watchdog_min_frequency_hz
    finally:
        arm.disconnect()
    assert not arm.connected
    with pytest.raises(ArmError) as info:
        arm.read_state()
    assert info.value.code == "disconnected"
    # disconnect stops the control script on the controller
    poll(shared_sim.state, lambda st: st["runtime_state"] != 2, what="script stopped after disconnect")


def test_nothing_listening_is_unreachable(config_for):
    class Nowhere:
        host = free_loopback_host()  # UR ports free: nothing listens there
        config = None

    cfg = config_for(Nowhere, override=None)
    arm = _adapter(cfg)
    with pytest.raises(ArmError) as info:
        arm.connect()
    assert info.value.code == "unreachable"
    msg = str(info.value)
    assert f"{Nowhere.host}:{cfg.arm.rtde_port}" in msg and "unreachable" in msg and "rtctl sim" in msg
    assert not arm.connected


def test_protective_stopped_arm_is_refused_with_its_reason(sim, config_for):
    assert sim.sim("protective-stop test") == "ok protective stop"
    arm = _adapter(config_for(sim))
    with pytest.raises(ArmError) as info:
        arm.connect()
    assert info.value.code == "protective_stop"
    assert "protective-stopped" in str(info.value) and "recover" in str(info.value)
    assert not arm.connected
    arm.disconnect()


def test_emergency_stopped_arm_is_refused_with_its_reason(sim, config_for):
    assert sim.sim("estop") == "ok estop"
    arm = _adapter(config_for(sim))
    with pytest.raises(ArmError) as info:
        arm.connect()
    assert info.value.code == "emergency_stop"
    assert "emergency-stopped" in str(info.value)
    assert not arm.connected
    arm.disconnect()


def test_control_script_that_cannot_start_is_script_not_running(sim, config_for):
    """Powered off: the controller refuses the uploaded script; ur-rtde gives up after its 5 s timeout."""
    assert sim.command("power off") == "Powering off"
    arm = _adapter(config_for(sim))
    with pytest.raises(ArmError) as info:
        arm.connect()
    assert info.value.code == "script_not_running"
    assert "control script" in str(info.value) and sim.host in str(info.value)
    assert not arm.connected
    arm.disconnect()
    assert any("refused" in text for _, text in json.loads(sim.sim("events")))
