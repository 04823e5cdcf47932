"""The arm adapter: the only module that imports ur-rtde.

Everything above it sees :class:`ArmAdapter`: ``connect()``, ``read_state()``
and the few commands the control loop needs (servoL, servoStop/stopL, moveL,
digital outputs, teach mode, watchdog, protective-stop recovery).  Errors are
:class:`ArmError` with a stable ``code`` and a sentence that says what is
wrong.  Poses are UR poses: [x, y, z] in metres and a rotation vector in rad,
base frame.
"""

from __future__ import annotations

import logging
import math
import socket
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .rt_threads import all_cpus, promote_threads, spawn_mask, thread_ids
from .tcp_nodelay import set_nodelay_to

log = logging.getLogger(__name__)

# UR constants (RTDE guide / ur-rtde)
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
RUNTIME_PLAYING = 2


# ur-rtde 1.6.5 calls std::terminate from an interface's destructor (and from disconnect) once the
# controller has gone away under it ("terminate called ... read: End of file", checked against a killed
# `rtctl sim`): interfaces whose link died are kept here, never disconnected nor destroyed, for the
# life of the process (see :func:`abandoned_interfaces`)
_ABANDONED: list = []


def abandoned_interfaces() -> int:
    """How many dead ur-rtde interfaces this process keeps (a process holding any must end with
    ``os._exit``: running their destructors at interpreter exit aborts it)."""
    return len(_ABANDONED)


class ArmError(RuntimeError):
    """A failure talking to the arm.

    Codes: ``unreachable``, ``connect_failed``, ``script_not_running``,
    ``protective_stop``, ``emergency_stop``, ``disconnected``, ``command_failed``,
    ``recovery_failed``, ``bad_pose``.
    """

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class ArmState:
    """One reading of the arm (what the loop sees each cycle).

    tcp_pose : (6,) m, rad (rotation vector); tcp_speed : (6,) m/s, rad/s;
    q : (6,) rad.
    """

    time_s: float
    tcp_pose: np.ndarray
    tcp_speed: np.ndarray
    q: np.ndarray
    robot_mode: int
    safety_mode: int
    runtime_state: int
    connected: bool
    program_running: bool
    protective_stopped: bool
    emergency_stopped: bool
    digital_out: int

    @property
    def healthy(self) -> bool:
        """Connected, control script running, no protective or emergency stop."""
        stopped = self.protective_stopped or self.emergency_stopped
        return self.connected and self.program_running and not stopped


def _probe(host: str, port: int, timeout_s: float) -> None:
    """Fail fast with a clear message when nothing listens (ur-rtde's own timeouts are long)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ArmError(
            "unreachable",
            f"arm controller {host}:{port} is unreachable ({exc.strerror or exc}); "
            "is the robot on, or `rtctl sim` running?",
        ) from None


def _check_pose(pose) -> list[float]:
    p = [float(v) for v in pose]
    if len(p) != 6 or not all(math.isfinite(v) for v in p):
        raise ArmError("bad_pose", f"pose must be 6 finite numbers (m, rad), got {pose!r}")
    return p


class Arm(Protocol):
    """What the control loop needs of an arm: :class:`ArmAdapter` (ur-rtde in this process),
    :class:`rtctl.arm_process.ArmProcess` (ur-rtde in a child process) and
    :class:`rtctl.fake_arm.FakeArm` (tests) implement it.  Poses are (6,) m, rad (rotation vector).
    Every call may raise :class:`ArmError`."""

    def read_state(self) -> ArmState: ...

    def servo_l(self, pose) -> bool: ...

    def servo_stop(self, decel_m_s2: float) -> bool: ...

    def kick_watchdog(self) -> None: ...

    def arm_watchdog(self) -> None: ...

    def set_digital_out(self, output: int, level: bool) -> bool: ...

    def recover_protective_stop(self, timeout_s: float = 15.0) -> None: ...

    def stale_cause(self) -> str: ...


class ServiceArm(Arm, Protocol):
    """What the service needs besides: the connection's life cycle and its recovery after a reset."""

    rtde_thread_ids: set[int]  # ur-rtde's threads in this process (kept off the loop's CPU pinning)

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def link_alive(self) -> bool: ...

    def restore(self) -> str: ...


