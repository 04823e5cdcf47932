"""The safety room assembled for the service: what `rtctl run` builds once and calls per cycle.

:class:`Supervision` owns the pieces and their wiring, so the service only
connects it to the control loop:

- Zenoh side (callback threads): subscribers on the command keys feed the
  :class:`CommandIntake`; a stop is latched *and* raised on the loop's own
  stop flag (``stop_flag``) right on the callback thread; the liveliness
  subscriber feeds the :class:`PresenceTracker`; the service declares its
  own token; a queryable answers the current seed/safety/state.
- Audit thread: every record is fsynced, then published on seed/events;
  every transition and stop also on seed/safety/state (so no state change
  is skipped, and what is published is on disk).
- Publisher thread (:meth:`start_publisher`): ``on_selection`` on every
  change of the active selection (the service turns it into
  seed/plan/active: it knows the plan and registration).
- Loop thread: :meth:`cycle` once per cycle (stop reactions, then at most
  ``max_per_cycle`` commands), :meth:`on_loop_stop` from the loop's stop
  observers.  Nothing here blocks or does I/O on the loop thread: records
  are enqueued, publications happen on the other threads.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from rtctl.protocol.bus import Keys, Role
from rtctl.protocol.codes import StopCode
from rtctl.protocol.language import CommandLanguage
from rtctl.protocol.messages import SafetyStateMessage, encode
from safety.access import roles_by_key
from safety.audit import RUN_END_CODE, RUN_START_CODE, AuditLog, AuditWriter, event_of
from safety.gateway import CommandDispatcher, CommandIntake, Decision, TargetCheck
from safety.liveliness import PresenceTracker, declare_node_token, watch
from safety.machine import SafetyEvent, SafetyState, SafetySupervisor, StopReason, SupervisorInputs
from safety.reactions import StopLatch, default_reactions, read_arm_inputs
from safety.selection import ActiveSelection

if TYPE_CHECKING:  # pragma: no cover
    import zenoh

    from rtctl.config import Config

log = logging.getLogger(__name__)

# the stop a service comes up in when the run before it did not shut down (kill -9, crash, power loss)
UNCLEAN_RESTART = StopCode.UNCLEAN_RESTART.value


@dataclass
class CycleResult:
    """What :meth:`Supervision.cycle` did: the stop of this cycle (if any) and the command decisions."""

    stop: StopReason | None = None
    decisions: list[Decision] = field(default_factory=list)


class Supervision:
    """Supervisor, gateway, audit and liveliness of the service, wired to one Zenoh session.

    Parameters
    ----------
    config : rtctl.config.Config
    session : zenoh.Session or None
        the service's session (``safety.access.open_service_session(cfg.bus)``);
        None = no bus (tests of the loop side; feed ``intake.admit`` directly).
    halt : callable(StopReason) -> None
        stops the arm; called on the loop thread on entering stopped (e.g.
        ``lambda r: loop.request_stop(r.code, r.message)`` from a loop hook,
        which the loop executes later in the same cycle).
    stop_flag : callable(StopReason) -> None, optional
        called on the Zenoh thread the moment a stop command is admitted
        (e.g. ``lambda r: loop.request_stop(r.code, r.message)``): the loop
        checks that flag first in its next cycle.
    target_check : callable(ActiveSelection) -> str | None, optional
        None if a go towards the selection is possible, else why not (on go only).
    on_selection : callable(ActiveSelection) -> None, optional
        called on the publisher thread after every selection change.
    audit_path : str, optional
        default ``config.safety.audit_path`` (relative to the working directory).
    node_name : str
        this service's liveliness token: ``<prefix>/alive/service/<node_name>``.
    clock : callable() -> float
        monotonic seconds (the loop's clock).
    """

    def __init__(
        self,
        config: "Config",
        session: "zenoh.Session | None",
        halt: Callable[[StopReason], None],
        *,
        stop_flag: Callable[[StopReason], None] | None = None,
        target_check: TargetCheck | None = None,
        on_selection: Callable[[ActiveSelection], None] | None = None,
        audit_path: str | None = None,
        node_name: str = "rtctl",
        clock: Callable[[], float] = time.monotonic,
        arm_stale_cause: Callable[[], str] | None = None,
    ):
        self.config = config
        self.session = session
        self._clock = clock
        self.keys = Keys(config.bus.key_prefix)
        self.on_selection = on_selection
        audit_log = AuditLog(audit_path or config.safety.audit_path)
        self.audit = AuditWriter(audit_log, on_durable=self._publish_event)
        record = self.audit.submit
        self.latch = StopLatch(on_request=stop_flag)
        self.supervisor = SafetySupervisor(
            config.safety, halt, record=record, clock=clock,
            reactions=default_reactions(config, self.latch, arm_stale_cause),
        )
        language = CommandLanguage.from_config(config)
        self.intake = CommandIntake(
            self.keys,
            language,
            self.latch,
            record,
            roles_by_key=roles_by_key(self.keys, config.bus.access),
            max_senders=config.safety.max_senders,
            max_rate_per_key_hz=config.safety.max_commands_per_s,
            burst=config.safety.command_burst,
            clock=clock,
            refusal_records_per_s=config.safety.refusal_records_per_s,
        )
        self.dispatcher = CommandDispatcher(
            self.supervisor,
            language,
            require_confirmation=config.safety.require_confirmation,
            jog_step_mm=config.language.jog_step_mm,
            max_jog_offset_mm=config.safety.max_jog_offset_mm,
            target_check=target_check,
            record=record,
        )
        self.tracker = PresenceTracker(self.keys, on_change=self._presence_changed)
        self.inputs = SupervisorInputs()
        self._bus_objects: list[Any] = []
        self._publisher: threading.Thread | None = None
        self._stop_publisher = threading.Event()
        previous = audit_log.previous_run
        record(
            "info",
            RUN_START_CODE,
            "safety supervision started",
            {
                "state": self.supervisor.state.value,
                "require_confirmation": config.safety.require_confirmation,
                "require_safety_console": config.safety.require_safety_console,
                "previous_run_clean": None if previous is None else previous.clean,
            },
        )
        if previous is not None and not previous.clean:
            # the arm was left by a run that never shut down (its watchdog or its operator stopped
            # it, or not): nothing may move before the safety officer has looked and reset
            self.supervisor.stop(StopReason(UNCLEAN_RESTART, previous.sentence(), Role.SERVICE.value))
        if session is not None:
            self._declare(session, node_name)

    # ------------------------------------------------------------------ bus side
    def _declare(self, session, node_name: str) -> None:
        for key in self.intake.keys_listened:
            self._bus_objects.append(session.declare_subscriber(key, self.intake.on_sample))
        self._bus_objects.append(watch(session, self.keys, self.tracker))
        self._bus_objects.append(declare_node_token(session, self.keys, Role.SERVICE, node_name))
        self._bus_objects.append(session.declare_queryable(self.keys.safety_state, self._answer_state))

    def _answer_state(self, query) -> None:
        query.reply(self.keys.safety_state, self._state_payload())

    def _state_payload(self) -> bytes:
        snap = self.supervisor.snapshot
        since_wall_s = time.time() - (self._clock() - snap.since_s)  # other processes compare wall clocks
        return encode(
            SafetyStateMessage(
                state=snap.state.value, reason=snap.reason, code=snap.code, since_s=since_wall_s
            )
        )

    def _publish_event(self, record: dict[str, Any]) -> None:
        """Audit thread, after fsync: seed/events, and seed/safety/state for every state change, in order."""
        if self.session is None:
            return
        try:
            self.session.put(self.keys.events, encode(event_of(record)))
            to = (record.get("details") or {}).get("to")
            if record["kind"] in ("transition", "stop") and to != (record.get("details") or {}).get("from"):
                msg = SafetyStateMessage(
                    state=to, reason=record["message"], code=record["code"], since_s=record["time_s"]
                )
                self.session.put(self.keys.safety_state, encode(msg))
        except Exception as exc:  # a closed session at shutdown: the record is on disk anyway
            log.debug("publishing audit record %s failed: %s", record.get("seq"), exc)

    def _presence_changed(self, role: Role, node: str, present: bool) -> None:
        self.audit.submit(
            "info",
            "node_appeared" if present else "node_left",
            f"{role.value} node {node} {'appeared' if present else 'left'}",
            {"role": role.value, "node": node},
        )

    def start_publisher(
        self, rate_hz: float | None = None, every_second: Callable[[], object] | None = None
    ) -> None:
        """Call ``on_selection`` after each selection change, polled at ``rate_hz`` (default: state rate).

        seed/safety/state is published from the audit thread for every transition and
        stop, after the record is on disk; while the audit log cannot be written this
        thread publishes it instead (a stop must reach the consoles).  ``every_second``
        runs on this thread once a second (the service promotes Zenoh threads started since).
        """
        period_s = 1.0 / (rate_hz or self.config.safety.robot_state_rate_hz)

        def run() -> None:
            selection_version = 0
            next_scan_s = time.monotonic() + 1.0
            unlogged_state = None  # the last state published here while the audit log cannot be written
            while not self._stop_publisher.wait(period_s):
                if not self.audit.healthy and self.session is not None:
                    # the audit thread publishes each state change once its record is on disk; with the
                    # log unwritable that never happens, so the consoles hear the state (a stop) from here
                    snap = self.supervisor.snapshot
                    if (snap.state, snap.code, snap.since_s) != unlogged_state:
                        unlogged_state = (snap.state, snap.code, snap.since_s)
                        try:
                            self.session.put(self.keys.safety_state, self._state_payload())
                        except Exception:  # a closed session at shutdown
                            log.exception("safety state not published")
                if time.monotonic() >= next_scan_s:
                    next_scan_s += 1.0
                    if every_second is not None:
                        every_second()
                    self.intake.flush_refusal_counts()  # counted refusals of the last second
                sel = self.dispatcher.selection
                if sel.version != selection_version:
                    selection_version = sel.version
                    if self.on_selection is not None:
                        try:
                            self.on_selection(sel)
                        except Exception:
                            log.exception("on_selection failed")

        self._publisher = threading.Thread(target=run, name="safety-publisher", daemon=True)
        self._publisher.start()

    # ------------------------------------------------------------------ loop side
    def update_from_arm(self, arm_state, loop) -> None:
        """Copy one arm reading (``rtctl.arm.ArmState``) and the loop's measurements of this cycle into
        :attr:`inputs` (loop thread)."""
        read_arm_inputs(self.inputs, arm_state, loop)
        self.inputs.audit_writable = self.audit.healthy

    def cycle(self, now_s: float, max_per_cycle: int = 8) -> CycleResult:
        """Once per loop cycle, after :meth:`update_from_arm`: stop reactions first, then commands.

        Fill the rest of :attr:`inputs` before (``registration_valid``,
        ``fault_active``, ``motion_finished``, ``input_times_s["registration"]``).
        An accepted go returns its ``Decision.start_motion``: start the
        motion towards it in this cycle; an accepted reset (``Decision.event``
        RESET, ``accepted``): clear the loop's halt.
        """
        self.inputs.safety_console_alive = self.tracker.alive(Role.SAFETY)
        stop = self.supervisor.cycle(self.inputs, now_s)
        decisions = self.dispatcher.drain(self.intake.inbox, self.inputs, max_per_cycle)
        return CycleResult(stop, decisions)

    def on_loop_stop(self, code: str, message: str) -> None:
        """The loop halted the arm: bring the supervisor to stopped, with the cause that halted it.

        When the loop acted on ``stop_flag`` (code ``stop_command``) the latched command is that
        cause (with its sender).  Otherwise the loop's own reaction is, and a stop command waiting
        in the latch stays there: the next cycle records it as a stop while stopped and sends
        the halt again.
        """
        reason = None
        if code == StopCode.STOP_COMMAND:
            reason = self.latch.take()
        reason = reason or StopReason(code, message, "loop")
        if self.supervisor.state is not SafetyState.STOPPED:
            self.supervisor.stop(reason)

    def arrived(self) -> Decision:
        """The motion finished (and the deposit is done): moving -> armed."""
        self.inputs.motion_finished = True
        out = self.supervisor.request(SafetyEvent.ARRIVED, self.inputs)
        self.inputs.motion_finished = False
        return Decision(out.accepted, out.code, out.message, None, SafetyEvent.ARRIVED)

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Stop the publisher, undeclare bus objects, write and close the audit log."""
        self._stop_publisher.set()
        if self._publisher is not None:
            self._publisher.join(2.0)
        for obj in reversed(self._bus_objects):
            try:
                obj.undeclare()
            except Exception:  # the session may be closed already
                pass
        self._bus_objects.clear()
        self.intake.flush_refusal_counts(final=True)  # the last second's counts: none left unrecorded
        self.audit.submit(
            "info", RUN_END_CODE, "safety supervision stopped", {"state": self.supervisor.state.value}
        )
        self.audit.close()

