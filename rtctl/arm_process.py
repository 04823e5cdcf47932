"""The arm adapter with ur-rtde in a process of its own (what `rtctl run` uses).

:class:`ArmProcess` has the interface of :class:`rtctl.arm.ArmAdapter`; the adapter itself runs in a
child process (:mod:`rtctl.arm_child`) that owns the RTDE connection.  Why: after a dropped
connection ur-rtde 1.6.5 reconnects in its own receive thread and then runs two receive threads on
one socket; one closes it under the other and the process segfaults, whatever the caller does (see
safety/NOTES.md).  In a child that crash ends only the child: the service keeps its bus, audit and
stop path, stops with the cause, and a safety officer's reset starts a new child.

The 500 Hz exchange never waits for the child: the loop reads the state the child copies into
shared memory, and writes servoL / kick / servoStop into command slots and rings a doorbell pipe
(one 4-byte write, no reply).  Calls that block anyway (script upload, moveL, teach mode,
protective-stop recovery) go over a socket and wait for the child's answer.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection

from rtctl import arm_shm as shm
from rtctl.arm import ArmError, ArmState, _check_pose

log = logging.getLogger(__name__)

_DOORBELL = b"D\0\0\0"
START_TIMEOUT_S = 40.0  # interpreter start + ur-rtde connect (its script start alone may take 5 s)


def describe_exit(returncode: int | None) -> str:
    """'ended with SIGSEGV' / 'exited with status 3' / 'running'."""
    if returncode is None:
        return "running"
    if returncode < 0:
        try:
            return f"ended with {signal.Signals(-returncode).name}"
        except ValueError:
            return f"ended with signal {-returncode}"
    return f"exited with status {returncode}"


class ArmProcess:
    """ur-rtde in a child process, the loop's side of it (same methods as :class:`rtctl.arm.ArmAdapter`).

    Parameters as :class:`rtctl.arm.ArmAdapter`; ``rt_priority`` is the loop's SCHED_FIFO priority
    (ur-rtde's receive threads in the child get it, the child's command and state threads one less)
    and ``loop_cpu`` the loop's CPU (-1: any), where the child's command and state threads run.
    """

    @classmethod
    def from_config(cls, config) -> "ArmProcess":
        """The connection process for a root config (``[arm]``, ``[servo]``, the loop's rate, priority
        and CPU)."""
        lp = config.loop
        return cls(config.arm, config.servo, 1.0 / lp.rate_hz, rt_priority=lp.realtime_priority,
                   loop_cpu=lp.cpu_affinity)

    def __init__(self, arm, servo, period_s: float, rt_priority: int = 0, loop_cpu: int = -1):
        self.loop_cpu = int(loop_cpu)
        self.settings = arm
        self.servo_settings = servo
        self.period_s = float(period_s)
        self.rt_priority = int(rt_priority)
        self.rtde_thread_ids: set[int] = set()  # ur-rtde's threads are in the child, none here
        self._proc: subprocess.Popen | None = None
        self._block: shm.SharedBlock | None = None
        self._door_w: int | None = None
        self._conn: Connection | None = None
        self._rpc_lock = threading.Lock()
        self._death_logged = False
        self._last_values = None  # the last state read (a read that finds none repeats it)
        self._last_block = None
        self.last_exit = ""  # how the previous connection process ended ("" when none ended yet)
        self.children_started = 0

    # ------------------------------------------------------------------ the child
    def _start_child(self) -> None:
        block = shm.SharedBlock()
        door_r, door_w = os.pipe()
        os.set_blocking(door_w, False)  # a stalled child never blocks the loop: the slots hold the commands
        mine, theirs = socket.socketpair()
        spec = {
            "parent_pid": os.getpid(), "shm_fd": block.fd, "door_fd": door_r, "rpc_fd": theirs.fileno(),
            "arm": self.settings.model_dump(), "servo": self.servo_settings.model_dump(),
            "period_s": self.period_s, "rt_priority": self.rt_priority, "loop_cpu": self.loop_cpu,
            "log_level": logging.getLogger("rtctl").getEffectiveLevel(),
        }
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "rtctl.arm_child", json.dumps(spec)],
                pass_fds=(block.fd, door_r, theirs.fileno()), stdin=subprocess.DEVNULL, close_fds=True,
            )
        finally:
            os.close(door_r)
            theirs.close()
        conn = Connection(mine.detach())
        self.children_started += 1
        self._proc, self._block, self._door_w, self._conn = proc, block, door_w, conn
        self._death_logged = False
        host = self.settings.host
        if not conn.poll(START_TIMEOUT_S):
            self._end_child(kill=True)
            raise ArmError("connect_failed", f"the arm connection process for {host} did not answer within "
                           f"{START_TIMEOUT_S:g} s")
        try:
            reply = conn.recv()
        except (EOFError, OSError):
            rc = proc.wait(5)
            self._end_child(kill=True)
            raise ArmError("connect_failed", f"the arm connection process for {host} {describe_exit(rc)} "
                           "while connecting") from None
        if reply[0] != "ok":
            self._end_child(kill=True)
            raise ArmError(reply[1], reply[2])
        log.info("arm connection process %d connected to %s", proc.pid, host)

    def _end_child(self, kill: bool) -> None:
        """End the child (SIGKILL when ``kill``: ur-rtde's destructors are never run) and free the block."""
        proc = self._proc
        self._death_logged = True  # ended here on purpose: not reported as a death
        if proc is not None:
            if kill and proc.poll() is None:
                proc.kill()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
            if proc.returncode not in (0, -signal.SIGKILL):
                self.last_exit = describe_exit(proc.returncode)
        for closer in (self._conn.close if self._conn else None,
                       (lambda: os.close(self._door_w)) if self._door_w is not None else None,
                       self._block.close if self._block else None):
            if closer is not None:
                try:
                    closer()
                except OSError:
                    pass
        self._proc = self._conn = self._door_w = self._block = None

    def child_alive(self) -> bool:
        """The connection process runs (a ``waitpid`` without waiting)."""
        proc = self._proc
        if proc is None:
            return False
        if proc.poll() is None:
            return True
        if not self._death_logged:
            self._death_logged = True
            self.last_exit = describe_exit(proc.returncode)
            log.error("the arm connection process %d %s: the RTDE connection to %s is gone",
                      proc.pid, self.last_exit, self.settings.host)
        return False

    @property
    def child_pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def _rpc(self, name: str, *args, timeout_s: float = 10.0):
        with self._rpc_lock:
            conn = self._conn
            if conn is None or not self.child_alive():
                raise ArmError("disconnected", self._gone())
            try:
                conn.send((name, list(args)))
                if not conn.poll(timeout_s):
                    raise ArmError("command_failed", f"{name} got no answer from the arm connection process "
                                   f"within {timeout_s:g} s")
                reply = conn.recv()
            except (EOFError, OSError):
                self.child_alive()
                raise ArmError("disconnected", self._gone()) from None
        if reply[0] == "ok":
            return reply[1]
        raise ArmError(reply[1], reply[2])

    def _gone(self) -> str:
        host = self.settings.host
        if self._proc is None:
            return "arm adapter is not connected"
        return (f"the connection process for the arm controller {host} {describe_exit(self._proc.poll())}: "
                "the RTDE connection is lost")

    def _ring(self, msg: bytes = _DOORBELL) -> None:
        try:
            os.write(self._door_w, msg)
        except BlockingIOError:  # the child is behind by 16 k rings: the slots still hold the latest
            pass
        except (OSError, TypeError):
            raise ArmError("disconnected", self._gone()) from None

    def _commandable(self) -> shm.SharedBlock:
        """The block, when the link is up (else ArmError: no command is written)."""
        b = self._block
        if b is None or not self.child_alive():
            raise ArmError("disconnected", self._gone())
        if b.words[shm.LINK_LOST]:
            raise ArmError("disconnected", f"the RTDE link to {self.settings.host} is down: no command sent")
        return b

    # ------------------------------------------------------------------ connection
    def connect(self) -> None:
        """Start the connection process and connect (raises ArmError as ArmAdapter.connect)."""
        if self._proc is not None:
            self._end_child(kill=True)
        self._start_child()

    @property
    def connected(self) -> bool:
        return self._proc is not None and self.child_alive()

    def link_alive(self) -> bool:
        """The child runs and its interfaces never lost their link (a lost link is never reused)."""
        b = self._block
        if b is None or not self.child_alive() or b.words[shm.LINK_LOST]:
            return False
        got = b.read_state()
        return got is not None and bool(got[1][shm.CONNECTED])

    def disconnect(self) -> None:
        """Close the interfaces in the child (a dead link's are abandoned there) and end it."""
        if self._proc is None:
            return
        if self.child_alive() and not self._block.words[shm.LINK_LOST]:
            try:
                self._rpc("disconnect", timeout_s=10.0)
            except ArmError as exc:
                log.warning("arm connection process did not disconnect cleanly: %s", exc)
        self._end_child(kill=True)

    def reconnect(self) -> None:
        """A new connection process with fresh interfaces (the old one is killed), watchdog armed."""
        self._end_child(kill=True)
        self._start_child()
        self.arm_watchdog()

    # ------------------------------------------------------------------ state
    def read_state(self) -> ArmState:
        """The latest state the child copied (no round trip); ArmError when the child has ended."""
        b = self._block
        if b is None:
            raise ArmError("disconnected", "arm adapter is not connected")
        if not self.child_alive():
            raise ArmError("disconnected", self._gone())
        got = b.read_state()
        if got is None:
            if self._last_values is None or self._last_block is not b:
                raise ArmError("disconnected", "no arm state from the connection process yet")
            v = self._last_values  # the copier lapped this read (never seen): the previous state, a cycle old
        else:
            v = self._last_values = got[1]
            self._last_block = b
        runtime = int(v[21])
        return ArmState(
            time_s=float(v[0]), tcp_pose=v[1:7], tcp_speed=v[7:13], q=v[13:19], robot_mode=int(v[19]),
            safety_mode=int(v[20]), runtime_state=runtime, connected=bool(v[shm.CONNECTED]),
            program_running=runtime == 2, protective_stopped=bool(v[23]), emergency_stopped=bool(v[24]),
            digital_out=int(v[25]),
        )

    def stale_cause(self) -> str:
        """Which side held a late state back, from the copier's clock readings (for a stop's sentence).

        The copier polls ur-rtde every 0.5 ms: a last poll long ago means the connection process was
        not scheduled (this host's load); recent polls that found no new package mean the stream into
        it is late (the controller, the network or ur-rtde's receive thread)."""
        b = self._block
        if b is None:
            return ""
        now = time.monotonic()
        polled_ms = (now - float(b.values[shm.COPIER_POLL_AT])) * 1000.0
        package_ms = (now - float(b.values[shm.NEW_PACKAGE_AT])) * 1000.0
        if polled_ms > 10.0 * shm.COPY_PERIOD_S * 1000.0:
            return (f"the arm connection process last ran {polled_ms:.0f} ms ago "
                    "(descheduled on this host)")
        return (f"the arm connection process polls (last {polled_ms:.1f} ms ago) but its last new "
                f"controller package came {package_ms:.0f} ms ago (controller, network or ur-rtde's "
                "receive thread)")

    # ------------------------------------------------------------------ streaming commands (one way)
    def servo_l(self, pose) -> bool:
        p = _check_pose(pose)
        self._commandable().write_servo(p)
        self._ring()
        return True

    def servo_stop(self, decel_m_s2: float) -> bool:
        b = self._commandable()
        b.values[shm.STOP_DECEL_AT] = float(decel_m_s2)
        b.words[shm.STOP_SEQ] += 1
        self._ring()
        return True

    def kick_watchdog(self) -> None:
        self._commandable().words[shm.KICK_SEQ] += 1
        self._ring()

    def arm_watchdog(self) -> None:
        self._commandable().words[shm.WATCHDOG_SEQ] += 1
        self._ring()

    def set_digital_out(self, output: int, level: bool) -> bool:
        if not 0 <= int(output) <= 7:
            raise ArmError("command_failed", f"standard digital output must be 0..7, got {output}")
        self._commandable()
        self._ring(b"O" + bytes([int(output), 1 if level else 0]) + b"\0")
        return True

    # ------------------------------------------------------------------ blocking calls
    def restart_script(self, timeout_s: float = 5.0) -> None:
        self._rpc("restart_script", timeout_s, timeout_s=timeout_s + 10.0)

    def restore(self) -> str:
        """Make the arm commandable after a stop whose cause is gone; returns what was done.

        A connection that lost its link is never reused: a new connection process connects fresh
        interfaces (ur-rtde uploads the control script) and the watchdog is armed.  Otherwise a
        control script the controller stopped is uploaded again.  Raises ArmError as ArmAdapter.restore.
        """
        if not self.link_alive():
            ended = self._proc is not None and not self.child_alive()
            why = (f"the previous one {self.last_exit}" if ended
                   else "the previous one lost its link and was ended")
            self.reconnect()
            return f"reconnected to {self.settings.host} with a new connection process ({why})"
        if not self._rpc("program_running"):
            self.restart_script()
            return "uploaded the control script again"
        return ""

    def stop_l(self, decel_m_s2: float) -> None:
        self._rpc("stop_l", float(decel_m_s2), timeout_s=30.0)

    def move_l(self, pose, speed_m_s: float, accel_m_s2: float, asynchronous: bool = False) -> bool:
        p = _check_pose(pose)
        return bool(self._rpc("move_l", p, float(speed_m_s), float(accel_m_s2), bool(asynchronous),
                              timeout_s=300.0))

    def teach_mode(self, enabled: bool) -> bool:
        return bool(self._rpc("teach_mode", bool(enabled)))

    def trigger_protective_stop(self) -> None:
        self._rpc("trigger_protective_stop")

    def recover_protective_stop(self, timeout_s: float = 15.0) -> None:
        self._rpc("recover_protective_stop", float(timeout_s), timeout_s=timeout_s + 15.0)