class ArmAdapter:
    """ur-rtde control + receive + IO interfaces for one UR controller.

    Parameters
    ----------
    arm : rtctl.config.ArmSettings
    servo : rtctl.config.ServoSettings
    period_s : float
        control period; servoL's ``t`` argument.
    rt_priority : int
        SCHED_FIFO priority for ur-rtde's receive threads (needs privileges; 0 leaves ur-rtde's default).
    """

    @classmethod
    def from_config(cls, config) -> "ArmAdapter":
        """The adapter for a root config (``[arm]``, ``[servo]``, the loop's rate and priority)."""
        lp = config.loop
        return cls(config.arm, config.servo, 1.0 / lp.rate_hz, rt_priority=lp.realtime_priority)

    def __init__(self, arm, servo, period_s: float, rt_priority: int = 0):
        self.rt_priority = int(rt_priority)  # for ur-rtde's own receive threads (0: ur-rtde's default)
        self.settings = arm
        self.servo_settings = servo
        self.period_s = float(period_s)
        self._control = None
        self._receive = None
        self._io = None
        self.rtde_thread_ids: set[int] = set()  # ur-rtde's threads of the last connect (kernel ids)
        self._link_lost = False  # these interfaces lost their link once (never close them: see _ABANDONED)

    # ------------------------------------------------------------------ connection
    def connect(self) -> None:
        """Open the receive, control and IO interfaces (the control loop arms the watchdog).

        Raises
        ------
        ArmError
            ``unreachable`` when nothing listens, ``protective_stop`` /
            ``emergency_stop`` when the arm is stopped (the control script cannot
            start), ``script_not_running`` when it did not start, ``connect_failed``.
        """
        host = self.settings.host
        threads_before = thread_ids()
        _probe(host, self.settings.rtde_port, self.settings.connect_timeout_s)
        _probe(host, self.settings.dashboard_port, self.settings.connect_timeout_s)
        # ur-rtde's receive threads poll every 0.1 ms: started from a caller pinned to the loop's CPU (the
        # service, a reconnect from the loop thread) they would inherit that pinning and compete with the
        # loop there (checked: stale state and a watchdog stop at start); they get every CPU instead
        with spawn_mask(all_cpus()):
            self._open_interfaces(host)
        self.rtde_thread_ids = thread_ids() - threads_before
        # ur-rtde 1.6.5 accepts an rt_priority argument but leaves its receive threads at SCHED_OTHER
        # (checked with ps here): a SCHED_FIFO loop would wait on state updated by normal-priority
        # threads, which starve for whole seconds on a loaded machine (stale state)
        if self.rt_priority > 0:
            promote_threads(self.rtde_thread_ids, self.rt_priority, "ur-rtde")
        # a stop written mid-cycle must not wait for the controller's next package to ACK the last servoL
        n = set_nodelay_to(host, self.settings.rtde_port)
        log.debug("TCP_NODELAY set on %d RTDE socket(s) to %s", n, host)
        log.info("connected to %s", host)

    def _open_interfaces(self, host: str) -> None:
        """Receive, control and IO interfaces, in that order; raises ArmError as :meth:`connect` says."""
        import rtde_control
        import rtde_io
        import rtde_receive

        freq = self.settings.rtde_frequency_hz
        try:
            self._receive = rtde_receive.RTDEReceiveInterface(
                host, freq, [], False, self.settings.upper_range_registers, self.rt_priority
            )
        except RuntimeError as exc:
            raise ArmError("connect_failed", f"RTDE receive interface to {host} failed: {exc}") from None
        if self._receive.isEmergencyStopped():
            self._receive.disconnect()
            raise ArmError("emergency_stop", f"arm at {host} is emergency-stopped: release the e-stop first")
        if self._receive.isProtectiveStopped():
            self._receive.disconnect()
            raise ArmError(
                "protective_stop",
                f"arm at {host} is protective-stopped: inspect the cause, then recover (unlock + reupload)",
            )
        flags = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
        if self.settings.upper_range_registers:
            flags |= rtde_control.RTDEControlInterface.FLAG_UPPER_RANGE_REGISTERS
        try:
            self._control = rtde_control.RTDEControlInterface(host, freq, flags, 50002, self.rt_priority)
        except RuntimeError as exc:
            self._receive.disconnect()
            msg = str(exc)
            # ur-rtde 1.6.5 says "Failed to start control script, before timeout of 5 seconds" when the
            # controller does not run the uploaded script (e.g. powered off): that is script_not_running
            low = msg.lower()
            not_running = any(w in low for w in ("not running", "program", "control script"))
            code = "script_not_running" if not_running else "connect_failed"
            raise ArmError(code, f"RTDE control interface to {host} failed: {msg}") from None
        if not self._control.isProgramRunning():
            self.disconnect()
            raise ArmError("script_not_running", f"the RTDE control script is not running on {host}")
        try:
            self._io = rtde_io.RTDEIOInterface(host, False, self.settings.upper_range_registers)
        except RuntimeError as exc:
            self.disconnect()
            raise ArmError("connect_failed", f"RTDE IO interface to {host} failed: {exc}") from None

    def arm_watchdog(self) -> None:
        """Arm the RTDE watchdog: from now on, no input for 1/f s stops the control script (and the arm).

        The control loop calls this from its own thread when it starts kicking,
        not at connect: a gap between connect and the first cycle would trip it.
        """
        self._ctl().setWatchdog(self.settings.watchdog_min_frequency_hz)
        log.info("RTDE watchdog armed at %.1f Hz", self.settings.watchdog_min_frequency_hz)

    @property
    def connected(self) -> bool:
        return self._control is not None and self._receive is not None

    def link_alive(self) -> bool:
        """Both RTDE interfaces exist and ur-rtde sees their connections up (no round trip)."""
        r, c = self._receive, self._control
        try:
            alive = r is not None and c is not None and bool(r.isConnected()) and bool(c.isConnected())
        except RuntimeError:
            alive = False
        if not alive and r is not None:
            self._link_lost = True
        return alive

    def disconnect(self) -> None:
        """Close every interface (ur-rtde sleeps about 0.5 s per interface).

        Interfaces whose link is down, or was down once (reconnected since), are abandoned instead
        (see ``_ABANDONED``): closing them aborts the process in ur-rtde 1.6.5.
        """
        if self.connected and (self._link_lost or not self.link_alive()):
            _ABANDONED.extend(i for i in (self._io, self._control, self._receive) if i is not None)
            self._io = self._control = self._receive = None
            self._link_lost = False
            log.warning("RTDE link was down: its ur-rtde interfaces are abandoned, not closed")
            return
        for name in ("_io", "_control", "_receive"):
            iface = getattr(self, name)
            if iface is not None:
                try:
                    if name == "_control":
                        iface.stopScript()
                    iface.disconnect()
                except RuntimeError:
                    pass
                setattr(self, name, None)

    # ------------------------------------------------------------------ state
    def stale_cause(self) -> str:
        """Which side held a late state back, for a stop's sentence: nothing to add here (ur-rtde's
        receive thread runs in this process; :class:`rtctl.arm_process.ArmProcess` can tell more)."""
        return ""

    def read_state(self) -> ArmState:
        """Read the latest state the controller streamed (no round trip)."""
        r, c = self._receive, self._control  # locals: a recovery thread may replace them meanwhile
        if r is None:
            raise ArmError("disconnected", "arm adapter is not connected")
        connected = bool(r.isConnected())
        runtime = int(r.getRuntimeState())
        return ArmState(
            time_s=float(r.getTimestamp()),
            tcp_pose=np.asarray(r.getActualTCPPose(), dtype=float),
            tcp_speed=np.asarray(r.getActualTCPSpeed(), dtype=float),
            q=np.asarray(r.getActualQ(), dtype=float),
            robot_mode=int(r.getRobotMode()),
            safety_mode=int(r.getSafetyMode()),
            runtime_state=runtime,
            connected=connected and c is not None and bool(c.isConnected()),
            program_running=runtime == RUNTIME_PLAYING,
            protective_stopped=bool(r.isProtectiveStopped()),
            emergency_stopped=bool(r.isEmergencyStopped()),
            digital_out=int(r.getActualDigitalOutputBits()),
        )

    # ------------------------------------------------------------------ commands
    def _ctl(self):
        c = self._control
        if c is None:
            raise ArmError("disconnected", "arm adapter is not connected")
        # a command on a dead link blocks in ur-rtde's automatic reconnect (4 s seen against a killed
        # simulator) and can end in std::terminate: checked first (two flag reads, no round trip)
        r = self._receive
        if not c.isConnected() or (r is not None and not r.isConnected()):
            self._link_lost = True
            raise ArmError("disconnected", f"the RTDE link to {self.settings.host} is down: no command sent")
        return c

    # ------------------------------------------------------------------ recovery
    def reconnect(self) -> None:
        """Reconnect after the controller went away and came back, on the same interfaces.

        ur-rtde 1.6.5's control interface keeps reconnecting by itself after a lost link and holds
        the controller's input registers meanwhile, so new interfaces would be refused ("input
        registers are already in use"), and closing the old ones aborts the process: each interface
        is reconnected instead (``reconnect()``), after a fast probe of the ports.

        Raises ArmError as :meth:`connect` (``unreachable`` while the controller is still away).
        """
        host = self.settings.host
        if self._receive is None or self._control is None:
            self.connect()
            self.arm_watchdog()
            return
        _probe(host, self.settings.rtde_port, self.settings.connect_timeout_s)
        _probe(host, self.settings.dashboard_port, self.settings.connect_timeout_s)
        # the threads ur-rtde starts here must not inherit a caller's pinning to the loop's CPU (see connect)
        with spawn_mask(all_cpus()):
            for name in ("_receive", "_control", "_io"):
                iface = getattr(self, name)
                try:
                    if iface is not None and not (hasattr(iface, "isConnected") and iface.isConnected()):
                        iface.reconnect()
                except RuntimeError as exc:
                    raise ArmError("connect_failed", f"reconnecting to {host} failed: {exc}") from None
        if not self.link_alive():
            raise ArmError("connect_failed", f"reconnecting to {host} failed: the RTDE link stays down")
        log.info("reconnected to %s", host)

    def restart_script(self, timeout_s: float = 5.0) -> None:
        """Upload the control script again after the controller stopped it (RTDE watchdog, a stop
        on the teach pendant) and re-arm the watchdog; raises ``ArmError("recovery_failed")``."""
        c, r = self._ctl(), self._receive
        t_sent = float(r.getTimestamp())
        try:
            ok = bool(c.reuploadScript())
        except RuntimeError as exc:
            raise ArmError("recovery_failed", f"reuploading the control script failed: {exc}") from None
        deadline = time.monotonic() + timeout_s
        # running = a package newer than the upload says so (isProgramRunning can be a stale True)
        while ok and not (
            float(r.getTimestamp()) > t_sent
            and int(r.getRuntimeState()) == RUNTIME_PLAYING
            and c.isProgramRunning()
        ):
            if time.monotonic() > deadline:
                ok = False
                break
            time.sleep(0.01)  # the controller reports the script running a few packages later
        if not ok:
            raise ArmError(
                "recovery_failed",
                f"the control script did not start on {self.settings.host} within {timeout_s:g} s: "
                "check that the controller is in remote control and powered on, then reset again",
            )
        self.arm_watchdog()

    def restore(self) -> str:
        """Make the arm commandable again after a stop whose cause is gone; returns what was done
        ("" when nothing was needed).  Protective and emergency stops are not touched here.

        Raises
        ------
        ArmError
            ``unreachable`` / ``connect_failed`` / ``script_not_running`` / ``recovery_failed`` with
            a sentence that says what the user must do.
        """
        done = []
        if not self.link_alive():
            self.reconnect()
            done.append(f"reconnected to {self.settings.host}")
        # after a reconnect the interfaces' flags can be stale: the script is uploaded in any case
        if done or not self._ctl().isProgramRunning() or self._receive.getRuntimeState() != RUNTIME_PLAYING:
            self.restart_script()
            done.append("uploaded the control script again")
        return " and ".join(done)

    def servo_l(self, pose) -> bool:
        """Stream one servoL target (t = control period, configured lookahead and gain)."""
        p = _check_pose(pose)
        s = self.servo_settings
        try:
            # speed and acceleration arguments are unused by servoL on e-series
            return bool(self._ctl().servoL(p, 0.0, 0.0, self.period_s, s.lookahead_s, s.gain))
        except RuntimeError as exc:
            raise ArmError("command_failed", f"servoL failed: {exc}") from None

    def servo_stop(self, decel_m_s2: float) -> bool:
        """End servoing and decelerate the TCP at ``decel_m_s2``."""
        try:
            return bool(self._ctl().servoStop(float(decel_m_s2)))
        except RuntimeError as exc:
            raise ArmError("command_failed", f"servoStop failed: {exc}") from None

    def stop_l(self, decel_m_s2: float) -> None:
        """stopL: decelerate the TCP at ``decel_m_s2`` (blocks until at rest)."""
        try:
            self._ctl().stopL(float(decel_m_s2), False)
        except RuntimeError as exc:
            raise ArmError("command_failed", f"stopL failed: {exc}") from None

    def move_l(self, pose, speed_m_s: float, accel_m_s2: float, asynchronous: bool = False) -> bool:
        """moveL (blocking unless ``asynchronous``); never from the streaming thread while servoing."""
        p = _check_pose(pose)
        try:
            return bool(self._ctl().moveL(p, float(speed_m_s), float(accel_m_s2), bool(asynchronous)))
        except RuntimeError as exc:
            raise ArmError("command_failed", f"moveL failed: {exc}") from None

    def kick_watchdog(self) -> None:
        """Tell the controller this process is alive (needed on cycles without servoL)."""
        try:
            self._ctl().kickWatchdog()
        except RuntimeError as exc:
            raise ArmError("command_failed", f"kickWatchdog failed: {exc}") from None

    def set_digital_out(self, output: int, level: bool) -> bool:
        """Set standard digital output ``output`` (0..7), e.g. the seed deposit actuator."""
        if not 0 <= int(output) <= 7:
            raise ArmError("command_failed", f"standard digital output must be 0..7, got {output}")
        io = self._io
        if io is None or not self.link_alive():
            raise ArmError("disconnected", "arm adapter is not connected")
        return bool(io.setStandardDigitalOut(int(output), bool(level)))

    def teach_mode(self, enabled: bool) -> bool:
        """Enter (True) or leave (False) teach / freedrive mode."""
        c = self._ctl()
        return bool(c.teachMode() if enabled else c.endTeachMode())

    def trigger_protective_stop(self) -> None:
        """Ask the controller for a protective stop (ur-rtde returns False even on success)."""
        self._ctl().triggerProtectiveStop()

    def recover_protective_stop(self, timeout_s: float = 15.0) -> None:
        """Unlock a protective stop (a controller refuses for 5 s after it) and reupload the script.

        Only on explicit request (a safety officer's reset): never automatic.
        Raises ``ArmError("recovery_failed")`` when unlock or restart fail.
        """
        import dashboard_client  # part of ur-rtde

        host = self.settings.host
        db = dashboard_client.DashboardClient(host, self.settings.dashboard_port, False)
        try:
            db.connect(int(self.settings.connect_timeout_s * 1000))
        except RuntimeError as exc:
            raise ArmError("recovery_failed", f"dashboard of {host} unreachable: {exc}") from None
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                try:
                    db.unlockProtectiveStop()
                    reply = "unlock accepted"
                except RuntimeError as exc:  # refused during the controller's 5 s hold-off
                    reply = str(exc)
                if self._receive is not None and not self._receive.isProtectiveStopped():
                    break
                if time.monotonic() > deadline:
                    raise ArmError(
                        "recovery_failed",
                        f"protective stop on {host} not released within {timeout_s} s ({reply})",
                    )
                # the controller refuses unlock for 5 s after the stop; poll until it accepts
                time.sleep(0.25)
            db.closeSafetyPopup()
        finally:
            db.disconnect()
        try:
            ok = self._ctl().reuploadScript()
        except RuntimeError as exc:
            raise ArmError("recovery_failed", f"reuploading the control script failed: {exc}") from None
        # reuploadScript returns once the script is sent; the controller reports it running a moment later
        restart_deadline = time.monotonic() + 5.0
        while ok and not self._ctl().isProgramRunning():
            if time.monotonic() > restart_deadline:
                ok = False
                break
            time.sleep(0.01)
        if not ok:
            raise ArmError("recovery_failed", "control script did not restart after unlock (5 s)")
        self.arm_watchdog()
