"""The arm connection process: owns ur-rtde's interfaces to one controller (``python -m rtctl.arm_child``).

Started by :class:`rtctl.arm_process.ArmProcess`.  It connects an :class:`rtctl.arm.ArmAdapter` and then
runs three threads:

- the state copier: every ``arm_shm.COPY_PERIOD_S`` it looks at ur-rtde's latest package and, when it is
  new or the link flags changed, copies the whole state into the shared block;
- the command thread: sleeps on the doorbell pipe; on each ring it sends what the control loop put
  in the command slots, a servoStop first (a stop is never overtaken by the servoL before it);
- the request thread (this process's main thread): blocking calls over a socket (script upload,
  moveL, teach mode, protective-stop recovery, disconnect), one at a time.

ur-rtde's control interface is not thread-safe, so the command and request threads share a lock.
Once ur-rtde reports the link down, nothing is sent on these interfaces again and the state says
disconnected for good: ur-rtde 1.6.5 reconnects by itself in its receive thread and then runs two
receive threads on one socket (see safety/NOTES.md), so a reset starts a fresh process instead.
The process always ends with ``os._exit``: ur-rtde's destructors abort on a dead link.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from multiprocessing.connection import Connection

from rtctl import arm_shm as shm
from rtctl.arm import RUNTIME_PLAYING, ArmAdapter, ArmError
from rtctl.rt_threads import all_cpus

log = logging.getLogger("rtctl.arm_child")

MSG_BYTES = 4  # doorbell messages: b"D..." slots changed, b"O" + output + level + pad: a digital output


def _check_parent(parent_pid: int) -> None:
    """Exit at once when the service that started this process is already gone.

    Later, the service's end closes its ends of the doorbell pipe and the request socket, and both
    threads waiting on them exit this process (no PR_SET_PDEATHSIG: the kernel ties that to the
    thread that started the child, and a reset starts it from a recovery thread that ends soon)."""
    if os.getppid() != parent_pid:
        os._exit(0)


def _realtime(priority: int, cpu: int) -> None:
    """The calling thread at SCHED_FIFO ``priority`` on ``cpu`` (-1: any CPU).

    ur-rtde's commands busy-wait (no sleep) for the control script's "ready" flag, up to one controller
    cycle for a servoL and 4 s when it never comes.  A SCHED_FIFO thread spinning on the CPU where a
    simulated controller runs below it starves that controller, which then never sets the flag (seen:
    the simulator's physics 4000 ms late).  So the command thread runs where the loop runs (it spun
    there when the loop thread called ur-rtde itself), one priority below it: the loop always wins."""
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as exc:
            log.debug("arm connection thread not pinned to CPU %d: %s", cpu, exc)
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            log.debug("arm connection thread left at normal priority: %s", exc)


class ConnectionProcess:
    def __init__(self, arm: ArmAdapter, block: shm.SharedBlock, door_fd: int, rt_priority: int, cpu: int):
        self.arm = arm
        self.block = block
        self.door_fd = door_fd
        # below the loop's (see _realtime); the copier above the command thread, whose busy wait in
        # ur-rtde would otherwise hold the state back for as long as the controller is late
        self.copier_priority = max(0, rt_priority - 1)
        self.command_priority = max(0, rt_priority - 2)
        self.cpu = cpu
        self.lock = threading.Lock()  # ur-rtde's control interface: one caller at a time
        self.link_lost = False

    # ------------------------------------------------------------------ state copier
    def copy_state_once(self) -> None:
        """Write ur-rtde's latest state into the block (connected=0 for good once the link was lost)."""
        st = self.arm.read_state()
        vals = shm.state_values(st)
        if not st.connected:
            self.link_lost = True
            self.block.words[shm.LINK_LOST] = 1
        if self.link_lost:
            vals[shm.CONNECTED] = 0.0
        self.block.write_state(vals)

    def copier(self) -> None:
        _realtime(self.copier_priority, self.cpu)
        r, c = self.arm._receive, self.arm._control
        last_ts = None
        while True:
            time.sleep(shm.COPY_PERIOD_S)
            self.block.words[shm.TICKS] += 1
            polled_s = time.monotonic()
            self.block.values[shm.COPIER_POLL_AT] = polled_s
            if self.link_lost:
                continue  # ur-rtde is reconnecting in its own threads: its state is not read any more
            try:
                ts = r.getTimestamp()
                up = r.isConnected() and c.isConnected()
                if ts != last_ts:
                    self.block.values[shm.NEW_PACKAGE_AT] = polled_s
                if ts != last_ts or not up:
                    last_ts = ts
                    self.copy_state_once()
            except (RuntimeError, ArmError) as exc:
                log.error("arm state not readable: %s", exc)
                self.link_lost = True
                self.block.words[shm.LINK_LOST] = 1
                last = self.block.read_state()
                if last is not None:
                    vals = last[1]
                    vals[shm.CONNECTED] = 0.0
                    self.block.write_state(vals)

    # ------------------------------------------------------------------ command thread
    def commands(self) -> None:
        _realtime(self.command_priority, self.cpu)
        w = self.block.words
        seen = {shm.STOP_SEQ: int(w[shm.STOP_SEQ]), shm.SERVO_SEQ: int(w[shm.SERVO_SEQ]),
                shm.KICK_SEQ: int(w[shm.KICK_SEQ]), shm.WATCHDOG_SEQ: int(w[shm.WATCHDOG_SEQ])}
        pending = b""
        while True:
            data = os.read(self.door_fd, 4096)
            if not data:  # the service closed its end (it ended): nothing more will come
                os._exit(0)
            pending += data
            outputs = []
            while len(pending) >= MSG_BYTES:
                msg, pending = pending[:MSG_BYTES], pending[MSG_BYTES:]
                if msg[:1] == b"O":
                    outputs.append((msg[1], bool(msg[2])))
            self._send_pending(seen, outputs)

    def _send_pending(self, seen: dict, outputs: list) -> None:
        w = self.block.words
        with self.lock:
            try:
                if self.link_lost:
                    raise ArmError("disconnected", "the RTDE link was lost: nothing is sent on it again")
                stop = int(w[shm.STOP_SEQ])
                if stop != seen[shm.STOP_SEQ]:
                    seen[shm.STOP_SEQ] = stop
                    # a servoL written before the stop is dropped: the stop wins
                    seen[shm.SERVO_SEQ] = int(w[shm.SERVO_SEQ])
                    self.arm.servo_stop(float(self.block.values[shm.STOP_DECEL_AT]))
                wd = int(w[shm.WATCHDOG_SEQ])
                if wd != seen[shm.WATCHDOG_SEQ]:
                    seen[shm.WATCHDOG_SEQ] = wd
                    self.arm.arm_watchdog()
                servo = self.block.read_servo()
                kick = int(w[shm.KICK_SEQ])
                if servo is not None and servo[0] != seen[shm.SERVO_SEQ]:
                    seen[shm.SERVO_SEQ] = servo[0]
                    seen[shm.KICK_SEQ] = kick  # a servoL kicks the watchdog too
                    self.arm.servo_l(servo[1])
                    w[shm.LAST_SERVO_SENT] = servo[0]
                elif kick != seen[shm.KICK_SEQ]:
                    seen[shm.KICK_SEQ] = kick
                    self.arm.kick_watchdog()
                for output, level in outputs:
                    self.arm.set_digital_out(output, level)
            except ArmError as exc:
                w[shm.COMMAND_ERRORS] += 1
                log.error("arm command not sent: %s", exc)

    # ------------------------------------------------------------------ requests
    def handle(self, name: str, args: list):
        arm = self.arm
        if self.link_lost and name != "disconnect":
            raise ArmError("disconnected", "the RTDE link was lost: this connection is not used again")
        with self.lock:
            if name == "restart_script":
                return arm.restart_script(*args)
            if name == "program_running":
                running = bool(arm._ctl().isProgramRunning())
                return running and int(arm._receive.getRuntimeState()) == RUNTIME_PLAYING
            if name == "stop_l":
                return arm.stop_l(*args)
            if name == "move_l":
                return arm.move_l(*args)
            if name == "teach_mode":
                return arm.teach_mode(*args)
            if name == "trigger_protective_stop":
                return arm.trigger_protective_stop()
            if name == "recover_protective_stop":
                return arm.recover_protective_stop(*args)
            if name == "disconnect":
                arm.disconnect()
                return None
        raise ArmError("command_failed", f"unknown arm request {name!r}")

    def serve(self, conn: Connection) -> None:
        while True:
            try:
                name, args = conn.recv()
            except (EOFError, OSError):
                os._exit(0)  # the service ended
            try:
                reply = ("ok", self.handle(name, args))
            except ArmError as exc:
                reply = ("error", exc.code, str(exc))
            except Exception as exc:  # an unexpected failure is the caller's error, never this process's end
                reply = ("error", "command_failed", f"{name} failed: {exc}")
            conn.send(reply)
            if name == "disconnect":
                os._exit(0)


