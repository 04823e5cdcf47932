"""ControllerSimulator: a UR e-series controller on loopback for the real ur-rtde client.

Servers (127.0.0.1 by default; ports from [simulator]):

- dashboard (29999): line protocol with a greeting; the replies ur-rtde 1.6.5
  relies on are exact (see shared/docs/ur-rtde-protocol.md).  Lines starting
  with ``sim`` are the simulator's own test and fault-injection commands
  (:meth:`ControllerSimulator.sim_command`); a real controller would answer
  them "could not understand".
- RTDE (30004): protocol version 2, recipes parsed generically, outputs
  streamed at ``output_rate_hz`` to every started connection.
- script (30003): receives the uploaded ``def rtde_control(): ... end``
  program; a program starts only while the arm is not protective-stopped.

One physics thread ticks the :class:`~.arm_model.ArmModel` at the output rate
(``next += period``; missed ticks are integrated, not dropped, so simulated
time keeps up with wall time) and queues one output package per started
connection; each connection has its own writer thread so a slow or frozen
client never stalls the physics, and so injected latency/jitter applies per
connection.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import random
import re
import socket
import sys
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..cpu_latency import CpuLatencyRequest
from . import rtde_protocol as rp
from .arm_model import ArmModel, Mode

log = logging.getLogger(__name__)

# runtime_state values
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED = 0, 1, 2, 3, 4
# safety modes
SAFETY_NORMAL, SAFETY_PROTECTIVE, SAFETY_ROBOT_ESTOP = 1, 3, 7
ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7

# commands the script treats as realtime: processed at once, o0 stays "ready"
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
CMD_MOVEL, CMD_SPEEDL, CMD_SPEED_STOP, CMD_SERVO_STOP = 3, 10, 15, 16
CMD_TEACH, CMD_END_TEACH, CMD_SERVOL, CMD_PROTECTIVE_STOP = 18, 19, 24, 31
CMD_STOPL, CMD_STOPJ, CMD_SET_WATCHDOG, CMD_STOP_SCRIPT = 33, 34, 35, 255

_OFFSET_RE = re.compile(r"reg_offset_int\s*=\s*(\d+)")


@dataclass
class Faults:
    """Injected faults (set through ``sim`` dashboard commands or directly in tests)."""

    refuse_connections: bool = False
    freeze_until_s: float = 0.0  # no output packages until then (monotonic)
    latency_s: float = 0.0
    jitter_s: float = 0.0


@dataclass
class _Conn:
    sock: socket.socket
    addr: tuple
    outputs: tuple[list[str], list[str], struct.Struct] | None = None
    output_recipe_id: int = 0
    inputs: dict[int, tuple[list[str], list[str], struct.Struct]] = field(default_factory=dict)
    next_output_id: int = 1  # output and input recipes are numbered separately, from 1
    next_input_id: int = 1
    started: bool = False
    alive: bool = True
    sendq: "queue.Queue[tuple[float, bytes]]" = field(default_factory=lambda: queue.Queue(maxsize=2000))
    last_release_s: float = 0.0
    caught_up: bool = False  # the reader is blocked in recv with nothing unread


class ControllerSimulator:
    """The simulated controller.  Use as a context manager or call start()/stop().

    Parameters
    ----------
    settings : rtctl.config.SimulatorSettings
    port_offset : int
        added to every configured port.  Note that ur-rtde 1.6.5 hard-codes the
        UR ports (29999, 30003, 30004): to run several simulators side by side
        for the real client, give each its own loopback address (127.0.0.2, ...)
        instead.
    """

    def __init__(self, settings, *, port_offset: int = 0):
        self.settings = settings
        self.host = settings.host
        self.dashboard_port = settings.dashboard_port + port_offset
        self.rtde_port = settings.rtde_port + port_offset
        self.script_port = settings.script_port + port_offset
        self.period_s = 1.0 / settings.output_rate_hz
        self.arm = ArmModel(
            home_q=np.array(settings.home_q_rad),
            max_tcp_speed_m_s=settings.max_tcp_speed_m_s,
            max_tcp_accel_m_s2=settings.max_tcp_accel_m_s2,
            bandwidth_per_gain=settings.servo_gain_bandwidth_per_gain_1_s,
            teach_speed_m_s=settings.teach_speed_m_s,
        )
        self.faults = Faults()
        self._lock = threading.RLock()  # guards arm + controller state between servers and physics
        self._stop = threading.Event()
        self._latency: CpuLatencyRequest | None = None  # the wake-up latency request for its CPU
        self._threads: list[threading.Thread] = []
        self._servers: list[socket.socket] = []
        self._conns: list[_Conn] = []
        self._input_owner: dict[str, _Conn] = {}
        self._in_regs: dict[str, float | int] = {}
        self._t0 = time.monotonic()
        # controller state
        self.runtime_state = STOPPED
        self.program_name = "<none>"
        self.reg_offset = 0
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.safety_mode = SAFETY_NORMAL
        self.robot_mode = ROBOT_MODE_RUNNING
        self.protective_since_s: float | None = None
        self.digital_out = 0  # standard digital outputs, bit i = DO i
        self.digital_log: list[tuple[float, int, bool]] = []  # (sim time s, output, level)
        self.events: list[tuple[float, str]] = []
        self.watchdog_min_hz = 0.0
        self._last_kick_s = 0.0
        self._busy_cmd = 0  # non-realtime command being executed
        self._async_move = False
        self.scripts_received = 0
        # system-wide monotonic time each stop command reached the arm model (`sim stop-times`), so a
        # benchmark in another process can time "seen by the controller"
        self.stop_seen_monotonic: list[float] = []
        # ... and each servoL that started a servo stream (`sim servo-starts`): "go seen by the controller"
        self.servo_start_monotonic: list[float] = []
        self.servo_commands = 0
        self.ticks = 0
        self.overrun_ticks = 0
        self.late_event_s = 0.02  # a physics stall this long is written to the event log
        self._physics_failed = False
        # simulated time: the sum of integrated tick lengths (s).  The arm model's speed/accel
        # windows must use this, not wall time: positions advance by exactly dt per tick, so
        # wall-clock tick jitter would otherwise show up as spurious speed/acceleration.
        self.sim_time_s = 0.0
        self.started = threading.Event()

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "ControllerSimulator":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def now_s(self) -> float:
        """Controller time (s since start)."""
        return time.monotonic() - self._t0

    def start(self) -> None:
        """Bind the three servers and start the physics; raises OSError naming a busy port."""
        # one interpreter serves every thread here: a reader thread holding a stop command waits for
        # the interpreter at most this long while the physics or a writer runs (default 5 ms)
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
        # threads inherit the CPU mask of the thread that creates them: pin while spawning, then give the
        # caller its own mask back (an in-process simulator must not pin a test's main thread)
        caller_cpus = os.sched_getaffinity(0)
        cpu = getattr(self.settings, "cpu_affinity", -1)
        if cpu >= 0:
            try:
                os.sched_setaffinity(0, {cpu})
                # the reader of a stop command must not wake from a halted CPU (a controller's never halts)
                self._latency = CpuLatencyRequest(
                    getattr(self.settings, "cpu_wake_latency_us", -1), cpu=cpu, system_wide_fallback=False
                )
                self._latency.open()
            except (OSError, ValueError) as exc:
                log.warning("simulator threads not pinned to CPU %d: %s", cpu, exc)
        try:
            self._start_servers()
        finally:
            os.sched_setaffinity(0, caller_cpus)

    def _start_servers(self) -> None:
        """Bind the dashboard, RTDE and script servers and start their threads and the physics."""
        for port, handler, name in (
            (self.dashboard_port, self._serve_dashboard, "dashboard"),
            (self.rtde_port, self._serve_rtde, "rtde"),
            (self.script_port, self._serve_script, "script"),
        ):
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                srv.bind((self.host, port))
            except OSError as exc:
                for s in self._servers:
                    s.close()
                srv.close()
                raise OSError(f"simulator {name} port {self.host}:{port} is not free: {exc}") from None
            srv.listen(8)
            srv.settimeout(0.2)
            self._servers.append(srv)
            self._spawn(self._accept_loop, srv, handler, name, name=f"sim-{name}-accept")
        self._spawn(self._physics_loop, name="sim-physics")
        self.started.set()
        log.info(
            "controller simulator on %s: dashboard %d, rtde %d, script %d",
            self.host, self.dashboard_port, self.rtde_port, self.script_port,
        )

    def stop(self) -> None:
        """Close every server and connection, join the threads, withdraw the CPU latency request."""
        self._stop.set()
        if self._latency is not None:
            self._latency.close()
        for s in self._servers:
            try:
                s.close()
            except OSError:
                pass
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            self._close_conn(c)
        for t in self._threads:
            t.join(timeout=2.0)

    def _spawn(self, fn, *args, name: str) -> threading.Thread:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)
        return t

    def _event(self, text: str) -> None:
        self.events.append((self.now_s(), text))
        log.info("sim: %s", text)

    # ------------------------------------------------------------------ servers
    def _accept_loop(self, srv: socket.socket, handler, name: str) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = srv.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            if self.faults.refuse_connections:
                sock.close()  # the client sees the connection reset
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            self._spawn(handler, sock, addr, name=f"sim-{name}-conn")

    def _serve_script(self, sock: socket.socket, addr) -> None:
        """Receive one or more URScript programs; a top-level ``end`` ends each."""
        buf = b""
        with sock:
            while not self._stop.is_set():
                try:
                    data = sock.recv(65536)
                except OSError:
                    return
                if not data:
                    log.debug("script connection closed with %d bytes pending", len(buf))
                    return
                buf += data
                log.debug("script port: %d bytes (%d pending)", len(data), len(buf))
                while b"\nend" in buf:
                    # a program ends at a column-0 "end" line
                    m = re.search(rb"(?m)^end[ \t]*(\r?\n|$)", buf)
                    if not m:
                        break
                    program, buf = buf[: m.end()], buf[m.end():]
                    self._program_received(program.decode("utf-8", "replace"))

    def _program_received(self, text: str) -> None:
        m = re.search(r"(?m)^def\s+(\w+)\s*\(", text)
        name = m.group(1) if m else "program"
        off = _OFFSET_RE.search(text)
        with self._lock:
            self.scripts_received += 1
            if self.safety_mode != SAFETY_NORMAL or self.robot_mode != ROBOT_MODE_RUNNING:
                self._event(f"program {name} refused: safety mode {self.safety_mode}, robot mode {self.robot_mode}")
                return
            self.reg_offset = int(off.group(1)) if off else 0
            self.program_name = name
            self.runtime_state = PLAYING
            self._busy_cmd = 0
            self._set_o(0, 1)  # ready
            self._set_o(2, -1)  # no async operation
            self._last_kick_s = self.now_s()
            self.watchdog_min_hz = 0.0
            self._event(f"program {name} started ({len(text)} bytes, register offset {self.reg_offset})")

    def _serve_dashboard(self, sock: socket.socket, addr) -> None:
        f = sock.makefile("rwb", buffering=0)
        try:
            f.write(b"Connected: Universal Robots Dashboard Server\n")
            for raw in f:
                line = raw.decode("utf-8", "replace").strip()
                reply = self.dashboard_command(line)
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

    def dashboard_command(self, line: str) -> str:
        """Answer one dashboard line as a UR controller would."""
        cmd = line.strip()
        low = cmd.lower()
        if low.startswith("sim ") or low == "sim":
            return self.sim_command(cmd[3:].strip())
        with self._lock:
            if low == "polyscopeversion":
                v = self.settings.controller_version
                return f"URSoftware {v}.0 (simulated rtctl controller)"
            if low == "get serial number":
                return self.settings.serial_number
            if low == "is in remote control":
                return "true"
            if low == "stop":
                self._stop_program("dashboard stop")
                return "Stopped"
            if low == "play":
                return "Failed to execute: play"
            if low == "pause":
                if self.runtime_state == PLAYING:
                    self.runtime_state = PAUSED
                    self.arm.stop(self.arm.program_stop_decel_m_s2)
                return "Pausing program"
            if low == "unlock protective stop":
                if self.safety_mode != SAFETY_PROTECTIVE:
                    return "Protective stop releasing"
                held = self.now_s() - (self.protective_since_s or 0.0)
                if held < self.settings.unlock_delay_s:
                    return (
                        "Cannot unlock protective stop until 5s after occurrence. "
                        "Always inspect cause of protective stop before unlocking"
                    )
                self.safety_mode = SAFETY_NORMAL
                self.protective_since_s = None
                self.arm.release()
                self._event("protective stop released")
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "power on":
                self.robot_mode = ROBOT_MODE_IDLE
                return "Powering on"
            if low == "brake release":
                self.robot_mode = ROBOT_MODE_RUNNING
                return "Brake releasing"
            if low == "power off":
                self._stop_program("power off")
                self.robot_mode = ROBOT_MODE_POWER_OFF
                return "Powering off"
            if low == "robotmode":
                names = {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}
                return f"Robotmode: {names.get(self.robot_mode, str(self.robot_mode))}"
            if low in ("safetystatus", "safetymode"):
                names = {1: "NORMAL", 3: "PROTECTIVE_STOP", 7: "ROBOT_EMERGENCY_STOP"}
                head = "Safetystatus" if low == "safetystatus" else "Safetymode"
                return f"{head}: {names.get(self.safety_mode, str(self.safety_mode))}"
            if low == "programstate":
                state = {PLAYING: "PLAYING", PAUSED: "PAUSED"}.get(self.runtime_state, "STOPPED")
                return f"{state} {self.program_name}"
            if low == "running":
                return f"Program running: {'true' if self.runtime_state == PLAYING else 'false'}"
            if low == "is program saved":
                return "true"
            if low == "quit":
                return "Disconnected"
        return f"could not understand: '{cmd}'"

    # ------------------------------------------------------------------ sim commands
    def sim_command(self, text: str) -> str:
        """Test and fault-injection commands (dashboard ``sim ...``); replies ``ok ...`` or ``error: ...``.

        ``state`` (JSON), ``peaks`` / ``peaks reset``, ``io-log``, ``events``, ``stop-times``, ``servo-starts``,
        ``refuse on|off``, ``drop`` (close RTDE and script connections),
        ``freeze SECONDS``, ``latency MS [JITTER_MS]``, ``protective-stop [REASON]``,
        ``estop`` / ``estop release``, ``guide X Y Z`` (hand-guide in teach mode, m).
        """
        parts = text.split()
        if not parts:
            return "error: empty sim command"
        op, args = parts[0].lower(), parts[1:]
        try:
            with self._lock:
                if op == "state":
                    return json.dumps(self.snapshot())
                if op == "peaks":
                    if args[:1] == ["reset"]:
                        self.arm.peak_speed_m_s = 0.0
                        self.arm.peak_accel_m_s2 = 0.0
                    return json.dumps(
                        {"peak_speed_m_s": self.arm.peak_speed_m_s, "peak_accel_m_s2": self.arm.peak_accel_m_s2}
                    )
                if op == "stop-times":
                    return json.dumps(self.stop_seen_monotonic[-5000:])
                if op == "servo-starts":
                    return json.dumps(self.servo_start_monotonic[-5000:])
                if op == "io-log":
                    return json.dumps(self.digital_log)
                if op == "events":
                    return json.dumps(self.events[-200:])
                if op == "refuse":
                    self.faults.refuse_connections = args[:1] == ["on"]
                    return f"ok refuse {'on' if self.faults.refuse_connections else 'off'}"
                if op == "drop":
                    n = len(self._conns)
                    for c in list(self._conns):
                        self._close_conn(c)
                    self._stop_program("connections dropped (fault injection)")
                    return f"ok dropped {n}"
                if op == "freeze":
                    seconds = _finite(args[0], "freeze SECONDS")
                    self.faults.freeze_until_s = time.monotonic() + seconds
                    return f"ok frozen for {seconds} s"
                if op == "latency":
                    self.faults.latency_s = _finite(args[0], "latency MS") / 1000.0
                    self.faults.jitter_s = _finite(args[1], "JITTER_MS") / 1000.0 if len(args) > 1 else 0.0
                    return f"ok latency {self.faults.latency_s * 1e3} ms jitter {self.faults.jitter_s * 1e3} ms"
                if op == "protective-stop":
                    self._protective_stop(" ".join(args) or "triggered by fault injection")
                    return "ok protective stop"
                if op == "estop":
                    if args[:1] == ["release"]:
                        self.safety_mode = SAFETY_NORMAL
                        self.arm.release()
                        return "ok estop released"
                    self.arm.protective_stop("emergency stop")
                    self.safety_mode = SAFETY_ROBOT_ESTOP
                    self._stop_program("emergency stop")
                    return "ok estop"
                if op == "guide":
                    xyz = [_coordinate(a, "guide X Y Z") for a in args[:3]]
                    if len(xyz) != 3:
                        return "error: guide needs X Y Z in metres"
                    noise = self.settings.teach_noise_mm / 1000.0
                    xyz = [v + random.gauss(0.0, noise) for v in xyz]
                    if not self.arm.guide_to(xyz):
                        return "error: not in teach mode"
                    return "ok guiding"
        except (IndexError, ValueError) as exc:
            return f"error: {exc}"
        return f"error: unknown sim command '{op}'"

    def snapshot(self) -> dict:
        """Controller and arm state as plain data (for ``sim state`` and tests)."""
        a = self.arm
        return {
            "time_s": self.now_s(),
            "tcp_pose": a.pose.tolist(),
            "tcp_speed_m_s": float(np.linalg.norm(a.vel)),
            "q_rad": a.q.tolist(),
            "mode": a.mode.value,
            "runtime_state": self.runtime_state,
            "safety_mode": self.safety_mode,
            "robot_mode": self.robot_mode,
            "halt_reason": a.halt_reason,
            "digital_out": self.digital_out,
            "watchdog_min_hz": self.watchdog_min_hz,
            "servo_commands": self.servo_commands,
            "scripts_received": self.scripts_received,
            "ticks": self.ticks,
            "overrun_ticks": self.overrun_ticks,
        }

    # ------------------------------------------------------------------ controller logic
    def _set_o(self, i: int, v: int) -> None:
        self.out_int[self.reg_offset + i] = int(v)

    def _o(self, i: int) -> int:
        return self.out_int[self.reg_offset + i]

    def _stop_program(self, why: str) -> None:
        if self.runtime_state != STOPPED:
            self._event(f"program stopped: {why}")
        self.runtime_state = STOPPED
        self._busy_cmd = 0
        self._set_o(0, 0)
        self.watchdog_min_hz = 0.0
        if self.arm.mode not in (Mode.IDLE, Mode.HALTED, Mode.TEACH):
            self.arm.stop(self.arm.program_stop_decel_m_s2)
        if self.arm.mode is Mode.TEACH:
            self.arm.teach(False)

    def _protective_stop(self, reason: str) -> None:
        self.arm.protective_stop(reason)
        self.safety_mode = SAFETY_PROTECTIVE
        self.protective_since_s = self.now_s()
        self.runtime_state = PAUSED
        self._busy_cmd = 0
        self._set_o(0, 0)
        self.watchdog_min_hz = 0.0
        self._event(f"protective stop: {reason}")

    def _reg(self, name: str, default: float = 0.0) -> float:
        return float(self._in_regs.get(name, default))

    def _d(self, i: int) -> float:
        return self._reg(f"input_double_register_{self.reg_offset + i}")

    def _i(self, i: int) -> int:
        return int(self._in_regs.get(f"input_int_register_{self.reg_offset + i}", 0))

    def _apply_inputs(self, names: list[str], values: list) -> None:
        """One input data package: store registers, kick the watchdog, run the command."""
        io_mask = None
        for n, v in zip(names, values):
            self._in_regs[n] = v
            if n == "standard_digital_output_mask":
                io_mask = int(v)
        if io_mask is not None:
            self._set_digital(io_mask, int(self._in_regs.get("standard_digital_output", 0)))
        cmd_reg = f"input_int_register_{self.reg_offset}"
        if cmd_reg not in names:
            return
        self._last_kick_s = self.now_s()
        if self.runtime_state != PLAYING:
            return
        cmd = int(self._in_regs[cmd_reg])
        if cmd == 0:
            if self._o(0) == 2:
                self._set_o(0, 1)
            return
        if cmd in REALTIME_CMDS:
            self._realtime_command(cmd)
            return
        if self._busy_cmd or self._o(0) != 1:
            return  # the client writes a command once per handshake; repeats while busy are ignored
        self._busy_cmd = cmd
        self._set_o(0, 0)
        self._start_command(cmd)

    def _set_digital(self, mask: int, levels: int) -> None:
        for bit in range(8):
            if mask & (1 << bit):
                level = bool(levels & (1 << bit))
                if bool(self.digital_out & (1 << bit)) != level:
                    self.digital_log.append((self.now_s(), bit, level))
                self.digital_out = (self.digital_out | (1 << bit)) if level else (self.digital_out & ~(1 << bit))

    def _realtime_command(self, cmd: int) -> None:
        if cmd == CMD_SERVOL:
            pose = [self._d(k) for k in range(6)]
            if not all(math.isfinite(v) for v in pose):
                self._protective_stop("servoL with a non-finite pose")
                return
            starting = self.arm.mode is not Mode.SERVO
            self.arm.servo(pose, lookahead_s=self._d(9), gain=self._d(10))
            if starting and self.arm.mode is Mode.SERVO:
                self.servo_start_monotonic.append(time.monotonic())
            self.servo_commands += 1
        elif cmd == CMD_SPEEDL:
            xd = [self._d(k) for k in range(6)]
            self.arm.speed(xd, accel_m_s2=self._d(6))
        # other realtime commands (servoJ, speedJ, force mode, ...) are not modelled: ignored

    def _start_command(self, cmd: int) -> None:
        """Begin a handshake command; :meth:`_finish_commands` signals done (o0 = 2)."""
        a = self.arm
        if cmd == CMD_MOVEL:
            pose = [self._d(k) for k in range(6)]
            if not all(math.isfinite(v) for v in pose):
                self._protective_stop("moveL with a non-finite pose")
                return
            a.move_linear(pose, self._d(6), self._d(7))
            self._async_move = self._i(1) == 1
            if self._async_move:
                self._set_o(2, 0)
                self._done()
        elif cmd in (CMD_SERVO_STOP, CMD_SPEED_STOP):
            a.stop(self._d(0) or 10.0)
            self.stop_seen_monotonic.append(time.monotonic())
            self._done()
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            a.stop(self._d(0) or 10.0)
            self.stop_seen_monotonic.append(time.monotonic())
            if self._i(1) == 1:  # async: done at once
                self._done()
        elif cmd == CMD_TEACH:
            a.teach(True)
            self._event(f"teach mode on (arm {a.mode.name})")
            self._done()
        elif cmd == CMD_END_TEACH:
            a.teach(False)
            self._event(f"teach mode off (arm {a.mode.name})")
            self._done()
        elif cmd == CMD_PROTECTIVE_STOP:
            self._protective_stop("triggerProtectiveStop")
        elif cmd == CMD_SET_WATCHDOG:
            self.watchdog_min_hz = max(self._d(0), 0.0)
            self._last_kick_s = self.now_s()
            self._event(f"watchdog set: {self.watchdog_min_hz} Hz")
            self._done()
        elif cmd == CMD_STOP_SCRIPT:
            self._stop_program("stopScript")
        else:
            self._done()  # accepted and ignored (not modelled)

    def _done(self) -> None:
        self._busy_cmd = 0
        self._set_o(0, 2)

    def _finish_commands(self) -> None:
        """Called every tick: complete blocking commands whose motion ended."""
        busy = self._busy_cmd
        if busy == CMD_MOVEL and self.arm.move_done:
            self._done()
        elif busy in (CMD_STOPL, CMD_STOPJ) and self.arm.mode is not Mode.STOPPING:
            self._done()
        if self._async_move and self.arm.move_done:
            self._async_move = False
            self._set_o(2, -1)

    # ------------------------------------------------------------------ physics
    def _realtime(self, offset: int = 0) -> None:
        """Put the calling thread at SCHED_FIFO (configured priority - offset) when permitted.

        A real controller is hard real-time; without privileges the simulator
        still works, with the host's scheduling jitter.
        """
        prio = getattr(self.settings, "realtime_priority", 0) - offset
        if prio > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            except (OSError, AttributeError) as exc:
                log.debug("simulator thread at normal priority (%s)", exc)

    def _physics_loop(self) -> None:
        self._realtime()
        period = self.period_s
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            behind = int((time.monotonic() - next_t) // period)
            if behind > 0:  # integrate the missed ticks so simulated time keeps up
                self.overrun_ticks += behind
                if behind * period >= self.late_event_s:  # worth a line: a real controller never stalls
                    self._event(f"simulator physics ran {behind * period * 1000:.0f} ms late (descheduled)")
            with self._lock:
                if behind > 0:
                    # the simulator itself was descheduled (a real controller never is): the time it
                    # was not looking must not count against the client's watchdog, or a stall of
                    # this process would look like a dead client
                    self._last_kick_s += behind * period
                try:
                    for _ in range(1 + max(behind, 0)):
                        self._tick(period)
                except Exception as exc:  # a simulator bug must look like a controller fault, never silence
                    self._physics_fault(exc)
                packets = self._outputs()
            if behind > 0:
                next_t += behind * period
            self._queue_outputs(packets)

    def _physics_fault(self, exc: Exception) -> None:
        """A physics tick raised: protective-stop the arm and say why once (the stream goes on)."""
        if not self._physics_failed:
            self._physics_failed = True
            log.exception("simulator physics failed")
            self._event(f"simulator fault: {exc!r}")
        if self.safety_mode == SAFETY_NORMAL:
            self._protective_stop(f"simulator fault: {exc!r}")

    def _tick(self, dt: float) -> None:
        now = self.now_s()
        self.ticks += 1
        self.sim_time_s += dt
        reason = self.arm.step(dt, self.sim_time_s)
        if reason and self.safety_mode == SAFETY_NORMAL:
            self._protective_stop(reason)
        self._finish_commands()
        if (
            self.runtime_state == PLAYING
            and self.watchdog_min_hz > 0
            and now - self._last_kick_s > 1.0 / self.watchdog_min_hz
            # only when every client's input has been read: a reader thread of this process that
            # was descheduled with packages waiting is not a silent client (a real controller is RT)
            and all(c.caught_up for c in self._conns if c.inputs)
        ):
            self._stop_program(
                f"RTDE watchdog: no input for {now - self._last_kick_s:.3f} s (minimum {self.watchdog_min_hz} Hz)"
            )

    # ------------------------------------------------------------------ RTDE
    def _serve_rtde(self, sock: socket.socket, addr) -> None:
        self._realtime(offset=-5)  # above the physics: a command (a stop) is applied before the next tick
        conn = _Conn(sock, addr)
        with self._lock:
            self._conns.append(conn)
        self._spawn(self._writer, conn, name="sim-rtde-writer")
        try:
            while conn.alive and not self._stop.is_set():
                conn.caught_up = not _pending(sock)  # nothing unread: any silence is the client's
                head = _recv_exact(sock, 3)
                conn.caught_up = False
                if head is None:
                    break
                size, ptype = rp.HEADER.unpack(head)
                payload = _recv_exact(sock, size - 3) if size > 3 else b""
                if payload is None:
                    break
                reply = self._handle_rtde(conn, ptype, payload)
                if reply is not None:
                    self._send_now(conn, reply)
        except OSError:
            pass
        finally:
            self._close_conn(conn)

    def _handle_rtde(self, conn: _Conn, ptype: int, payload: bytes) -> bytes | None:
        if ptype == rp.REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            return rp.pack(ptype, struct.pack(">B", 1 if version in (1, 2) else 0))
        if ptype == rp.GET_URCONTROL_VERSION:
            parts = [int(p) for p in self.settings.controller_version.split(".")[:3]] + [0, 0, 0]
            return rp.pack(ptype, struct.pack(">IIII", parts[0], parts[1], parts[2], 1))
        if ptype == rp.CONTROL_PACKAGE_SETUP_OUTPUTS:
            (freq,) = struct.unpack(">d", payload[:8])
            names = [n for n in payload[8:].decode().split(",") if n]
            types = [rp.variable_type(n, output=True) or "NOT_FOUND" for n in names]
            rid = conn.next_output_id
            conn.next_output_id += 1
            if "NOT_FOUND" not in types:
                conn.outputs = (names, types, rp.recipe_struct(types))
                conn.output_recipe_id = rid
            else:
                log.warning("output recipe asks for unknown variables: %s",
                            [n for n, t in zip(names, types) if t == "NOT_FOUND"])
            log.debug("output recipe %d at %.0f Hz: %s", rid, freq, names)
            return rp.pack(ptype, struct.pack(">B", rid) + ",".join(types).encode())
        if ptype == rp.CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in payload.decode().split(",") if n]
            with self._lock:
                types = []
                for n in names:
                    t = rp.variable_type(n, output=False)
                    owner = self._input_owner.get(n)
                    if t is None:
                        types.append("NOT_FOUND")
                    elif owner is not None and owner is not conn and owner.alive:
                        types.append("IN_USE")
                    else:
                        types.append(t)
                rid = conn.next_input_id
                conn.next_input_id += 1
                if all(t not in ("NOT_FOUND", "IN_USE") for t in types):
                    conn.inputs[rid] = (names, types, rp.recipe_struct(types))
                    for n in names:
                        self._input_owner[n] = conn
            log.debug("input recipe %d: %s", rid, list(zip(names, types)))
            return rp.pack(ptype, struct.pack(">B", rid) + ",".join(types).encode())
        if ptype == rp.CONTROL_PACKAGE_START:
            conn.started = True
            return rp.pack(ptype, struct.pack(">B", 1))
        if ptype == rp.CONTROL_PACKAGE_PAUSE:
            conn.started = False
            return rp.pack(ptype, struct.pack(">B", 1))
        if ptype == rp.DATA_PACKAGE:
            rid = payload[0]
            recipe = conn.inputs.get(rid)
            if recipe is None:
                return None
            names, types, st = recipe
            try:
                values = rp.unflatten(st.unpack(payload[1:]), types)
            except struct.error:
                log.warning("malformed input package for recipe %d (%d bytes, expected %d: %s)",
                            rid, len(payload) - 1, st.size, list(zip(names, types)))
                return None
            with self._lock:
                self._apply_inputs(names, values)
            return None
        if ptype == rp.TEXT_MESSAGE:
            return None
        log.warning("unknown RTDE package type %d", ptype)
        return None

    def _output_value(self, name: str):
        a = self.arm
        if name == "timestamp":
            return self.now_s()
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return a.pose.tolist()
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return list(a.vel) + list(a.angvel)
        if name in ("actual_q", "target_q"):
            return a.q.tolist()
        if name in ("actual_qd", "target_qd"):
            return a.qd.tolist()
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode":
            return self.safety_mode
        if name == "safety_status":
            return self.safety_mode
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_status_bits":
            power = self.robot_mode in (ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING)
            return (1 if power else 0) | (2 if self.runtime_state == PLAYING else 0)
        if name == "safety_status_bits":
            bits = 0
            if self.safety_mode == SAFETY_NORMAL:
                bits |= 1
            if self.safety_mode == SAFETY_PROTECTIVE:
                bits |= 1 << 2
            if self.safety_mode == SAFETY_ROBOT_ESTOP:
                bits |= (1 << 6) | (1 << 7)
            return bits
        if name == "actual_digital_output_bits":
            return self.digital_out
        if name == "joint_mode":
            return [253] * 6  # JOINT_RUNNING_MODE
        if name == "speed_scaling" or name == "target_speed_fraction":
            return 1.0
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_int_register_") or name.startswith("input_double_register_"):
            return self._in_regs.get(name, 0)
        t = rp.variable_type(name, output=True)
        if t and t.startswith("VECTOR6"):
            return [0] * 6 if "INT" in t else [0.0] * 6
        if t and t.startswith("VECTOR3"):
            return [0.0] * 3
        if t == "DOUBLE":
            return 48.0 if "voltage" in name else 0.0
        return 0

    def _outputs(self) -> list[tuple[_Conn, bytes]]:
        """Build one output package per started connection (under the lock)."""
        out = []
        cache: dict[str, object] = {}
        for c in self._conns:
            if not (c.started and c.outputs and c.alive):
                continue
            names, types, st = c.outputs
            vals = []
            for n in names:
                if n not in cache:
                    cache[n] = self._output_value(n)
                vals.append(cache[n])
            data = st.pack(*rp.flatten(vals, types))
            out.append((c, rp.pack(rp.DATA_PACKAGE, bytes([c.output_recipe_id]) + data)))
        return out

    def _queue_outputs(self, packets: list[tuple[_Conn, bytes]]) -> None:
        now = time.monotonic()
        if now < self.faults.freeze_until_s:
            return
        for c, pkt in packets:
            release = now + self.faults.latency_s + (random.uniform(0, self.faults.jitter_s) if self.faults.jitter_s else 0)
            release = max(release, c.last_release_s)  # keep order under jitter
            c.last_release_s = release
            try:
                c.sendq.put_nowait((release, pkt))
            except queue.Full:  # a client that stopped reading: drop the oldest state, keep the newest
                try:
                    c.sendq.get_nowait()
                    c.sendq.put_nowait((release, pkt))
                except (queue.Empty, queue.Full):
                    pass

    def _send_now(self, conn: _Conn, pkt: bytes) -> None:
        try:
            conn.sendq.put((0.0, pkt), timeout=1.0)
        except queue.Full:
            self._close_conn(conn)

    def _writer(self, conn: _Conn) -> None:
        self._realtime(offset=5)
        while conn.alive and not self._stop.is_set():
            try:
                release, pkt = conn.sendq.get(timeout=0.2)
            except queue.Empty:
                continue
            delay = release - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # injected latency: hold the package until its release time
            try:
                conn.sock.sendall(pkt)
            except OSError:
                self._close_conn(conn)
                return

    def _close_conn(self, conn: _Conn) -> None:
        with self._lock:
            if not conn.alive:
                return
            conn.alive = False
            if conn in self._conns:
                self._conns.remove(conn)
            for n, owner in list(self._input_owner.items()):
                if owner is conn:
                    del self._input_owner[n]
        try:
            conn.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            conn.sock.close()
        except OSError:
            pass


def _pending(sock: socket.socket) -> bool:
    """True when the socket has unread bytes (non-blocking peek)."""
    try:
        return bool(sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT))
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return False


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(n - len(buf))
        except OSError:
            return None
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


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
