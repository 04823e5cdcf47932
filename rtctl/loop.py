"""The fixed-rate control loop: read -> update -> write, once per period (default 500 Hz).

Single writer: only the loop thread talks to the arm.  Other threads hand it
work with :meth:`ControlLoop.post` (run at the top of the next cycle) and ask
for a stop with :meth:`ControlLoop.request_stop` (a flag, checked *first* in
every cycle, so a stop reaches the arm in the cycle it is seen: a servoStop
with the configured deceleration).

Each cycle:
1. stop flag -> servoStop(deceleration) and latch "halted" (until :meth:`clear_halt`);
2. read the arm state (a failed read halts) and measure the cycle (state age, lateness, gap);
3. run posted work, then the stop reactions (``reactions``: every stop condition, from
   ``safety/reactions.py``), then the other hooks; a stop asked for halts now;
4. while active: one Ruckig step + correction (breathing, bounded by its provider) -> limit check ->
   servoL (a trajectory error or a refused target halts); otherwise kick the RTDE watchdog;
5. pace to the next period (overruns counted and skipped, never bunched).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .arm import ArmError, ArmState
from .cpu_latency import CpuLatencyRequest
from .motion import CartesianTrajectory, validate_limits
from .pacer import Pacer
from .probe import NO_PROBE, CommandPathProbe
from .protocol.codes import StopCode, stop_message
from .scheduling import collect_young, loop_thread_scheduling, young_generations_only
from .step import StepResult, control_step

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class StopRecord:
    """Why and when the loop stopped the arm."""

    code: str
    reason: str
    time_s: float  # loop clock (monotonic s): the halt began (servoStop about to be sent)
    cycle: int
    tcp_pose: list[float] | None = None
    asked_s: float | None = None  # loop clock: the stop was asked for (detected, latched); None: unknown
    servo_stop_sent: bool = False  # False: link down or control script stopped (the controller halts)
    stop_call_us: float = 0.0  # the servoStop call's duration

    @property
    def asked_to_sent_ms(self) -> float | None:
        """From the stop's detection (or latching) to the halt, ms: the one-cycle budget."""
        return None if self.asked_s is None else (self.time_s - self.asked_s) * 1000.0


@dataclass
class CycleRecord:
    """What one cycle did (kept in a ring buffer for telemetry and benchmarks)."""

    cycle: int
    t_s: float
    compute_us: float  # work of the cycle excluding the servoL / stop call
    servo_call_us: float
    tracking_error_mm: float
    on_time: bool
    target: np.ndarray | None
    tcp_pose: np.ndarray | None


@dataclass
class LoopStats:
    cycles: int = 0
    overruns: int = 0
    skipped: int = 0
    max_consecutive_overruns: int = 0
    servo_commands: int = 0
    stops: list[StopRecord] = field(default_factory=list)


