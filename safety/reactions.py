"""Every stop condition of the service: small objects evaluated once per loop cycle, each testable alone.

Each reaction has ``active_in`` (the states it watches, from the stop-code table
:data:`rtctl.protocol.codes.STOP_CODES`) and ``evaluate(inputs, now_s) -> StopReason | None``.  With a
safety supervisor, :meth:`safety.machine.SafetySupervisor.cycle` runs :func:`default_reactions` in
order and stops on the first that fires; a loop without one (teach mode, the scripted demo, the loop
benchmark) is given :class:`ArmReactions`, the arm's and the loop's own conditions.  The control loop
itself keeps only the halts that concern the write it is about to make (a failed read, a trajectory
error, a refused target, a raising hook).

They read :class:`SupervisorInputs` (filled from the arm reading and the loop's measurements by
:func:`read_arm_inputs`) and allocate nothing unless they fire, so they cost a few attribute reads per
cycle.

The stop commands (safety officer, operator console, voice) arrive on Zenoh
threads: the gateway puts them into a :class:`StopLatch` (a deque: append
and popleft are atomic, no lock), and :class:`CommandStopReaction`, the first
reaction, drains it at the top of the next cycle.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from rtctl.protocol.codes import STOP_CODES, StopCode, stop_message
from safety.machine import SafetyState, StopReason, SupervisorInputs

if TYPE_CHECKING:  # pragma: no cover
    from rtctl.config import Config

__all__ = [
    "ArmConnectionReaction",
    "ArmReactions",
    "ArmSafetyStopReaction",
    "ArmScriptReaction",
    "ArmStateAgeReaction",
    "AuditTrailReaction",
    "CommandStopReaction",
    "LoopStarvedReaction",
    "OverrunStreakReaction",
    "SafetyConsoleReaction",
    "StaleInputReaction",
    "StopLatch",
    "StopReaction",
    "StopReason",
    "arm_reactions",
    "default_reactions",
    "read_arm_inputs",
]


def _states(code: StopCode) -> frozenset[SafetyState]:
    """The safety states the reaction of ``code`` is checked in, from the stop-code table."""
    return frozenset(SafetyState(s) for s in STOP_CODES[code].checked_in)


def _reason(code: StopCode, detail: str = "") -> StopReason:
    return StopReason(code.value, stop_message(code, detail), STOP_CODES[code].source)


class StopReaction(Protocol):
    name: str
    active_in: frozenset[SafetyState]

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None: ...


class StopLatch:
    """Stop requests handed from any thread to the loop, without locks.

    ``request`` may be called from Zenoh callback threads; ``take`` only from
    the loop.  ``on_request`` (optional) is called on the requesting thread
    right away: pass the loop's own stop flag so the halt does not wait for
    the supervisor's turn in the cycle.  A burst of stops between two cycles becomes one stop (the
    first reason) plus a count of the others.
    """

    def __init__(self, on_request: Callable[[StopReason], None] | None = None) -> None:
        self._pending: collections.deque[StopReason] = collections.deque()
        self.extra_taken = 0
        # e.g. the control loop's own stop flag, raised on the requesting thread (lock-free, checked first)
        self.on_request = on_request

    def request(self, reason: StopReason) -> None:
        self._pending.append(reason)
        if self.on_request is not None:
            self.on_request(reason)
            # hand the interpreter over now: the woken loop thread needs it to send servoStop, and the
            # requesting (Zenoh callback) thread would otherwise keep it for its audit record, up to the
            # switch interval (0.5 ms)
            time.sleep(0)

    def __bool__(self) -> bool:
        return bool(self._pending)

    def take(self) -> StopReason | None:
        """The first pending stop (others of the same burst are dropped and counted), or None."""
        if not self._pending:
            return None
        first = self._pending.popleft()
        while self._pending:
            self._pending.popleft()
            self.extra_taken += 1
        return first


@dataclass
class CommandStopReaction:
    """Safety-officer stop, console or voice "stop": whatever the gateway latched. Active in every state."""

    latch: StopLatch
    name: str = "command_stop"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.STOP_COMMAND))

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        return self.latch.take()


@dataclass
class LoopStarvedReaction:
    """The loop was held off its CPU (asleep or mid-cycle) for longer than any input may be old while it
    streamed servo targets: for that long nothing watched the motion, so it does not go on as if nothing
    happened."""

    max_gap_s: float
    name: str = "loop_starved"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.LOOP_STARVED))

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.loop_halted:  # a halted loop commands nothing; the arm is restored before it resumes
            return None
        if inputs.streaming and inputs.cycle_gap_s > self.max_gap_s:
            return _reason(
                StopCode.LOOP_STARVED,
                f"it ran {inputs.cycle_gap_s * 1000:.0f} ms after its previous cycle "
                f"(limit {self.max_gap_s * 1000:.0f} ms)",
            )
        return None


@dataclass
class ArmStateAgeReaction:
    """The arm state is older than ``max_age_s`` (a frozen or delayed controller stream).

    A cycle that itself woke late (the whole process descheduled: 26-45 ms seen for SCHED_FIFO threads
    on the shared VM, 100 ms at worst) reads the state before the receive side has drained the packages
    that arrived meanwhile: its age is the loop's own stall, not the stream's.  The verdict is then left
    to the next cycle, once (at most one period later).  ``stale_cause`` (optional, the arm's) names the
    step that was late in the sentence.
    """

    max_age_s: float
    period_s: float
    stale_cause: Callable[[], str] | None = None
    name: str = "arm_state_age"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.ARM_STATE_STALE))
    # stale verdicts left to the next cycle because the cycle itself was late
    deferrals: int = field(default=0, init=False)
    _deferred: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.max_age_s > 0.0:
            raise ValueError(f"max_age_s must be > 0 s, got {self.max_age_s}")

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.loop_halted:  # a halted loop commands nothing; the arm is restored before it resumes
            self._deferred = False
            return None
        age_s = inputs.state_age_s
        if age_s <= self.max_age_s:
            self._deferred = False
            return None
        if inputs.cycle_late_s > self.period_s and not self._deferred:
            self._deferred = True
            self.deferrals += 1
            return None
        self._deferred = False
        where = self.stale_cause() if self.stale_cause is not None else ""
        detail = f"arm state is {age_s * 1000:.0f} ms old (limit {self.max_age_s * 1000:.0f} ms)"
        return _reason(StopCode.ARM_STATE_STALE, detail + (f"; {where}" if where else ""))


@dataclass
class ArmConnectionReaction:
    """Lost RTDE connection to the controller."""

    name: str = "arm_connection"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.ARM_DISCONNECTED))

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.loop_halted:  # a halted loop commands nothing; the arm is restored before it resumes
            return None
        if not inputs.arm_connected:
            return _reason(StopCode.ARM_DISCONNECTED)
        return None


@dataclass
class ArmSafetyStopReaction:
    """Protective or emergency stop reported by the controller (it has halted the arm itself)."""

    name: str = "arm_safety_stop"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.PROTECTIVE_STOP))

    def __post_init__(self) -> None:
        # one reaction for both: the table must not give them different policies
        if _states(StopCode.EMERGENCY_STOP) != self.active_in:
            raise ValueError("emergency_stop and protective_stop must be checked in the same states")

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.loop_halted:  # a halted loop commands nothing; the arm is restored before it resumes
            return None
        if inputs.emergency_stopped:
            return _reason(StopCode.EMERGENCY_STOP)
        if inputs.protective_stopped:
            return _reason(StopCode.PROTECTIVE_STOP)
        return None


@dataclass
class ArmScriptReaction:
    """The RTDE control script is not running on a connected controller (servo commands go nowhere)."""

    name: str = "arm_script"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.SCRIPT_NOT_RUNNING))

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.loop_halted:  # a halted loop commands nothing; the arm is restored before it resumes
            return None
        if not inputs.arm_running:
            return _reason(StopCode.SCRIPT_NOT_RUNNING)
        return None


@dataclass
class OverrunStreakReaction:
    """``max_consecutive`` missed loop deadlines in a row."""

    max_consecutive: int
    name: str = "overrun_streak"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.OVERRUN_STREAK))

    def __post_init__(self) -> None:
        if self.max_consecutive < 1:
            raise ValueError(f"max_consecutive must be >= 1, got {self.max_consecutive}")

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.loop_halted:  # a halted loop commands nothing; the arm is restored before it resumes
            return None
        if inputs.overrun_streak >= self.max_consecutive:
            return _reason(
                StopCode.OVERRUN_STREAK, f"{inputs.overrun_streak} in a row (limit {self.max_consecutive})"
            )
        return None


@dataclass
class AuditTrailReaction:
    """The audit log cannot be written while armed or moving: no motion without an audit trail.

    The halt comes first as for every stop; its own record may then be lost with the disk, so the
    stop also reaches the consoles on seed/safety/state, which does not go through the log.
    """

    name: str = "audit_trail"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.AUDIT_UNWRITABLE))

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if not inputs.audit_writable:
            return _reason(StopCode.AUDIT_UNWRITABLE)
        return None


@dataclass
class SafetyConsoleReaction:
    """No safety-officer liveliness token while moving: nobody could stop the arm by hand."""

    name: str = "safety_console"
    active_in: frozenset[SafetyState] = field(default_factory=lambda: _states(StopCode.SAFETY_CONSOLE_LOST))

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if not inputs.safety_console_alive:
            return _reason(StopCode.SAFETY_CONSOLE_LOST)
        return None


@dataclass
class StaleInputReaction:
    """An input the motion depends on is older than ``max_age_s`` (or never came) while moving.

    ``input_name`` is a key of ``SupervisorInputs.input_times_s`` (monotonic seconds of the last
    arrival); ``code`` is its stop code.
    """

    input_name: str
    max_age_s: float
    code: StopCode = StopCode.STALE_REGISTRATION
    name: str = field(default="")
    active_in: frozenset[SafetyState] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        if not self.max_age_s > 0.0:
            raise ValueError(f"max_age_s must be > 0 s, got {self.max_age_s}")
        self.name = self.name or f"stale_{self.input_name}"
        self.active_in = self.active_in or _states(self.code)

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        t = inputs.input_times_s.get(self.input_name)
        if t is None:
            return _reason(self.code, f"{self.input_name} was never received")
        age_s = now_s - t
        if age_s > self.max_age_s:
            return _reason(
                self.code,
                f"{self.input_name} is {age_s * 1000:.1f} ms old (limit {self.max_age_s * 1000:.1f} ms)",
            )
        return None


def read_arm_inputs(inputs: SupervisorInputs, arm_state, loop) -> None:
    """Copy one arm reading and the loop's own measurements into ``inputs`` (loop thread, in place).

    ``arm_state`` is an ``rtctl.arm.ArmState``; ``loop`` a ``rtctl.loop.ControlLoop`` (its
    ``state_age_s``, ``cycle_late_s``, ``cycle_gap_s``, ``active``, ``halted`` and overrun streak,
    measured this cycle before the hooks run).
    """
    inputs.arm_connected = bool(arm_state.connected)
    inputs.arm_running = bool(arm_state.program_running)
    inputs.protective_stopped = bool(arm_state.protective_stopped)
    inputs.emergency_stopped = bool(arm_state.emergency_stopped)
    inputs.overrun_streak = int(loop.pacer.stats.consecutive_overruns)
    inputs.state_age_s = float(loop.state_age_s)
    inputs.cycle_late_s = float(loop.cycle_late_s)
    inputs.cycle_gap_s = float(loop.cycle_gap_s)
    inputs.streaming = bool(loop.active)
    inputs.loop_halted = bool(loop.halted)


def arm_reactions(
    max_state_age_s: float,
    max_consecutive_overruns: int,
    period_s: float,
    stale_cause: Callable[[], str] | None = None,
) -> list[StopReaction]:
    """The arm's and the loop's stop conditions, in evaluation order.

    ``max_state_age_s`` is ``[loop] max_state_age_s`` (the one arm-state age limit, also the longest
    gap between two cycles while streaming); ``period_s`` the loop period.
    """
    return [
        LoopStarvedReaction(max_state_age_s),
        ArmStateAgeReaction(max_state_age_s, period_s, stale_cause),
        ArmConnectionReaction(),
        ArmSafetyStopReaction(),
        ArmScriptReaction(),
        OverrunStreakReaction(max_consecutive_overruns),
    ]


def default_reactions(
    config: "Config", latch: StopLatch, stale_cause: Callable[[], str] | None = None
) -> list[StopReaction]:
    """The stop reactions of the service, in evaluation order (the stop commands first).

    ``config.loop`` (state age, overrun streak, rate), ``config.safety.staleness`` and
    ``config.safety.require_safety_console`` decide which are built.
    """
    s, lp = config.safety, config.loop
    reactions: list[StopReaction] = [CommandStopReaction(latch)]
    reactions += arm_reactions(lp.max_state_age_s, lp.max_consecutive_overruns, 1.0 / lp.rate_hz, stale_cause)
    reactions.append(AuditTrailReaction())
    if s.require_safety_console:
        reactions.append(SafetyConsoleReaction())
    if s.staleness.check_registration:
        reactions.append(StaleInputReaction("registration", s.staleness.registration_max_age_s))
    return reactions


def first_stop(
    reactions: Iterable[StopReaction], state: SafetyState, inputs: SupervisorInputs, now_s: float
) -> StopReason | None:
    """Evaluate the reactions watching ``state``, in order; the first stop reason, or None."""
    for reaction in reactions:
        if state in reaction.active_in:
            reason = reaction.evaluate(inputs, now_s)
            if reason is not None:
                return reason
    return None


class ArmReactions:
    """The arm's stop reactions as a loop hook, for a loop that runs without a safety supervisor
    (teach mode, the scripted demo, the loop benchmark): a stop halts the loop in the same cycle.

    Checked as moving while the loop streams servo targets, as idle otherwise.
    """

    def __init__(self, reactions: list[StopReaction]) -> None:
        self.reactions = reactions
        self.inputs = SupervisorInputs()

    @classmethod
    def for_loop(cls, loop_settings, stale_cause: Callable[[], str] | None = None) -> "ArmReactions":
        """From ``[loop]`` (``max_state_age_s``, ``max_consecutive_overruns``, ``rate_hz``)."""
        return cls(
            arm_reactions(
                loop_settings.max_state_age_s,
                loop_settings.max_consecutive_overruns,
                1.0 / loop_settings.rate_hz,
                stale_cause,
            )
        )

    def __call__(self, loop, arm_state, now_s: float) -> None:
        if loop.halted:
            return
        read_arm_inputs(self.inputs, arm_state, loop)
        state = SafetyState.MOVING if loop.active else SafetyState.IDLE
        reason = first_stop(self.reactions, state, self.inputs, now_s)
        if reason is not None:
            loop.request_stop(reason.code, reason.message)


def reaction_names(reactions: Iterable[StopReaction]) -> list[str]:
    """Names in evaluation order (for logs and the design note)."""
    return [r.name for r in reactions]