def main(argv: list[str]) -> None:
    from rtctl.config import ArmSettings, ServoSettings

    spec = json.loads(argv[1])
    _check_parent(spec["parent_pid"])
    logging.basicConfig(level=spec.get("log_level", logging.WARNING), format="arm-connection: %(message)s")
    try:  # never the caller's pinning to the loop's CPU nor its real-time priority
        os.sched_setaffinity(0, all_cpus())
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        log.warning("arm connection process keeps its parent's CPU pinning / priority: %s", exc)
    block = shm.SharedBlock(spec["shm_fd"])
    conn = Connection(spec["rpc_fd"])
    arm = ArmAdapter(ArmSettings(**spec["arm"]), ServoSettings(**spec["servo"]), spec["period_s"],
                     rt_priority=spec["rt_priority"])
    try:
        arm.connect()
    except ArmError as exc:
        conn.send(("error", exc.code, str(exc)))
        os._exit(3)
    except Exception as exc:
        conn.send(("error", "connect_failed", f"connecting to {arm.settings.host} failed: {exc}"))
        os._exit(3)
    proc = ConnectionProcess(arm, block, spec["door_fd"], spec["rt_priority"], spec["loop_cpu"])
    proc.copy_state_once()
    threading.Thread(target=proc.copier, name="arm-state", daemon=True).start()
    threading.Thread(target=proc.commands, name="arm-commands", daemon=True).start()
    conn.send(("ok", {"pid": os.getpid()}))
    proc.serve(conn)


if __name__ == "__main__":
    try:
        main(sys.argv)
    except BaseException:  # noqa: B036 - report, then end without ur-rtde's destructors
        import traceback

        traceback.print_exc()
    os._exit(1)
