"""The simulated controller's dashboard server (port 29999) and its ``sim ...`` commands.

The replies ur-rtde 1.6.5 relies on are exact (checked by running ur-rtde 1.6.5 against it).  Lines starting
with ``sim`` are the simulator's own test and fault-injection commands (:meth:`Dashboard.sim_reply`);
a real controller would answer them "could not understand".  Every command is answered under the
controller's lock, so a reply and the state change it reports are one step for the physics.
"""

from __future__ import annotations

import json
import math
import random
import socket
import time
from typing import TYPE_CHECKING

from .rtde_protocol import (
    PAUSED,
    PLAYING,
    ROBOT_MODE_IDLE,
    ROBOT_MODE_POWER_OFF,
    ROBOT_MODE_RUNNING,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE,
    SAFETY_ROBOT_ESTOP,
)

if TYPE_CHECKING:
    from .controller import ControllerSimulator


class Dashboard:
    """Dashboard line protocol and ``sim`` commands of one :class:`~.controller.ControllerSimulator`."""

    def __init__(self, controller: ControllerSimulator):
        self.controller = controller

    def serve(self, sock: socket.socket, addr) -> None:
        """One dashboard connection: the greeting, then one reply line per command line."""
        f = sock.makefile("rwb", buffering=0)
        try:
            f.write(b"Connected: Universal Robots Dashboard Server\n")
            for raw in f:
                line = raw.decode("utf-8", "replace").strip()
                reply = self.reply(line)
                f.write((reply + "\n").encode())
                if line == "quit":
                    break
        except OSError:
            pass
        finally:
            try:
                f.close()
                sock.close()
            except OSError:
                pass

    def reply(self, line: str) -> str:
        """Answer one dashboard line as a UR controller would."""
        ctl = self.controller
        cmd = line.strip()
        low = cmd.lower()
        if low.startswith("sim ") or low == "sim":
            return self.sim_reply(cmd[3:].strip())
        with ctl.lock:
            if low == "polyscopeversion":
                v = ctl.settings.controller_version
                return f"URSoftware {v}.0 (simulated rtctl controller)"
            if low == "get serial number":
                return ctl.settings.serial_number
            if low == "is in remote control":
                return "true"
            if low == "stop":
                ctl.stop_program("dashboard stop")
                return "Stopped"
            if low == "play":
                return "Failed to execute: play"
            if low == "pause":
                if ctl.runtime_state == PLAYING:
                    ctl.runtime_state = PAUSED
                    ctl.arm.stop(ctl.arm.program_stop_decel_m_s2)
                return "Pausing program"
            if low == "unlock protective stop":
                if ctl.safety_mode != SAFETY_PROTECTIVE:
                    return "Protective stop releasing"
                held = ctl.now_s() - (ctl.protective_since_s or 0.0)
                if held < ctl.settings.unlock_delay_s:
                    return (
                        "Cannot unlock protective stop until 5s after occurrence. "
                        "Always inspect cause of protective stop before unlocking"
                    )
                ctl.safety_mode = SAFETY_NORMAL
                ctl.protective_since_s = None
                ctl.arm.release()
                ctl.record_event("protective stop released")
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "power on":
                ctl.robot_mode = ROBOT_MODE_IDLE
                return "Powering on"
            if low == "brake release":
                ctl.robot_mode = ROBOT_MODE_RUNNING
                return "Brake releasing"
            if low == "power off":
                ctl.stop_program("power off")
                ctl.robot_mode = ROBOT_MODE_POWER_OFF
                return "Powering off"
            if low == "robotmode":
                names = {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}
                return f"Robotmode: {names.get(ctl.robot_mode, str(ctl.robot_mode))}"
            if low in ("safetystatus", "safetymode"):
                names = {1: "NORMAL", 3: "PROTECTIVE_STOP", 7: "ROBOT_EMERGENCY_STOP"}
                head = "Safetystatus" if low == "safetystatus" else "Safetymode"
                return f"{head}: {names.get(ctl.safety_mode, str(ctl.safety_mode))}"
            if low == "programstate":
                state = {PLAYING: "PLAYING", PAUSED: "PAUSED"}.get(ctl.runtime_state, "STOPPED")
                return f"{state} {ctl.program_name}"
            if low == "running":
                return f"Program running: {'true' if ctl.runtime_state == PLAYING else 'false'}"
            if low == "is program saved":
                return "true"
            if low == "quit":
                return "Disconnected"
        return f"could not understand: '{cmd}'"

    def sim_reply(self, text: str) -> str:
        """Test and fault-injection commands (dashboard ``sim ...``); replies ``ok ...`` or ``error: ...``.

        ``state`` (JSON), ``peaks`` / ``peaks reset``, ``io-log``, ``events``, ``stop-times``, ``braking``,
        ``servo-starts``, ``refuse on|off``, ``drop`` (close every RTDE connection, stop the program),
        ``freeze SECONDS``, ``latency MS [JITTER_MS]``, ``protective-stop [REASON]``,
        ``estop`` / ``estop release``, ``guide X Y Z`` (hand-guide in teach mode, m).
        """
        ctl = self.controller
        parts = text.split()
        if not parts:
            return "error: empty sim command"
        op, args = parts[0].lower(), parts[1:]
        try:
            with ctl.lock:
                if op == "state":
                    return json.dumps(ctl.snapshot())
                if op == "peaks":
                    if args[:1] == ["reset"]:
                        ctl.arm.peak_speed_m_s = 0.0
                        ctl.arm.peak_accel_m_s2 = 0.0
                    return json.dumps(
                        {
                            "peak_speed_m_s": ctl.arm.peak_speed_m_s,
                            "peak_accel_m_s2": ctl.arm.peak_accel_m_s2,
                        }
                    )
                if op == "stop-times":
                    return json.dumps(ctl.stop_seen_monotonic[-5000:])
                if op == "braking":
                    return json.dumps(list(ctl.arm.braking_log))
                if op == "servo-starts":
                    return json.dumps(ctl.servo_start_monotonic[-5000:])
                if op == "io-log":
                    return json.dumps(ctl.digital_log)
                if op == "events":
                    return json.dumps(ctl.events[-200:])
                if op == "refuse":
                    ctl.faults.refuse_connections = args[:1] == ["on"]
                    return f"ok refuse {'on' if ctl.faults.refuse_connections else 'off'}"
                if op == "drop":
                    n = ctl.rtde.close_all()
                    ctl.stop_program("connections dropped (fault injection)")
                    return f"ok dropped {n}"
                if op == "freeze":
                    seconds = _finite(args[0], "freeze SECONDS")
                    ctl.faults.freeze_until_s = time.monotonic() + seconds
                    return f"ok frozen for {seconds} s"
                if op == "latency":
                    ctl.faults.latency_s = _finite(args[0], "latency MS") / 1000.0
                    ctl.faults.jitter_s = _finite(args[1], "JITTER_MS") / 1000.0 if len(args) > 1 else 0.0
                    return (f"ok latency {ctl.faults.latency_s * 1e3} ms "
                            f"jitter {ctl.faults.jitter_s * 1e3} ms")
                if op == "protective-stop":
                    ctl.protective_stop(" ".join(args) or "triggered by fault injection")
                    return "ok protective stop"
                if op == "estop":
                    if args[:1] == ["release"]:
                        ctl.safety_mode = SAFETY_NORMAL
                        ctl.arm.release()
                        return "ok estop released"
                    ctl.arm.protective_stop("emergency stop")
                    ctl.safety_mode = SAFETY_ROBOT_ESTOP
                    ctl.stop_program("emergency stop")
                    return "ok estop"
                if op == "guide":
                    xyz = [_coordinate(a, "guide X Y Z") for a in args[:3]]
                    if len(xyz) != 3:
                        return "error: guide needs X Y Z in metres"
                    noise = ctl.settings.teach_noise_mm / 1000.0
                    xyz = [v + random.gauss(0.0, noise) for v in xyz]
                    if not ctl.arm.guide_to(xyz):
                        return "error: not in teach mode"
                    return "ok guiding"
        except (IndexError, ValueError) as exc:
            return f"error: {exc}"
        return f"error: unknown sim command '{op}'"


def _coordinate(text: str, what: str) -> float:
    v = float(text)
    if not math.isfinite(v) or abs(v) > 2.0:
        raise ValueError(f"{what}: {text!r} is not a finite coordinate within 2 m")
    return v


def _finite(text: str, what: str) -> float:
    v = float(text)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{what}: {text!r} is not a finite non-negative number")
    return v
