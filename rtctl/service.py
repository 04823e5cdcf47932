"""The control service, one process that owns the arm (`rtctl run`).

Wiring:

- Zenoh callbacks never touch the arm: the safety side (safety.supervision)
  admits commands into its inbox and raises the loop's stop flag directly for
  a stop; live registration samples are posted to the loop.
- The loop thread (rtctl.loop, 500 Hz, SCHED_FIFO when permitted) runs one
  hook per cycle: arm state -> supervisor inputs -> stop reactions and at most
  a few commands -> an accepted ``go`` starts the needle sequence (approach,
  insert, deposit, retract) towards the selection; an accepted reset clears
  the halt.  The loop's own stops bring the supervisor to stopped.
- Breathing: the live registration's translation relative to the accepted
  one feeds the Kalman estimator (perception.breathing.BreathingCompensation);
  its bounded prediction is added to servo targets while a needle sequence
  runs, rate-limited once per cycle, so switching it on or off never jumps.
- Telemetry thread: seed/robot/state at [safety] robot_state_rate_hz,
  seed/plan/active on every selection change.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import numpy as np

from perception.breathing import BreathingCompensation, live_displacement_mm
from rtctl.arm import ArmError
from rtctl.arm_process import ArmProcess
from rtctl.loop import ControlLoop
from rtctl.needle import StepKind
from rtctl.needle_runner import NeedleRunner
from rtctl.probe import NO_PROBE, CommandPathProbe
from rtctl.protocol.bus import Keys
from rtctl.protocol.codes import StopCode, stop_message
from rtctl.protocol.messages import MessageError, RegistrationLiveMessage, RobotStateMessage, decode, encode
from rtctl.rt_threads import ZENOH_THREAD_PREFIXES, NamedThreadPromoter, all_cpus
from rtctl.service_cpu import ServiceCpuPinning
from safety.machine import SafetyEvent, StopReason
from safety.supervision import Supervision

log = logging.getLogger(__name__)


class Service:
    """The service's parts, wired: the one composition root of arm, loop, supervision, breathing and
    targeting.  ``start()`` connects and runs the loop thread; ``close()`` ends it.

    Parameters
    ----------
    config : rtctl.config.Config
    targeting : rtctl.targeting.Targeting
        or a stand-in with its ``valid``, ``registration``, ``check``, ``sequence_for`` and
        ``plan_active`` (the stop benchmark's jog between two poses).
    session : zenoh.Session or None (None: no bus, for tests that drive the intake directly)
    arm : an :class:`rtctl.arm.ServiceArm`; default the connection process built from ``config`` (`rtctl run`)
    probe : rtctl.probe.CommandPathProbe
        timestamps of the stop and go paths (benchmarks); default none.
    clock : the loop's and the supervisor's clock (a fake clock in tests), default ``time.monotonic``
    """

    def __init__(
        self,
        config,
        targeting,
        session=None,
        *,
        audit_path: str | None = None,
        arm=None,
        probe: CommandPathProbe = NO_PROBE,
        clock=time.monotonic,
        node_name: str = "rtctl",
    ):
        self.config = config
        self.targeting = targeting
        self.session = session
        self.keys = Keys(config.bus.key_prefix)
        self.arm = arm if arm is not None else ArmProcess.from_config(config)
        # the supervisor's cycle is the loop's stop reactions (every stop condition), commands after them
        self.loop = ControlLoop(config, self.arm, reactions=self._hook, clock=clock, probe=probe)

        def halt(reason) -> None:  # the supervisor's own stops
            self.loop.request_stop(reason.code, reason.message)

        def stop_flag(reason) -> None:  # a bus thread's stop command, latched after its checks
            probe.stop_latched(clock())
            self.loop.request_stop(reason.code, reason.message)

        self.supervision = Supervision(
            config, session, halt=halt, stop_flag=stop_flag, target_check=targeting.check,
            on_selection=self._publish_selection, audit_path=audit_path, node_name=node_name, clock=clock,
            arm_stale_cause=self.arm.stale_cause,
        )
        self.runner = NeedleRunner(self.loop, on_done=self._arrived, on_step=self._step_started)
        self.deposit_tip_m: np.ndarray | None = None  # TCP position when the last seed was released
        self.breathing = BreathingCompensation(config.perception.breathing, self.loop.period_s)
        self._subs: list = []
        self._telemetry: threading.Thread | None = None
        self._pinning: ServiceCpuPinning | None = None
        self._closing = threading.Event()
        self._recovery: threading.Thread | None = None
        self.loop.on_stop.append(self._loop_stopped)
        self.loop.motion_finished = self.runner.on_motion_finished
        self.loop.correction_provider = self._correction

    # ------------------------------------------------------------------ loop thread
    def _hook(self, loop, state, now_s: float) -> None:
        sup = self.supervision
        sup.update_from_arm(state, loop)
        # arming and go need the live registration flowing when the motion depends on it: better
        # a refusal now than a start followed by a stale-input stop
        live_ok = True
        st = self.config.safety.staleness
        if st.check_registration:
            t_live = sup.inputs.input_times_s.get("registration")
            live_ok = t_live is not None and now_s - t_live <= st.registration_max_age_s
        sup.inputs.registration_valid = self.targeting.valid and live_ok
        result = sup.cycle(now_s)
        for d in result.decisions:
            if d.start_motion is not None:
                try:
                    seq = self.targeting.sequence_for(d.start_motion, state.tcp_pose)
                    self.runner.start(seq)
                except Exception as exc:  # planning was checked on go; a failure here is a fault
                    loop.request_stop(
                        StopCode.PLANNING_FAILED.value, stop_message(StopCode.PLANNING_FAILED, str(exc))
                    )
            elif d.accepted and d.event is SafetyEvent.RESET:
                self.runner.abort()
                self._reset_accepted(loop, state)
        self.runner.cycle()

    def _reset_accepted(self, loop, state) -> None:
        """Loop thread: a reset was accepted.  A commandable arm: clear the halt now.  Otherwise (the
        controller went away, or its RTDE watchdog stopped the control script) the arm is restored
        in a recovery thread first; the halt stays latched until that has worked."""
        if state.connected and state.program_running and self.arm.link_alive():
            loop.clear_halt()
            return
        if self._recovery is not None and self._recovery.is_alive():
            return  # the first reset's recovery is still running
        self._recovery = threading.Thread(target=self._recover_arm, name="arm-recovery", daemon=True)
        self._recovery.start()

    def _recover_arm(self) -> None:
        """Recovery thread: reconnect / re-upload the control script, then clear the halt; on failure
        back to stopped with a sentence that says what to do."""
        try:  # started from the loop thread: not its real-time priority nor its CPU (ur-rtde threads inherit)
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            os.sched_setaffinity(0, all_cpus())
        except OSError as exc:
            log.warning("arm recovery keeps the loop thread's scheduling: %s", exc)
        audit = self.supervision.audit
        audit.submit("info", "arm_recovery", "reset: the arm is not commandable; restoring the connection "
                     "and the control script", {})
        try:
            done = self.loop.with_arm_io_suspended(self.arm.restore)
        except (ArmError, TimeoutError) as exc:
            code = getattr(exc, "code", "timeout")
            why = StopReason(
                StopCode.ARM_NOT_READY.value,
                stop_message(StopCode.ARM_NOT_READY, f"{code}: {exc}; reset again once that is fixed"),
                "arm",
            )
            self.loop.post(lambda: self.supervision.supervisor.stop(why))
            return
        audit.submit("info", "arm_recovered", f"{done or 'the arm was ready'}: arm and go again", {})
        self.loop.post(self.loop.clear_halt)

    def _step_started(self, kind) -> None:
        if kind is StepKind.DEPOSIT and self.loop.state is not None:
            self.deposit_tip_m = self.loop.state.tcp_pose[:3].copy()
        self.supervision.audit.submit("info", f"needle_{kind.value}", f"needle step {kind.value} started", {})

    def _arrived(self) -> None:
        self.supervision.arrived()

    def _loop_stopped(self, rec) -> None:
        self.runner.abort()
        self.supervision.on_loop_stop(rec.code, rec.reason)
        # when the halt went out, for the audit (a queue put: the loop thread does no I/O)
        asked_ms = rec.asked_to_sent_ms
        if rec.servo_stop_sent:
            after = "" if asked_ms is None else f" {asked_ms:.3f} ms after the stop was asked"
            said = f"servoStop sent{after} ({rec.code})"
        else:
            said = f"no servoStop ({rec.code}): the link is down or the control script stopped; the " \
                   "controller halts the arm"
        self.supervision.audit.submit("info", "halt_sent", said, {
            "code": rec.code, "asked_to_sent_ms": asked_ms, "servo_stop_sent": rec.servo_stop_sent,
            "stop_call_ms": rec.stop_call_us / 1000.0, "cycle": rec.cycle,
        })

    def _correction(self, now_s: float):
        """Breathing correction (m) for this cycle: on while a needle sequence runs, ramped.  The
        estimator is asked on the samples' clock (capture stamps are wall time), not the loop's."""
        return self.breathing.cycle(time.time(), enabled=self.runner.running)

    def _live_registration(self, msg) -> None:
        """Loop thread: one live registration sample."""
        reg = self.targeting.registration
        if reg is None:
            return
        disp = live_displacement_mm(reg.rotation, reg.translation_mm, msg.rotation, msg.translation_mm)
        res = self.breathing.add_sample(msg.time_s, disp)
        if res.accepted:
            self.supervision.inputs.input_times_s["registration"] = self.loop.clock()

    # ------------------------------------------------------------------ bus threads
    def _on_registration_sample(self, sample) -> None:
        try:
            msg = decode(RegistrationLiveMessage, sample.payload.to_bytes())
        except MessageError as exc:
            self.supervision.audit.submit("refusal", exc.code, f"seed/registration/live refused: {exc}", {})
            return
        self.loop.post(lambda: self._live_registration(msg))

    def _publish_selection(self, selection) -> None:
        if self.session is None:
            return
        msg = self.targeting.plan_active(selection)
        if msg is not None:
            self.session.put(self.keys.plan_active, encode(msg))

    def _telemetry_loop(self) -> None:
        period = 1.0 / self.config.safety.robot_state_rate_hz
        pub = self.session.declare_publisher(self.keys.robot_state)
        next_t = time.monotonic()
        while not self._closing.is_set():
            next_t += period
            self._closing.wait(max(0.0, next_t - time.monotonic()))
            st = self.loop.state  # one attribute read: a consistent (immutable) ArmState
            if st is None:
                continue
            target = self.loop.last_target
            stats = self.loop.stats
            try:
                pub.put(encode(RobotStateMessage(
                    time_s=time.time(),
                    tcp_pose=[float(v) for v in st.tcp_pose],
                    target_pose=None if target is None else [float(v) for v in target],
                    correction_mm=[float(v) * 1000 for v in self.loop.last_correction_m],
                    safety_state=self.supervision.supervisor.state.value,
                    loop={"cycles": float(stats.cycles), "overruns": float(stats.overruns),
                          "state_age_ms": self.loop.state_age_s * 1000.0},
                )))
            except Exception as exc:  # NaN from a broken arm reading, closed session at shutdown
                log.debug("robot state not published: %s", exc)
        pub.undeclare()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Connect the arm, subscribe, start the loop and the telemetry threads."""
        self.arm.connect()
        # after connect, so ur-rtde's receive threads keep every CPU; threads started from now on
        # (Zenoh's for a console that connects later, telemetry) inherit the loop's CPU
        self._pinning = ServiceCpuPinning(self.config.loop, self.arm.rtde_thread_ids)
        self._pinning.apply()
        self.loop.start()
        if self.session is not None:
            self._subs.append(
                self.session.declare_subscriber(self.keys.registration_live, self._on_registration_sample)
            )
            # Zenoh starts its rx / tx threads when links come up (a console connecting later): give them
            # real-time priority ([bus] realtime_priority) now and, for new ones, once a second
            priority = self.config.bus.realtime_priority
            zenoh_threads = NamedThreadPromoter(ZENOH_THREAD_PREFIXES, priority, "zenoh")
            zenoh_threads.scan()
            self.supervision.start_publisher(every_second=zenoh_threads.scan)
            self._telemetry = threading.Thread(target=self._telemetry_loop, name="telemetry", daemon=True)
            self._telemetry.start()

    def close(self) -> None:
        """Stop the arm if it moves, end the threads, close the audit log and the arm connection (once:
        a second call does nothing)."""
        if self._closing.is_set():
            return
        self._closing.set()
        if self.loop.moving:
            self.loop.request_stop(StopCode.SERVICE_SHUTDOWN.value, stop_message(StopCode.SERVICE_SHUTDOWN))
            self.loop.wait_until(lambda lp: lp.halted, 1.0)
        for s in self._subs:
            s.undeclare()
        if self._telemetry is not None:
            self._telemetry.join(2.0)
        self.loop.shutdown()
        self.supervision.close()
        self.arm.disconnect()
        if self._pinning is not None:
            self._pinning.restore()
