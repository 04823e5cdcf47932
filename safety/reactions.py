"""Stop reactions: small objects evaluated every loop cycle, each testable alone.

Each reaction has ``active_in`` (the states it watches) and
``evaluate(inputs, now_s) -> StopReason | None``; the supervisor
(:meth:`safety.machine.SafetySupervisor.cycle`) runs them in order and stops
on the first that fires.  They read the loop's :class:`SupervisorInputs` and
allocate nothing unless they fire, so they cost a few attribute reads per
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

from safety.machine import SafetyState, StopReason, SupervisorInputs

if TYPE_CHECKING:  # pragma: no cover
    from rtctl.config import Config

__all__ = [
    "ArmConnectionReaction",
    "ArmSafetyStopReaction",
    "CommandStopReaction",
    "OverrunStreakReaction",
    "SafetyConsoleReaction",
    "StaleInputReaction",
    "StopLatch",
    "StopReaction",
    "StopReason",
    "default_reactions",
]

_ACTIVE = frozenset({SafetyState.IDLE, SafetyState.ARMED, SafetyState.MOVING})
_COMMANDING = frozenset({SafetyState.ARMED, SafetyState.MOVING})
_MOVING = frozenset({SafetyState.MOVING})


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
    active_in: frozenset[SafetyState] = frozenset(SafetyState)

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        return self.latch.take()


@dataclass
class ArmSafetyStopReaction:
    """Protective or emergency stop reported by the controller (it has halted the arm itself)."""

    name: str = "arm_safety_stop"
    active_in: frozenset[SafetyState] = _ACTIVE

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.emergency_stopped:
            return StopReason("emergency_stop", "the controller reports an emergency stop", "arm")
        if inputs.protective_stopped:
            return StopReason("protective_stop", "the controller reports a protective stop", "arm")
        return None


@dataclass
class ArmConnectionReaction:
    """Lost RTDE connection while armed or moving (idle needs none: arming checks it)."""

    name: str = "arm_connection"
    active_in: frozenset[SafetyState] = _COMMANDING

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if not inputs.arm_connected:
            return StopReason("arm_disconnected", "the connection to the arm controller was lost", "arm")
        return None


@dataclass
class OverrunStreakReaction:
    """``max_consecutive`` missed loop deadlines in a row while armed or moving."""

    max_consecutive: int
    name: str = "overrun_streak"
    active_in: frozenset[SafetyState] = _COMMANDING

    def __post_init__(self) -> None:
        if self.max_consecutive < 1:
            raise ValueError(f"max_consecutive must be >= 1, got {self.max_consecutive}")

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if inputs.overrun_streak >= self.max_consecutive:
            return StopReason(
                "overrun_streak",
                f"{inputs.overrun_streak} consecutive loop deadlines missed (limit {self.max_consecutive})",
                "loop",
            )
        return None


@dataclass
class AuditTrailReaction:
    """The audit log cannot be written while armed or moving: no motion without an audit trail.

    The halt comes first as for every stop; its own record may then be lost with the disk, so the
    stop also reaches the consoles on seed/safety/state, which does not go through the log.
    """

    name: str = "audit_trail"
    active_in: frozenset[SafetyState] = _COMMANDING

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if not inputs.audit_writable:
            return StopReason(
                "audit_unwritable",
                "the audit log cannot be written (disk full or unwritable): no motion without an audit trail",
                "audit",
            )
        return None


@dataclass
class SafetyConsoleReaction:
    """No safety-officer liveliness token while moving: nobody could stop the arm by hand."""

    name: str = "safety_console"
    active_in: frozenset[SafetyState] = _MOVING

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        if not inputs.safety_console_alive:
            return StopReason(
                "safety_console_lost", "the safety console left the bus while moving", "liveliness"
            )
        return None


@dataclass
class StaleInputReaction:
    """An input the motion depends on is older than ``max_age_s`` (or never came) while moving.

    ``input_name`` is a key of ``SupervisorInputs.input_times_s``
    (monotonic seconds of the last arrival).
    """

    input_name: str
    max_age_s: float
    name: str = field(default="")
    active_in: frozenset[SafetyState] = _MOVING

    def __post_init__(self) -> None:
        if not self.max_age_s > 0.0:
            raise ValueError(f"max_age_s must be > 0 s, got {self.max_age_s}")
        self.name = self.name or f"stale_{self.input_name}"

    def evaluate(self, inputs: SupervisorInputs, now_s: float) -> StopReason | None:
        t = inputs.input_times_s.get(self.input_name)
        if t is None:
            return StopReason(
                f"stale_{self.input_name}", f"{self.input_name} was never received", "staleness"
            )
        age_s = now_s - t
        if age_s > self.max_age_s:
            return StopReason(
                f"stale_{self.input_name}",
                f"{self.input_name} is {age_s * 1000:.1f} ms old (limit {self.max_age_s * 1000:.1f} ms)",
                "staleness",
            )
        return None


def default_reactions(config: "Config", latch: StopLatch) -> list[StopReaction]:
    """The stop reactions of the service, in evaluation order (the stop commands first).

    ``config.loop.max_consecutive_overruns``, ``config.safety.staleness`` and
    ``config.safety.require_safety_console`` decide which are built.
    """
    s = config.safety
    reactions: list[StopReaction] = [
        CommandStopReaction(latch),
        ArmSafetyStopReaction(),
        ArmConnectionReaction(),
        OverrunStreakReaction(config.loop.max_consecutive_overruns),
        AuditTrailReaction(),
    ]
    if s.require_safety_console:
        reactions.append(SafetyConsoleReaction())
    reactions.append(StaleInputReaction("robot_state", s.staleness.robot_state_max_age_s))
    if s.staleness.check_registration:
        reactions.append(StaleInputReaction("registration", s.staleness.registration_max_age_s))
    return reactions


def reaction_names(reactions: Iterable[StopReaction]) -> list[str]:
    """Names in evaluation order (for logs and the design note)."""
    return [r.name for r in reactions]
