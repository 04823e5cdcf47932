"""ControllerSimulator: a UR e-series controller on loopback for the real ur-rtde client.

This module holds the controller's program state and its physics thread.  Servers (127.0.0.1 by
default; ports from [simulator]):

- dashboard (29999), :mod:`.dashboard`: line protocol with a greeting; the
  replies ur-rtde 1.6.5 relies on are exact (checked by running ur-rtde 1.6.5 against it),
  and lines starting with ``sim`` are the simulator's own test and
  fault-injection commands (:meth:`ControllerSimulator.sim_command`).
- RTDE (30004), :mod:`.rtde_server`: protocol version 2, recipes parsed
  generically, outputs streamed at ``output_rate_hz`` to every started connection.
- script (30003), here: receives the uploaded ``def rtde_control(): ... end``
  program; a program starts only while the arm is not protective-stopped.

One physics thread ticks the :class:`~.arm_model.ArmModel` at the output rate
(``next += period``; missed ticks are integrated, not dropped, so simulated
time keeps up with wall time) and queues one output package per started
connection; each connection has its own writer thread so a slow or frozen
client never stalls the physics, and so injected latency/jitter applies per
connection.
"""

from __future__ import annotations

import logging
import math
import os
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..cpu_latency import CpuLatencyRequest
from .arm_model import ArmModel, Mode
from .dashboard import Dashboard
from .rtde_protocol import PAUSED, PLAYING, ROBOT_MODE_RUNNING, SAFETY_NORMAL, SAFETY_PROTECTIVE, STOPPED
from .rtde_server import RtdeServer

