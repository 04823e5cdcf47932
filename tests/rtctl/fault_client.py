"""A control-loop client process for the fault tests: ArmAdapter + ControlLoop against one simulator.

``python fault_client.py SCENARIO CONFIG_TOML HOST OUT_JSON``

It runs one scenario, writes what it observed to OUT_JSON, then disconnects.  It is a process of
its own because ur-rtde 1.6.5 sometimes aborts or segfaults in its background threads after an
injected fault (dropped connections, a long-delayed stream): that must not take the test runner
down, and the loop runs in its own process in the service as well.  The assertions are made by
the test (test_faults_integration.py) on the JSON.

Scenarios: the fault commands of FAULT_COMMANDS, ``refuse`` (refuse + drop, then a reconnect
attempt), ``jump`` (a raw ur-rtde servoL jump, bypassing our checks), ``recover`` (protective
stop, early unlock, recovery on request, motion again) and ``stream`` (report "moving", then keep
streaming the slow move until killed).
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(1, str(Path(__file__).resolve().parents[1]))  # tests/, for motion_rig's import of waiting

import numpy as np  # noqa: E402  (after the path above)
from motion_rig import REST_SPEED_M_S, DashboardLine, poll  # noqa: E402  (the script's directory is on sys.path)

TIMEOUT_S = 5.0
# after a stop under a delayed stream the loop thread can sit for seconds in ur-rtde (servoStop
# waits for the controller's "done", the next kickWatchdog for "ready"), so the first cycle end
# that shows "halted" may come late even though the stop itself was sent at once
HALT_TIMEOUT_S = 15.0
MOVING_M_S = 0.03  # inject once the TCP moves at least this fast

FAULT_COMMANDS = {
    "drop": ("drop", None),
    "freeze": ("freeze 1.0", None),
    "latency": ("latency 600", "latency 0"),
    "jitter": ("latency 0 900", "latency 0"),
    "protective_stop": ("protective-stop test fault", None),
    "estop": ("estop", None),
}


def _speed(state) -> float:
    return float(np.linalg.norm(state.tcp_speed[:3]))


def _halted_at_rest(s: dict) -> bool:
    # at rest; the mode may still be "servo" (holding the last target) when the loop leaves the
    # halt to the controller (a link it considers down), so only the motion is checked
    return s["tcp_speed_m_s"] < REST_SPEED_M_S


def _start_long_move(loop) -> None:
    goal = loop.state.tcp_pose.copy()
    goal[0] += 0.15  # 3 s at 0.05 m/s: still moving whenever a fault is injected
    loop.call(lambda: loop.move_to(goal))
    if not loop.wait_until(lambda lp: _speed(lp.state) > MOVING_M_S, TIMEOUT_S):
        raise AssertionError("never got moving")
    if loop.stats.stops:
        raise AssertionError(f"stopped before the fault: {loop.stats.stops}")


def _after_stop(sim, loop, out: dict, clear: str | None) -> None:
    """Record the rest state after the stop, then whether anything moves while the loop keeps cycling."""
    rest = poll(sim.state, _halted_at_rest, what="simulated TCP halted at rest")
    out["rest"] = rest
    out["loop_servo_at_rest"] = loop.stats.servo_commands
    if clear:
        sim.sim(clear)
    c0 = loop.stats.cycles
    if loop.halted:
        out["kept_cycling"] = loop.wait_until(lambda lp: lp.stats.cycles >= c0 + 150, 3 * TIMEOUT_S)
    else:  # the loop thread is stuck (see the refuse scenario): let controller time pass instead
        out["kept_cycling"] = False
        t0 = sim.state()["time_s"]
        poll(sim.state, lambda st: st["time_s"] > t0 + 0.3, what="0.3 s of controller time")
    out["later"] = sim.state()
    out["loop_servo_later"] = loop.stats.servo_commands
    out["halted"], out["moving"] = loop.halted, loop.moving


def _stops(loop) -> list[dict]:
    return [
        {"code": s.code, "reason": s.reason, "cycle": s.cycle, "time_s": s.time_s} for s in loop.stats.stops
    ]


def run(scenario: str, config: str, host: str, out: dict) -> None:
    from rtctl.arm import ArmAdapter, ArmError
    from rtctl.config import load_config
    from rtctl.loop import ControlLoop
    from rtctl.sim.process import SimulatorProcess
    from safety.reactions import ArmReactions

    sim = SimulatorProcess(host=host)  # only its dashboard helpers: the test owns the process
    cfg = load_config(config, overrides={"arm": {"host": host}, "limits": {"max_speed_m_s": 0.05}})

    if scenario == "jump":
        import rtde_control
        import rtde_receive

        receive = rtde_receive.RTDEReceiveInterface(host, 500.0)
        control = rtde_control.RTDEControlInterface(
            host, 500.0, rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
        )
        pose = receive.getActualTCPPose()
        jump = list(pose)
        jump[0] += 0.05  # 50 mm in one servoL
        control.servoL(jump, 0.0, 0.0, 0.002, 0.03, 300.0)
        out["state"] = poll(sim.state, lambda s: s["safety_mode"] == 3, what="protective stop after the jump")
        out["rtde_protective_stopped"] = poll(
            receive.isProtectiveStopped, bool, what="protective stop over RTDE"
        )
        out["safetystatus"] = sim.command("safetystatus")
        out["rest"] = poll(sim.state, _halted_at_rest, what="arm halted")
        out["start_pose"] = list(pose)
        out["done"] = True
        control.disconnect()
        receive.disconnect()
        return

    arm = ArmAdapter.from_config(cfg)
    loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop))
    arm.connect()
    loop.start()
    try:
        if not loop.wait_until(lambda lp: lp.state is not None, TIMEOUT_S):
            raise AssertionError("no arm state")
        _start_long_move(loop)
        if scenario in FAULT_COMMANDS:
            command, clear = FAULT_COMMANDS[scenario]
            out["inject_t_s"] = time.monotonic()  # the loop clock (StopRecord.time_s)
            out["reply"] = sim.sim(command)
            out["halted_in_time"] = loop.wait_until(lambda lp: lp.halted, HALT_TIMEOUT_S)
            out["stops"] = _stops(loop)
            _write(out)  # now, in case ur-rtde crashes this process later
            _after_stop(sim, loop, out, clear)
        elif scenario == "stream":  # keep streaming until killed (the watchdog test kills -9)
            out["moving"] = True
            _write(out)
            loop.wait_until(lambda lp: lp.halted, 120.0)
            out["stops"] = _stops(loop)
        elif scenario == "refuse":
            # refusing covers the dashboard too: keep one dashboard connection open to undo it later
            dash = DashboardLine(host)
            out["reply"] = dash.ask("sim refuse on")
            dash.ask("sim drop")  # the open RTDE and script connections go; new ones are refused
            out["halted_in_time"] = loop.wait_until(lambda lp: lp.halted, TIMEOUT_S)
            out["stops"] = _stops(loop)
            _write(out)
            other = ArmAdapter(cfg.arm, cfg.servo, 1.0 / cfg.loop.rate_hz)
            try:
                other.connect()
                out["reconnect"] = {"code": None, "message": "connected", "connected": other.connected}
            except ArmError as exc:
                out["reconnect"] = {"code": exc.code, "message": str(exc), "connected": other.connected}
            _write(out)
            out["refuse_off"] = dash.ask("sim refuse off")
            _after_stop(sim, loop, out, None)
        elif scenario == "recover":
            sim.sim("protective-stop test fault")
            out["halted_in_time"] = loop.wait_until(lambda lp: lp.halted, HALT_TIMEOUT_S)
            out["stops"] = _stops(loop)
            out["state_flags"] = [loop.state.protective_stopped, loop.state.program_running]
            _after_stop(sim, loop, out, None)
            out["early_unlock"] = sim.command("unlock protective stop")
            out["early_state"] = sim.state()
            out["events_before"] = json.loads(sim.sim("events"))
            _write(out)
            t = time.monotonic()
            timeout_s = cfg.simulator.unlock_delay_s + 10.0
            if hasattr(loop, "recover_protective_stop"):
                # the loop suspends its arm I/O while this thread unlocks and reuploads
                loop.recover_protective_stop(timeout_s)
                loop.call(loop.clear_halt)
            else:
                # ur-rtde's control interface is not thread-safe: the loop thread must not kick the
                # watchdog while this thread reuploads the script, so pause it (the watchdog is off
                # while protective-stopped) and continue with a new loop right after (a restarted
                # ControlLoop thread would not get its real-time priority again)
                loop.shutdown()
                arm.recover_protective_stop(timeout_s)
                loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop))
                loop.start()
                loop.wait_until(lambda lp: lp.state is not None, TIMEOUT_S)
            out["recover_s"] = time.monotonic() - t
            out["recovered"] = sim.state()
            out["events_after"] = json.loads(sim.sim("events"))
            out["running_again"] = loop.wait_until(
                lambda lp: lp.state.program_running and not lp.state.protective_stopped, TIMEOUT_S
            )
            goal = loop.state.tcp_pose.copy()
            goal[2] -= 0.01
            loop.call(lambda: loop.move_to(goal))
            out["arrived"] = loop.wait_until(
                lambda lp: (
                    not lp.moving
                    and np.linalg.norm(lp.state.tcp_pose[:3] - goal[:3]) < 0.0005
                    and _speed(lp.state) < 1e-4
                ),
                TIMEOUT_S,
            )
            out["final_error_mm"] = float(np.linalg.norm(loop.state.tcp_pose[:3] - goal[:3]) * 1000)
            out["stops_after"] = _stops(loop)
        else:
            raise ValueError(f"unknown scenario {scenario!r}")
        out["done"] = True
    finally:
        loop.shutdown()
        _write(out)  # before disconnect: ur-rtde may abort there after a fault
        arm.disconnect()


def _write(out: dict) -> None:
    with open(OUT_PATH + ".tmp", "w") as fh:
        json.dump(out, fh)
    import os

    os.replace(OUT_PATH + ".tmp", OUT_PATH)


if __name__ == "__main__":
    scenario, config, host, OUT_PATH = sys.argv[1:5]
    result: dict = {"scenario": scenario, "done": False}
    try:
        run(scenario, config, host, result)
    except BaseException:
        result["error"] = traceback.format_exc()
    _write(result)