class ControlLoop:
    """The control loop around one :class:`~rtctl.arm.ArmAdapter`.

    Parameters
    ----------
    config : rtctl.config.Config
    arm : ArmAdapter (or anything with read_state/servo_l/servo_stop/kick_watchdog/set_digital_out)
    reactions : callable(loop, arm_state, now_s)
        evaluates every stop condition once per cycle and asks for a stop with :meth:`request_stop`:
        the safety supervisor's cycle (``rtctl.service``), or ``safety.reactions.ArmReactions`` for a
        loop without one.  The loop itself halts only for what concerns its own write.
    clock : monotonic clock (s); injectable for tests.
    record_cycles : int
        how many :class:`CycleRecord` to keep (0: none; benchmarks keep all).
    """

    def __init__(
        self,
        config,
        arm,
        *,
        reactions: Callable[["ControlLoop", ArmState, float], None],
        clock: Callable[[], float] = time.monotonic,
        record_cycles: int = 0,
        probe: CommandPathProbe = NO_PROBE,
    ):
        self.config = config
        self.arm = arm
        self.probe = probe  # timestamps of the stop and first servoL (benchmarks, tests)
        # the stop reactions, run every cycle before the other hooks: there is no loop without them
        self.reactions = reactions
        self.period_s = 1.0 / config.loop.rate_hz
        validate_limits(config.limits, self.period_s)
        self.clock = clock
        # a stop wakes the pacer at once instead of waiting out the rest of the period
        self._wake = threading.Event()
        self.pacer = Pacer(self.period_s, clock=clock, sleep=self._sleep_or_wake)
        self.trajectory = CartesianTrajectory(config.limits, self.period_s)
        self.stats = LoopStats()
        self.records: deque[CycleRecord] = deque(maxlen=record_cycles or 1)
        self._record = record_cycles > 0
        self._inbox: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._stop_request: tuple[str, str] | None = None
        self._stop_asked_s: float | None = None  # when the pending stop was asked for (loop clock)
        # a stop asked for while another is pending or done: the halt is sent again (stopping twice is safe)
        self._repeat_stop: tuple[str, str] | None = None
        self.repeated_stops = 0
        self._halted = False
        self.active = False  # streaming servoL (moving or holding)
        self.last_target: np.ndarray | None = None
        self.state: ArmState | None = None
        self._goal_pending = False  # move_to set a goal; its first servoL is not sent yet (the probe's)
        self.correction_provider: Callable[[float], np.ndarray | None] | None = None
        self.last_correction_m = np.zeros(3)
        self.hooks: list[Callable[["ControlLoop", ArmState, float], None]] = []
        self.on_stop: list[Callable[[StopRecord], None]] = []
        self.motion_finished: Callable[[], None] | None = None
        self._pulse_off: list[tuple[float, int]] = []
        self._running = False
        self._arm_io_suspended = False  # a recovery in another thread owns the control interface
        self._watchdog_armed = False
        self._program_was_running = True  # run() arms the watchdog for the script running at start
        self._thread: threading.Thread | None = None
        self._shutdown = threading.Event()
        self._waiters: list[tuple[Callable[["ControlLoop"], bool], threading.Event]] = []
        self._clock_offset: float | None = None
        self.state_age_s = 0.0  # how late the arm state is (controller timestamp against the loop clock)
        self.cycle_late_s = 0.0  # how late this cycle started against its deadline
        self.cycle_gap_s = 0.0  # time since the previous cycle started
        self._last_cycle_start_s: float | None = None  # loop clock, for the gap between cycles
        self._kick_withheld = False
        self.kicks_withheld = 0  # cycles on which a late stream held the watchdog kick back

    # ------------------------------------------------------------------ API for other threads
    def request_stop(self, code: str, reason: str) -> None:
        """Ask for a stop (any thread).  The loop wakes and its next cycle sends servoStop first.

        A stop asked for while another is pending or has halted the loop is not dropped: the next
        cycle sends the halt again (the first stop stays the recorded cause)."""
        if self._stop_request is None:
            self._stop_asked_s = self.clock()
            self._stop_request = (code, reason)
        else:
            self._repeat_stop = (code, reason)
        self._wake.set()

    def _sleep_or_wake(self, seconds: float) -> None:
        if self._wake.wait(seconds):
            self._wake.clear()

    def post(self, work: Callable[[], None]) -> None:
        """Run ``work`` in the loop thread at the top of the next cycle (thread-safe)."""
        self._inbox.put(work)

    # ------------------------------------------------------------------ API for the loop thread
    @property
    def halted(self) -> bool:
        return self._halted

    def clear_halt(self) -> None:
        """Allow motion again after a stop (the supervisor calls this on a safety officer's reset)."""
        self._halted = False
        self._stop_request = None
        self._repeat_stop = None

    def _uncorrected(self, tcp_pose) -> np.ndarray:
        """The trajectory-frame pose of the arm standing at ``tcp_pose``: without the breathing correction.

        The trajectory plans in the uncorrected frame and each cycle adds the (ramped) correction on
        top; an arm at rest stands at trajectory + correction, so a trajectory restarted from the arm's
        pose must leave the correction out, or the next target jumps by it.
        """
        pose = np.array(tcp_pose, dtype=float)
        pose[:3] -= self.last_correction_m
        return pose

    def move_to(self, goal_pose, max_speed_m_s: float | None = None) -> None:
        """Start (or retarget) a Ruckig motion to ``goal_pose`` (6,) m, rad.  Loop thread only.

        ``max_speed_m_s`` lowers the speed limit for this motion (needle insertion)."""
        if self._halted:
            raise ArmError("command_failed", "loop is halted after a stop: reset first")
        if not self.active:
            if self.state is None:
                raise ArmError("disconnected", "no arm state yet")
            self.trajectory.reset(self._uncorrected(self.state.tcp_pose))
            self.last_target = self.state.tcp_pose.copy()
            self.active = True
        self.trajectory.set_goal(goal_pose, max_speed_m_s)
        self._goal_pending = True

    def recover_protective_stop(self, timeout_s: float = 15.0) -> None:
        """Recover the arm from a protective stop while the loop thread keeps running (caller's thread).

        ur-rtde's control interface is not thread-safe: during the dashboard
        unlock and the script reupload the loop sends nothing to the arm (it
        is halted and the control script is not running, so there is nothing
        to command and no watchdog to kick), then it resumes.  The halt stays
        latched; the supervisor's reset clears it.
        """
        self.with_arm_io_suspended(lambda: self.arm.recover_protective_stop(timeout_s))

    def with_arm_io_suspended(self, work: Callable[[], object], timeout_s: float = 2.0) -> object:
        """Run ``work`` (a recovery: reconnect, script upload) in the caller's thread while the loop
        keeps cycling but sends nothing to the arm; returns its result.  Loop halted only.

        Afterwards the arm-state clock offset is measured anew (a reconnected controller restarts
        its timestamps)."""
        self.call(lambda: setattr(self, "_arm_io_suspended", True), timeout_s)
        try:
            return work()
        finally:

            def resume() -> None:
                self._arm_io_suspended = False
                self._clock_offset = None
                self._program_was_running = True  # the recovery armed the watchdog of the new script

            self.call(resume, timeout_s)

    def pulse_output(self, output: int, seconds: float) -> None:
        """Raise standard digital output ``output`` now and lower it after ``seconds`` (loop time)."""
        self.arm.set_digital_out(output, True)
        self._pulse_off.append((self.clock() + seconds, output))

    @property
    def pulses_pending(self) -> bool:
        """True while a digital-output pulse is waiting to be lowered."""
        return bool(self._pulse_off)

    @property
    def moving(self) -> bool:
        return self.active and self.trajectory.active

    # ------------------------------------------------------------------ the cycle
    def _halt(self, code: str, reason: str) -> float:
        """Stop the arm first, then record; returns the time spent in the stop call (us)."""
        t0 = self.clock()
        # asked for through the flag (a reaction, a bus thread) or detected by the loop itself just now
        asked_s = self._stop_asked_s if self._stop_request is not None else t0
        sent = False
        try:
            st = self.state
            if code == StopCode.ARM_DISCONNECTED or (st is not None and not st.connected):
                # no command on a dead link: ur-rtde would block this thread in its automatic reconnect;
                # the controller halts the arm by itself when the RTDE watchdog stops being kicked
                log.error("stop %s: the link to the arm is down; the controller's watchdog halts it", code)
            elif st is None or st.program_running:
                self._send_servo_stop()
                sent = True
            # else: the control script is not running, so the controller has already halted the arm
        except ArmError as exc:  # the arm may be gone: the watchdog / controller stop it then
            log.error("stop command failed (%s); relying on the controller watchdog", exc)
        dt_us = (self.clock() - t0) * 1e6
        self._halted = True
        self.active = False
        self.trajectory.reset(
            self._uncorrected(self.state.tcp_pose) if self.state is not None else self.trajectory.pose
        )
        pose = None if self.state is None else [float(v) for v in self.state.tcp_pose]
        rec = StopRecord(code, reason, t0, self.stats.cycles, pose, asked_s, sent, dt_us)
        self.stats.stops.append(rec)
        log.warning("STOP %s: %s", code, reason)
        for cb in self.on_stop:
            try:
                cb(rec)
            except Exception:  # a failing observer must never undo a stop
                log.exception("stop observer failed")
        # the observers' own echo of this stop (the supervisor's halt raising the flag again) needs no
        # second halt; a stop command from elsewhere is latched too and comes back through the supervisor
        self._repeat_stop = None
        return dt_us

    def _halt_again(self) -> float:
        """A stop during or after another: send the halt again (the first stop stays the cause)."""
        code, reason = self._repeat_stop or ("", "")
        self._repeat_stop = None
        t0 = self.clock()
        st = self.state
        self.repeated_stops += 1
        if (
            self._halted
            and not self._arm_io_suspended
            and st is not None
            and st.connected
            and st.program_running
        ):
            try:
                self._send_servo_stop()
            except ArmError as exc:
                log.error("repeated stop command failed (%s); relying on the controller watchdog", exc)
        log.warning("STOP %s again while stopped (%s): halt sent again", code, reason)
        return (self.clock() - t0) * 1e6

    def _send_servo_stop(self) -> None:
        self.probe.stop_issued(self.clock())
        self.arm.servo_stop(self.config.stop.deceleration_m_s2)
        self.probe.stop_returned(self.clock())

    def cycle(self) -> CycleRecord:
        """Run one cycle (without pacing): stop flag -> read -> drain -> reactions -> step -> write."""
        t0 = self.clock()
        call_us = self._halt_if_asked(repeat_any=True)  # 1. the stop flag, before anything can fail
        state, read_us = self._read()  # 2. read (a failed read halts)
        call_us += read_us
        now = self.clock()
        self._measure(t0, state, now)
        self._drain_inbox()  # 3. posted work, then every stop reaction, then the other hooks
        if state is not None:
            self._run_hooks(state, now)
        call_us += self._halt_if_asked(repeat_any=False)  # a stop asked for halts before the write
        self._lower_due_pulses(now)  # 4. write
        target, tracking_mm = None, float("nan")
        if self.active and not self._halted and state is not None:
            target, tracking_mm, write_us = self._step_and_send(state, now)
            call_us += write_us
        elif state is not None and state.connected and state.program_running and not self._arm_io_suspended:
            self._feed_watchdog(state, now)
        if state is not None and not self._arm_io_suspended:
            self._program_was_running = state.program_running
        compute_us = (self.clock() - t0) * 1e6 - call_us  # 5. record
        return CycleRecord(
            self.stats.cycles, t0, compute_us, call_us, tracking_mm, True, target,
            None if state is None else state.tcp_pose,
        )

    def _halt_if_asked(self, repeat_any: bool) -> float:
        """Send the halt a stop asked for (again, for a stop during another); time in the stop call, us.

        At the top of the cycle a repeated stop is sent in any case; after the hooks only while halted
        (a repeat that arrives before the first stop is recorded waits for it)."""
        req = self._stop_request
        if req is not None and not self._halted:
            return self._halt(*req)
        if self._repeat_stop is not None and (repeat_any or self._halted):
            return self._halt_again()
        return 0.0

    def _read(self) -> tuple[ArmState | None, float]:
        """This cycle's arm state, and the time spent halting (us) when reading it failed.

        After a failed read the hooks (supervisor, commands, a reset) keep running on the last reading
        marked disconnected, while the adapter has no link (between an abandoned and a new connection).
        """
        try:
            state = self.arm.read_state()
        except ArmError as exc:
            halt_us = 0.0
            if not self._halted:
                halt_us = self._halt(
                    StopCode.ARM_DISCONNECTED.value,
                    stop_message(StopCode.ARM_DISCONNECTED, f"reading the arm state failed: {exc}"),
                )
            if self.state is not None:
                self.state = replace(self.state, connected=False, program_running=False)
            return self.state, halt_us
        self.state = state
        return state, 0.0

    def _measure(self, t0: float, state: ArmState | None, now: float) -> None:
        """The loop's own measurements of this cycle, read by the stop reactions."""
        self.cycle_late_s = t0 - self.pacer.deadline
        self.cycle_gap_s = 0.0 if self._last_cycle_start_s is None else t0 - self._last_cycle_start_s
        self._last_cycle_start_s = t0
        if state is not None:
            self.state_age_s = self._state_age_s(state, now)

    def _drain_inbox(self) -> None:
        while True:
            try:
                work = self._inbox.get_nowait()
            except queue.Empty:
                return
            try:
                work()
            except Exception:
                log.exception("posted work failed")

    def _run_hooks(self, state: ArmState, now: float) -> None:
        """The stop reactions first (with a supervisor: its cycle, commands after them), then the rest;
        a hook that raises is a stop."""
        for hook in (self.reactions, *self.hooks):
            try:
                hook(self, state, now)
            except Exception:
                log.exception("loop hook failed")
                self.request_stop(StopCode.HOOK_FAILED.value, stop_message(StopCode.HOOK_FAILED))

    def _lower_due_pulses(self, now: float) -> None:
        for item in list(self._pulse_off) if self._pulse_off else ():
            if now >= item[0]:
                self._pulse_off.remove(item)
                try:
                    self.arm.set_digital_out(item[1], False)
                except ArmError as exc:
                    log.error("could not lower digital output %d: %s", item[1], exc)

    def _step_and_send(self, state: ArmState, now: float) -> tuple[np.ndarray | None, float, float]:
        """One control step and its servoL; (target sent or None, tracking error mm, call time us)."""
        corr_m, failure = self._correction_now(now)
        if failure:
            result = StepResult(None, StopCode.CORRECTION_FAILED, failure)
        else:
            result = control_step(
                self.trajectory, corr_m, self.last_target, self.config.workspace,
                self.config.limits.max_step_m,
            )
        if result.target is None:
            return None, float("nan"), self._halt(result.code.value, stop_message(result.code, result.detail))
        target = result.target
        t1 = self.clock()
        try:
            self.arm.servo_l(target)
            self.stats.servo_commands += 1
            sent = True
            if self._goal_pending:
                self._goal_pending = False
                self.probe.goal_servo_sent(self.clock())
        except ArmError as exc:
            sent = False
            self._halt(StopCode.ARM_DISCONNECTED.value, stop_message(StopCode.ARM_DISCONNECTED, str(exc)))
        call_us = (self.clock() - t1) * 1e6  # with the halt after a failed send
        self.last_target = target
        tracking_mm = float(np.linalg.norm(target[:3] - state.tcp_pose[:3]) * 1000.0)
        # a motion the loop had to stop did not finish: its last target never reached the arm
        if result.finished and sent and self.motion_finished is not None:
            self.motion_finished()
        return target, tracking_mm, call_us

    def _feed_watchdog(self, state: ArmState, now: float) -> None:
        try:
            if not self._program_was_running:
                # the control script (re)started (e.g. ur-rtde reconnected and re-uploaded it): its
                # watchdog starts disarmed, so arm it again before relying on it
                self.arm.arm_watchdog()
            self._kick_watchdog(state, now)
        except ArmError as exc:
            log.error("watchdog kick failed: %s", exc)

    def _correction_now(self, now: float) -> tuple[np.ndarray | None, str]:
        """The breathing correction (3,) m for this cycle (None: none) and, when its provider raised,
        what it said (the loop thread must not end: the cycle stops instead)."""
        if self.correction_provider is None:
            return None, ""
        try:
            corr = self.correction_provider(now)
        except Exception as exc:
            log.exception("correction provider failed")
            return None, str(exc) or type(exc).__name__
        if corr is None:
            return None, ""
        self.last_correction_m = np.asarray(corr, dtype=float)
        return self.last_correction_m, ""

    def _kick_watchdog(self, state: ArmState, now: float) -> None:
        """Keep the controller's RTDE watchdog fed on cycles without servoL; never on a late stream.

        ur-rtde's kickWatchdog first waits, spinning in this thread at its real-time priority, until the
        state stream shows the control script ready: up to one stream period on a healthy link, and as
        long as the delay on a late one (seen: the whole CPU for seconds under a 200 ms delay, which
        starved the bus threads sharing it, so that no stopped state reached the consoles).  So no kick
        is sent while the stream is older than the state-age limit: the arm is not being moved here,
        and the controller's watchdog then halts the control script, which a reset restores.
        """
        age = self.state_age_s
        if age > self.config.loop.max_state_age_s:
            if not self._kick_withheld:
                log.warning(
                    "arm state is %.0f ms old: watchdog kicks withheld until the stream is fresh "
                    "(the controller halts the control script meanwhile)", age * 1000.0
                )
            self._kick_withheld = True
            self.kicks_withheld += 1
            return
        self._kick_withheld = False
        self.arm.kick_watchdog()

    def _state_age_s(self, s: ArmState, now: float) -> float:
        """How late the arm state is, from the controller timestamp against the loop clock.

        The smallest (now - timestamp) seen is taken as the clock offset (the
        freshest sample); a frozen or delayed stream shows as growing age.
        """
        offset = now - s.time_s
        if self._clock_offset is None or offset < self._clock_offset:
            self._clock_offset = offset
        return offset - self._clock_offset

    # ------------------------------------------------------------------ running
    def run(self, should_continue: Callable[[], bool]) -> LoopStats:
        """Run cycles until ``should_continue()`` is False (checked every cycle)."""
        lc = self.config.loop
        with loop_thread_scheduling(lc.realtime_priority, lc.cpu_affinity) as pinned_cpu, \
                young_generations_only():
            # idle CPUs that halt wake late (see rtctl.cpu_latency): held for exactly as long as cycles
            # run, for the loop's own CPU when it is pinned
            latency_request = CpuLatencyRequest(lc.cpu_wake_latency_us, cpu=pinned_cpu)
            self._running = True
            if not self._watchdog_armed:
                # in the loop thread, right before the first cycle kicks it (see ArmAdapter.arm_watchdog)
                try:
                    self.arm.arm_watchdog()
                    self._watchdog_armed = True
                except ArmError as exc:
                    log.error("could not arm the RTDE watchdog: %s", exc)
            try:
                latency_request.open()
                self.pacer.start()
                self._last_cycle_start_s = None  # a new run: no gap to the cycles of an earlier one
                while should_continue():
                    rec = self.cycle()
                    collect_young(self.stats.cycles)  # in this cycle's slack, before the wait
                    rec.on_time = self.pacer.wait()
                    if self._record:
                        self.records.append(rec)
                    if self._waiters:
                        self._check_waiters()
                    s = self.stats
                    s.cycles += 1
                    ps = self.pacer.stats
                    s.overruns, s.skipped, s.max_consecutive_overruns = (
                        ps.overruns,
                        ps.skipped,
                        ps.max_consecutive_overruns,
                    )
            finally:
                self._running = False
                latency_request.close()
        return self.stats

    # ------------------------------------------------------------------ running in a thread
    def start(self) -> threading.Thread:
        """Run the loop in a background thread until :meth:`shutdown` (it must never pause:
        the RTDE watchdog stops the arm when the loop stops talking)."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("control loop already running")
        self._shutdown.clear()
        self._thread = threading.Thread(
            target=self.run, args=(lambda: not self._shutdown.is_set(),), name="control-loop", daemon=True
        )
        self._thread.start()
        return self._thread

    def shutdown(self, timeout_s: float = 2.0) -> None:
        """Stop the background thread (the arm keeps its last state; stop it first if it moves)."""
        self._shutdown.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def call(self, fn: Callable[[], object], timeout_s: float = 2.0) -> object:
        """Run ``fn`` in the loop thread and return its result (re-raising its exception)."""
        done = threading.Event()
        box: list = [None, None]

        def work() -> None:
            try:
                box[0] = fn()
            except BaseException as exc:  # handed back to the caller
                box[1] = exc
            finally:
                done.set()

        self.post(work)
        if not done.wait(timeout_s):
            raise TimeoutError(f"control loop did not run the call within {timeout_s} s")
        if box[1] is not None:
            raise box[1]
        return box[0]

    def wait_until(self, predicate: Callable[["ControlLoop"], bool], timeout_s: float) -> bool:
        """Block until ``predicate(loop)`` is true at the end of a cycle (evaluated in the loop thread)."""
        ev = threading.Event()
        self.post(lambda: self._waiters.append((predicate, ev)))
        return ev.wait(timeout_s)

    def _check_waiters(self) -> None:
        for item in list(self._waiters):
            pred, ev = item
            try:
                hit = bool(pred(self))
            except Exception:
                log.exception("wait_until predicate failed")
                hit = True
            if hit:
                self._waiters.remove(item)
                ev.set()

    def run_for(self, seconds: float) -> LoopStats:
        """Run for ``seconds`` of loop clock."""
        end = self.clock() + seconds
        return self.run(lambda: self.clock() < end)

    def run_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Run until ``predicate()`` is true (True) or ``timeout_s`` passes (False)."""
        end = self.clock() + timeout_s
        done = [False]

        def go_on() -> bool:
            if predicate():
                done[0] = True
                return False
            return self.clock() < end

        self.run(go_on)
        return done[0]