log = logging.getLogger(__name__)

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
        self.lock = threading.RLock()  # guards arm + controller state between servers and physics
        self.closing = threading.Event()  # set by stop(): every server and connection thread ends
        self._latency: CpuLatencyRequest | None = None  # the wake-up latency request for its CPU
        self._threads: list[threading.Thread] = []
        self._servers: list[socket.socket] = []
        self.in_regs: dict[str, float | int] = {}  # the last value of every RTDE input variable
        self.dashboard = Dashboard(self)
        self.rtde = RtdeServer(self)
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
            (self.dashboard_port, self.dashboard.serve, "dashboard"),
            (self.rtde_port, self.rtde.serve, "rtde"),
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
            self.spawn(self._accept_loop, srv, handler, name, name=f"sim-{name}-accept")
        self.spawn(self._physics_loop, name="sim-physics")
        self.started.set()
        log.info(
            "controller simulator on %s: dashboard %d, rtde %d, script %d",
            self.host, self.dashboard_port, self.rtde_port, self.script_port,
        )

    def stop(self) -> None:
        """Close every server and connection, join the threads, withdraw the CPU latency request."""
        self.closing.set()
        if self._latency is not None:
            self._latency.close()
        for s in self._servers:
            try:
                s.close()
            except OSError:
                pass
        self.rtde.close_all()
        for t in self._threads:
            t.join(timeout=2.0)

    def spawn(self, fn, *args, name: str) -> threading.Thread:
        """Start a daemon thread that stop() joins."""
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)
        return t

    def record_event(self, text: str) -> None:
        """Append to the event log (``sim events``) and log it."""
        self.events.append((self.now_s(), text))
        log.info("sim: %s", text)

    # ------------------------------------------------------------------ servers
    def _accept_loop(self, srv: socket.socket, handler, name: str) -> None:
        while not self.closing.is_set():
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
            self.spawn(handler, sock, addr, name=f"sim-{name}-conn")

    def _serve_script(self, sock: socket.socket, addr) -> None:
        """Receive one or more URScript programs; a top-level ``end`` ends each."""
        buf = b""
        with sock:
            while not self.closing.is_set():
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
        with self.lock:
            self.scripts_received += 1
            if self.safety_mode != SAFETY_NORMAL or self.robot_mode != ROBOT_MODE_RUNNING:
                self.record_event(
                    f"program {name} refused: safety mode {self.safety_mode}, robot mode {self.robot_mode}"
                )
                return
            self.reg_offset = int(off.group(1)) if off else 0
            self.program_name = name
            self.runtime_state = PLAYING
            self._busy_cmd = 0
            self._set_o(0, 1)  # ready
            self._set_o(2, -1)  # no async operation
            self._last_kick_s = self.now_s()
            self.watchdog_min_hz = 0.0
            self.record_event(
                f"program {name} started ({len(text)} bytes, register offset {self.reg_offset})"
            )

    def dashboard_command(self, line: str) -> str:
        """Answer one dashboard line as a UR controller would (:meth:`.dashboard.Dashboard.reply`)."""
        return self.dashboard.reply(line)

    def sim_command(self, text: str) -> str:
        """A test or fault-injection command (dashboard ``sim ...``); replies ``ok ...`` or ``error: ...``.

        The commands are listed at :meth:`.dashboard.Dashboard.sim_reply`.
        """
        return self.dashboard.sim_reply(text)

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

    def stop_program(self, why: str) -> None:
        """End the running program (the arm decelerates, teach mode ends); caller holds the lock."""
        if self.runtime_state != STOPPED:
            self.record_event(f"program stopped: {why}")
        self.runtime_state = STOPPED
        self._busy_cmd = 0
        self._set_o(0, 0)
        self.watchdog_min_hz = 0.0
        if self.arm.mode not in (Mode.IDLE, Mode.HALTED, Mode.TEACH):
            self.arm.stop(self.arm.program_stop_decel_m_s2)
        if self.arm.mode is Mode.TEACH:
            self.arm.teach(False)

    def protective_stop(self, reason: str) -> None:
        """Protective-stop the arm and pause the program until unlocked; caller holds the lock."""
        self.arm.protective_stop(reason)
        self.safety_mode = SAFETY_PROTECTIVE
        self.protective_since_s = self.now_s()
        self.runtime_state = PAUSED
        self._busy_cmd = 0
        self._set_o(0, 0)
        self.watchdog_min_hz = 0.0
        self.record_event(f"protective stop: {reason}")

    def _reg(self, name: str, default: float = 0.0) -> float:
        return float(self.in_regs.get(name, default))

    def _d(self, i: int) -> float:
        return self._reg(f"input_double_register_{self.reg_offset + i}")

    def _i(self, i: int) -> int:
        return int(self.in_regs.get(f"input_int_register_{self.reg_offset + i}", 0))

    def apply_inputs(self, names: list[str], values: list) -> None:
        """One input data package: store registers, kick the watchdog, run the command."""
        io_mask = None
        for n, v in zip(names, values, strict=False):
            self.in_regs[n] = v
            if n == "standard_digital_output_mask":
                io_mask = int(v)
        if io_mask is not None:
            self._set_digital(io_mask, int(self.in_regs.get("standard_digital_output", 0)))
        cmd_reg = f"input_int_register_{self.reg_offset}"
        if cmd_reg not in names:
            return
        self._last_kick_s = self.now_s()
        if self.runtime_state != PLAYING:
            return
        cmd = int(self.in_regs[cmd_reg])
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
                mask = 1 << bit
                self.digital_out = (self.digital_out | mask) if level else (self.digital_out & ~mask)

    def _realtime_command(self, cmd: int) -> None:
        if cmd == CMD_SERVOL:
            pose = [self._d(k) for k in range(6)]
            if not all(math.isfinite(v) for v in pose):
                self.protective_stop("servoL with a non-finite pose")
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
                self.protective_stop("moveL with a non-finite pose")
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
            self.record_event(f"teach mode on (arm {a.mode.name})")
            self._done()
        elif cmd == CMD_END_TEACH:
            a.teach(False)
            self.record_event(f"teach mode off (arm {a.mode.name})")
            self._done()
        elif cmd == CMD_PROTECTIVE_STOP:
            self.protective_stop("triggerProtectiveStop")
        elif cmd == CMD_SET_WATCHDOG:
            self.watchdog_min_hz = max(self._d(0), 0.0)
            self._last_kick_s = self.now_s()
            self.record_event(f"watchdog set: {self.watchdog_min_hz} Hz")
            self._done()
        elif cmd == CMD_STOP_SCRIPT:
            self.stop_program("stopScript")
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
    def realtime(self, offset: int = 0) -> None:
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
        self.realtime()
        period = self.period_s
        next_t = time.monotonic()
        while not self.closing.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            behind = int((time.monotonic() - next_t) // period)
            if behind > 0:  # integrate the missed ticks so simulated time keeps up
                self.overrun_ticks += behind
                if behind * period >= self.late_event_s:  # worth a line: a real controller never stalls
                    self.record_event(
                        f"simulator physics ran {behind * period * 1000:.0f} ms late (descheduled)"
                    )
            with self.lock:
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
                packets = self.rtde.outputs()
            if behind > 0:
                next_t += behind * period
            self.rtde.queue_outputs(packets)

    def _physics_fault(self, exc: Exception) -> None:
        """A physics tick raised: protective-stop the arm and say why once (the stream goes on)."""
        if not self._physics_failed:
            self._physics_failed = True
            log.exception("simulator physics failed")
            self.record_event(f"simulator fault: {exc!r}")
        if self.safety_mode == SAFETY_NORMAL:
            self.protective_stop(f"simulator fault: {exc!r}")

    def _tick(self, dt: float) -> None:
        now = self.now_s()
        self.ticks += 1
        self.sim_time_s += dt
        reason = self.arm.step(dt, self.sim_time_s)
        if reason and self.safety_mode == SAFETY_NORMAL:
            self.protective_stop(reason)
        self._finish_commands()
        if (
            self.runtime_state == PLAYING
            and self.watchdog_min_hz > 0
            and now - self._last_kick_s > 1.0 / self.watchdog_min_hz
            # only when every client's input has been read: a reader thread of this process that
            # was descheduled with packages waiting is not a silent client (a real controller is RT)
            and self.rtde.inputs_caught_up()
        ):
            self.stop_program(
                f"RTDE watchdog: no input for {now - self._last_kick_s:.3f} s "
                f"(minimum {self.watchdog_min_hz} Hz)"
            )
