"""The safety supervisor: the hard state machine idle / armed / moving / stopped.

Design note
-----------
The state machine is the `transitions` library driven by one table
(:data:`TABLE`), with named guards (:data:`GUARDS`) and
``auto_transitions=False`` (the library would otherwise add a ``to_moving()``
trigger that bypasses arming).

======== ======== ======== =====================================================
from     event    to       guards (all must hold) / effect
======== ======== ======== =====================================================
idle     arm      armed    arm_connected, arm_running, no_protective_stop,
                           no_emergency_stop, registration_valid, no_fault,
                           safety_console_present
armed    disarm   idle
armed    go       moving   target_selected, target_reachable, arm_connected,
                           arm_running, no_protective_stop, no_emergency_stop,
                           registration_valid, no_fault, safety_console_present
moving   arrived  armed    motion_finished
idle,    stop     stopped  none; on entry the halt callback runs FIRST
armed,
moving
stopped  stop     stopped  internal: the halt is sent again, state unchanged
stopped  reset    idle     safety_officer, no_protective_stop,
                           no_emergency_stop
======== ======== ======== =====================================================

Every other (state, event) pair is refused: :meth:`SafetySupervisor.request`
returns an :class:`Outcome` with ``accepted=False``, a reason code
(``"go_in_idle"``, or the failing guard's code) and a sentence, records it,
and the state does not change.  ``safety_console_present`` holds trivially
when ``[safety] require_safety_console`` is off.

Entering stopped: ``transitions`` sets the new state *before* it runs
``on_enter`` callbacks, and an exception in a callback does not roll the state
back.  So the halt callback is the first ``on_enter`` callback of stopped, the
stop transitions have no conditions or ``before`` callbacks, and an exception
from the halt is caught and recorded as a fault: the state is stopped whatever
happens after the halt.

Threading: the supervisor belongs to the control loop's thread (single
writer).  It takes no locks and does no I/O itself: ``halt`` talks to the arm
(that is the point), ``record`` must only enqueue (see
:class:`safety.audit.AuditWriter`).  Other threads may read
:attr:`SafetySupervisor.snapshot`, an immutable object replaced on change.
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from transitions import Machine

from rtctl.protocol.bus import Role
from rtctl.protocol.codes import StopCode, stop_message

if TYPE_CHECKING:  # pragma: no cover
    from safety.reactions import StopReaction
    from safety.settings import SafetySettings

log = logging.getLogger(__name__)


class SafetyState(str, enum.Enum):
    IDLE = "idle"
    ARMED = "armed"
    MOVING = "moving"
    STOPPED = "stopped"


class SafetyEvent(str, enum.Enum):
    ARM = "arm"
    DISARM = "disarm"
    GO = "go"
    ARRIVED = "arrived"
    STOP = "stop"
    RESET = "reset"


@dataclass(frozen=True, slots=True)
class StopReason:
    """Why the arm was stopped: a stable ``code``, a sentence and the ``source`` that asked."""

    code: str
    message: str
    source: str


@dataclass(slots=True)
class SupervisorInputs:
    """What the loop knows about the world this cycle; guards and stop reactions read it.

    The loop owns one instance and updates its fields in place every cycle
    (no allocation on the hot path).  Times are ``time.monotonic()`` seconds.

    Attributes
    ----------
    arm_connected : bool
        the RTDE connection to the controller is up.
    arm_running : bool
        robot mode running and the control script accepts servo commands.
    protective_stopped, emergency_stopped : bool
        as reported by the controller's safety status.
    registration_valid : bool
        a plan-to-robot registration is loaded and within its error bound.
    fault_active : bool
        any other fault the loop holds (limit violation, Ruckig error).
    audit_writable : bool
        the audit writer is running and its last write succeeded (no motion without an audit trail).
    overrun_streak : int
        consecutive missed loop deadlines.
    state_age_s : float
        how late the arm state is (controller timestamp against the loop clock), s.
    cycle_late_s, cycle_gap_s : float
        how late this cycle started against its deadline, and the time since the previous cycle, s.
    streaming : bool
        the loop streams servo targets (moving, or holding after a motion).
    loop_halted : bool
        the loop is halted after a stop (until a reset clears it, after restoring the arm if needed):
        the arm's and the loop's reactions have nothing to stop then.
    safety_console_alive : bool
        at least one safety-officer liveliness token is present.
    motion_finished : bool
        the current trajectory finished and the deposit is done (guard of ``arrived``).
    target_selected, target_reachable : bool
        filled by the command dispatcher just before it asks for ``go``.
    input_times_s : dict[str, float]
        monotonic time each motion input was last received
        (``"registration"``); a missing name = never received.
    """

    arm_connected: bool = False
    arm_running: bool = False
    protective_stopped: bool = False
    emergency_stopped: bool = False
    registration_valid: bool = False
    fault_active: bool = False
    audit_writable: bool = True
    overrun_streak: int = 0
    state_age_s: float = 0.0
    cycle_late_s: float = 0.0
    cycle_gap_s: float = 0.0
    streaming: bool = False
    loop_halted: bool = False
    safety_console_alive: bool = False
    motion_finished: bool = False
    target_selected: bool = False
    target_reachable: bool = False
    target_problem: str = ""
    input_times_s: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Outcome:
    """Result of one request: accepted or refused (``code`` + sentence), state before and after."""

    accepted: bool
    event: SafetyEvent
    source: SafetyState
    state: SafetyState
    code: str
    message: str


@dataclass(frozen=True, slots=True)
class SafetySnapshot:
    """Immutable view for telemetry threads (seed/safety/state): replaced, never mutated."""

    state: SafetyState
    code: str
    reason: str
    since_s: float
    version: int


@dataclass(frozen=True, slots=True)
class Guard:
    """A named transition condition ``holds(supervisor, role, inputs)``; ``code``, ``sentence`` if not."""

    name: str
    code: str
    sentence: str
    holds: Callable[["SafetySupervisor", Role, SupervisorInputs], bool]


def _g(name: str, code: str, sentence: str, holds) -> tuple[str, Guard]:
    return name, Guard(name, code, sentence, holds)


GUARDS: dict[str, Guard] = dict(
    (
        _g("arm_connected", "arm_not_connected", "the arm is not connected", lambda s, r, i: i.arm_connected),
        _g(
            "arm_running",
            "arm_not_running",
            "the arm is not running (power on, brakes released)",
            lambda s, r, i: i.arm_running,
        ),
        _g(
            "no_protective_stop",
            "protective_stop",
            "the arm is protective-stopped; recover it on the pendant",
            lambda s, r, i: not i.protective_stopped,
        ),
        _g(
            "no_emergency_stop",
            "emergency_stop",
            "the arm is emergency-stopped; release the e-stop",
            lambda s, r, i: not i.emergency_stopped,
        ),
        _g(
            "registration_valid",
            "no_registration",
            "no valid plan-to-robot registration (none accepted, or the live registration is not flowing)",
            lambda s, r, i: i.registration_valid,
        ),
        _g("no_fault", "fault_active", "a fault is active", lambda s, r, i: not i.fault_active),
        _g(
            "audit_writable",
            "audit_unwritable",
            "the audit log cannot be written (disk full or unwritable): no motion without an audit trail",
            lambda s, r, i: i.audit_writable,
        ),
        _g(
            "safety_console_present",
            "no_safety_console",
            "no safety console is on the bus",
            lambda s, r, i: i.safety_console_alive or not s.settings.require_safety_console,
        ),
        _g(
            "target_selected",
            "no_target",
            "no target is selected (say a hole and depth, e.g. AA3)",
            lambda s, r, i: i.target_selected,
        ),
        _g(
            "target_reachable",
            "target_unreachable",
            "the selected target is outside the workspace or template",
            lambda s, r, i: i.target_reachable,
        ),
        _g(
            "motion_finished",
            "motion_not_finished",
            "the motion has not finished",
            lambda s, r, i: i.motion_finished,
        ),
        _g(
            "safety_officer",
            "not_safety_officer",
            "only the safety officer may reset",
            lambda s, r, i: r is Role.SAFETY,
        ),
    )
)

_ARM_OK = ("arm_connected", "arm_running", "no_protective_stop", "no_emergency_stop")


@dataclass(frozen=True)
class Row:
    """One row of the transition table; ``dest=None`` is an internal transition (state unchanged)."""

    sources: tuple[SafetyState, ...]
    event: SafetyEvent
    dest: SafetyState | None
    guards: tuple[str, ...] = ()


S, E = SafetyState, SafetyEvent
TABLE: tuple[Row, ...] = (
    Row(
        (S.IDLE,),
        E.ARM,
        S.ARMED,
        _ARM_OK + ("registration_valid", "no_fault", "audit_writable", "safety_console_present"),
    ),
    Row((S.ARMED,), E.DISARM, S.IDLE),
    Row(
        (S.ARMED,),
        E.GO,
        S.MOVING,
        ("target_selected", "target_reachable")
        + _ARM_OK
        + ("registration_valid", "no_fault", "audit_writable", "safety_console_present"),
    ),
    Row((S.MOVING,), E.ARRIVED, S.ARMED, ("motion_finished",)),
    Row((S.IDLE, S.ARMED, S.MOVING), E.STOP, S.STOPPED),
    Row((S.STOPPED,), E.STOP, None),
    Row((S.STOPPED,), E.RESET, S.IDLE, ("safety_officer", "no_protective_stop", "no_emergency_stop")),
)
del S, E

# sentences for pairs that are not in the table
_REFUSAL_HINTS: dict[tuple[SafetyState, SafetyEvent], str] = {
    (SafetyState.IDLE, SafetyEvent.GO): "arm first",
    (SafetyState.IDLE, SafetyEvent.DISARM): "already disarmed",
    (SafetyState.ARMED, SafetyEvent.ARM): "already armed",
    (SafetyState.MOVING, SafetyEvent.ARM): "only stop is accepted while moving",
    (SafetyState.MOVING, SafetyEvent.DISARM): "only stop is accepted while moving",
    (SafetyState.MOVING, SafetyEvent.GO): "only stop is accepted while moving",
    (SafetyState.MOVING, SafetyEvent.RESET): "only stop is accepted while moving",
    (SafetyState.STOPPED, SafetyEvent.ARM): "the safety officer must reset first",
    (SafetyState.STOPPED, SafetyEvent.GO): "the safety officer must reset first",
    (SafetyState.STOPPED, SafetyEvent.DISARM): "the safety officer must reset first",
}


def allowed_pairs() -> dict[tuple[SafetyState, SafetyEvent], Row]:
    """Every (state, event) pair of :data:`TABLE` and its row."""
    return {(src, row.event): row for row in TABLE for src in row.sources}


def _requested(source: str) -> StopReason:
    """A stop event given to the machine directly (not through a reaction or the latch)."""
    return StopReason(StopCode.STOP_REQUESTED.value, stop_message(StopCode.STOP_REQUESTED), source)


class _StateHolder:
    """The model object of the ``transitions`` machine (it gets ``state`` and the trigger methods)."""

    state: SafetyState


Recorder = Callable[[str, str, str, dict[str, Any]], None]


class SafetySupervisor:
    """The state machine plus its stop reactions, driven from the control loop's thread.

    Parameters
    ----------
    settings : SafetySettings
        ``require_safety_console`` is read by the guard of the same name.
    halt : callable(StopReason) -> None
        stops the arm (servoStop / stopL with the configured deceleration);
        called first on entering stopped, and again on every later stop.
    record : callable(kind, code, message, details) -> None, optional
        receives every transition, refusal, stop and fault; must not block
        (e.g. :meth:`safety.audit.AuditWriter.submit`).
    reactions : sequence of StopReaction, optional
        evaluated by :meth:`cycle` in order; the first that fires stops.
    clock : callable() -> float
        monotonic seconds, for ``since_s``.
    """

    def __init__(
        self,
        settings: "SafetySettings",
        halt: Callable[[StopReason], None],
        record: Recorder | None = None,
        reactions: Sequence["StopReaction"] = (),
        clock: Callable[[], float] = time.monotonic,
    ):
        self.settings = settings
        self._halt = halt
        self._record = record or (lambda kind, code, message, details: None)
        self.reactions = tuple(reactions)
        self._clock = clock
        self._pairs = allowed_pairs()
        self.halt_count = 0
        self.halt_failed = False
        self.last_stop: StopReason | None = None
        self._refusal: tuple[str, str] | None = None
        self._pending_stop: StopReason | None = None
        self.snapshot = SafetySnapshot(SafetyState.IDLE, "start", "service started", clock(), 0)
        # a separate model object: transitions binds trigger methods (arm, go, stop ...) onto it, not onto us
        self._model = _StateHolder()
        self._machine = Machine(
            model=self._model,
            states=list(SafetyState),
            initial=SafetyState.IDLE,
            transitions=[self._as_transition(row) for row in TABLE],
            auto_transitions=False,
            send_event=True,
            ignore_invalid_triggers=False,
        )
        # the halt is the first thing that runs once the state is STOPPED
        self._machine.get_state(SafetyState.STOPPED).add_callback("enter", self._on_enter_stopped)

    @property
    def state(self) -> SafetyState:
        """The current state."""
        return self._model.state

    # ------------------------------------------------------------------ table -> transitions
    def _as_transition(self, row: Row) -> dict[str, Any]:
        t: dict[str, Any] = {
            "trigger": row.event.value,
            "source": list(row.sources),
            "dest": row.dest,
            "conditions": [self._condition(name) for name in row.guards],
        }
        if row.dest is None:
            t["after"] = [self._on_repeated_stop]
        elif row.dest is not SafetyState.STOPPED:
            t["after"] = [self._on_transition]
        return t

    def _condition(self, name: str) -> Callable[[Any], bool]:
        guard = GUARDS[name]

        def check(event_data) -> bool:
            ok = bool(guard.holds(self, event_data.kwargs["role"], event_data.kwargs["inputs"]))
            if not ok:
                self._refusal = (guard.code, guard.sentence)
            return ok

        check.__name__ = f"guard_{name}"
        return check

    # ------------------------------------------------------------------ requests
    def request(
        self,
        event: SafetyEvent,
        inputs: SupervisorInputs,
        role: Role = Role.SERVICE,
        detail: dict[str, Any] | None = None,
    ) -> Outcome:
        """Ask for ``event`` (not ``stop``: use :meth:`stop`).

        Returns
        -------
        Outcome
            ``accepted`` and the new state, or ``accepted=False`` with the
            reason code and sentence; a refusal leaves the state unchanged and
            is recorded (kind ``"refusal"``).
        """
        if event is SafetyEvent.STOP:
            return self.stop(_requested(role.value))
        source = self.state
        detail = dict(detail or {})
        if (source, event) not in self._pairs:
            hint = _REFUSAL_HINTS.get((source, event), f"{event.value} is not accepted in {source.value}")
            return self._refuse(
                event,
                source,
                f"{event.value}_in_{source.value}",
                f"{event.value} refused in {source.value}: {hint}",
                role,
                detail,
            )
        self._refusal = None
        ok = self._model.trigger(event.value, role=role, inputs=inputs, detail=detail)
        if not ok:
            code, sentence = self._refusal or ("refused", "refused")
            return self._refuse(
                event, source, code, f"{event.value} refused in {source.value}: {sentence}", role, detail
            )
        return Outcome(
            True, event, source, self.state, "ok", f"{source.value} -> {self.state.value} on {event.value}"
        )

    def stop(self, reason: StopReason) -> Outcome:
        """Stop from any state: halt the arm first, then become (or stay) stopped. Never refused."""
        source = self.state
        self._pending_stop = reason
        self._model.trigger(SafetyEvent.STOP.value, role=Role.SERVICE, inputs=None, detail={})
        return Outcome(True, SafetyEvent.STOP, source, self.state, reason.code, reason.message)

    def cycle(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        """Evaluate the stop reactions of the current state, in order; the first that fires stops.

        Call once per loop cycle, first thing.  In stopped, reactions whose
        ``active_in`` includes stopped (the stop commands) still run, so a new
        stop re-sends the halt and no stale stop survives into the next reset.

        Returns
        -------
        StopReason or None
            the reason of the stop done in this cycle.
        """
        state = self.state
        for reaction in self.reactions:
            if state not in reaction.active_in:
                continue
            reason = reaction.evaluate(inputs, now_s)
            if reason is not None:
                self.stop(reason)
                return reason
        return None

    # ------------------------------------------------------------------ callbacks
    def _on_enter_stopped(self, event_data) -> None:
        reason = self._pending_stop or _requested("service")
        self._do_halt(reason)  # FIRST: nothing before this can fail
        self.last_stop = reason
        source = SafetyState[event_data.transition.source].value  # transitions names states by enum name
        self._set_snapshot(reason.code, reason.message)
        self._record(
            "stop",
            reason.code,
            reason.message,
            {"source": reason.source, "from": source, "to": SafetyState.STOPPED.value},
        )

    def _on_repeated_stop(self, event_data) -> None:
        reason = self._pending_stop or _requested("service")
        self._do_halt(reason)
        self._record(
            "stop",
            reason.code,
            f"{reason.message} (already stopped: halt sent again)",
            {"source": reason.source, "from": "stopped", "to": "stopped"},
        )

    def _do_halt(self, reason: StopReason) -> None:
        self.halt_count += 1
        try:
            self._halt(reason)
            self.halt_failed = False
        except Exception as exc:  # the state is STOPPED already; a failed halt must still be known
            self.halt_failed = True
            log.exception("halt failed for stop %s", reason.code)
            self._record("fault", "halt_failed", f"halting the arm failed: {exc!r}", {"stop": reason.code})

    def _on_transition(self, event_data) -> None:
        source = SafetyState[event_data.transition.source].value
        event = event_data.event.name
        self._set_snapshot(event, f"{source} -> {self.state.value} on {event}")
        details = {
            "from": source,
            "to": self.state.value,
            "event": event,
            "role": event_data.kwargs["role"].value,
        }
        details.update(event_data.kwargs.get("detail") or {})
        self._record("transition", event, f"{source} -> {self.state.value} on {event}", details)

    def _refuse(self, event, source, code, message, role, detail) -> Outcome:
        details = {"state": source.value, "event": event.value, "role": role.value}
        details.update(detail)
        self._record("refusal", code, message, details)
        return Outcome(False, event, source, self.state, code, message)

    def _set_snapshot(self, code: str, reason: str) -> None:
        self.snapshot = SafetySnapshot(self.state, code, reason, self._clock(), self.snapshot.version + 1)
