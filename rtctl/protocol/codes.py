"""Stop codes and their sentences: the one table the loop, the supervisor, the audit log and seed/events use.

Shaped like MoveIt Servo's status codes (an enum plus a code -> sentence map).  Each entry also says
who raises the stop (``source``) and, for the conditions evaluated every cycle by the stop reactions
(``safety/reactions.py``), in which safety states they are checked (``checked_in``): the policy in
idle is decided here, once.

A stop's message is :func:`stop_message`: the sentence, then what was measured when there is a detail
("the controller's state stream froze or is delayed: arm state is 120 ms old (limit 100 ms)").
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["STOP_CODES", "StopCode", "StopCodeInfo", "stop_message"]

# safety state names (safety.machine.SafetyState values; the floor imports no project module)
_ALL = frozenset({"idle", "armed", "moving", "stopped"})
_NOT_STOPPED = frozenset({"idle", "armed", "moving"})
_COMMANDING = frozenset({"armed", "moving"})
_MOVING = frozenset({"moving"})
_NEVER: frozenset[str] = frozenset()  # raised where it happens (the loop's write, a command), not polled


class StopCode(str, enum.Enum):
    """Why the arm was stopped; the value is the code on the bus and in the audit log."""

    # a person asked
    STOP_COMMAND = "stop_command"  # safety officer, operator console or voice "stop" (latched by the gateway)
    STOP_REQUESTED = "stop_requested"  # a stop event given to the state machine directly
    OPERATOR_STOP = "operator_stop"  # the scripted demo's operator stop
    # the controller
    EMERGENCY_STOP = "emergency_stop"
    PROTECTIVE_STOP = "protective_stop"
    ARM_DISCONNECTED = "arm_disconnected"
    SCRIPT_NOT_RUNNING = "script_not_running"
    ARM_STATE_STALE = "arm_state_stale"
    ARM_NOT_READY = "arm_not_ready"
    # the loop and the machine it runs on
    LOOP_STARVED = "loop_starved"
    OVERRUN_STREAK = "overrun_streak"
    HOOK_FAILED = "hook_failed"
    # the write the loop was about to make
    TRAJECTORY_ERROR = "trajectory_error"
    LIMIT_VIOLATION = "limit_violation"
    CORRECTION_FAILED = "correction_failed"
    PLANNING_FAILED = "planning_failed"
    # the inputs and the people watching
    STALE_REGISTRATION = "stale_registration"
    SAFETY_CONSOLE_LOST = "safety_console_lost"
    AUDIT_UNWRITABLE = "audit_unwritable"
    # the service's own life
    SERVICE_SHUTDOWN = "service_shutdown"
    UNCLEAN_RESTART = "unclean_restart"


@dataclass(frozen=True, slots=True)
class StopCodeInfo:
    """The sentence of a stop code, who raises it, and the safety states its reaction is checked in."""

    sentence: str
    source: str
    checked_in: frozenset[str] = _NEVER


STOP_CODES: dict[StopCode, StopCodeInfo] = {
    StopCode.STOP_COMMAND: StopCodeInfo("a stop was commanded", "command", _ALL),
    StopCode.STOP_REQUESTED: StopCodeInfo("stop requested", "service"),
    StopCode.OPERATOR_STOP: StopCodeInfo("the operator stopped the motion", "operator"),
    # an arm fault stops in idle too: a controller that is not commandable needs the safety officer's
    # reset before anyone arms again
    StopCode.EMERGENCY_STOP: StopCodeInfo("the controller reports an emergency stop", "arm", _NOT_STOPPED),
    StopCode.PROTECTIVE_STOP: StopCodeInfo("the controller reports a protective stop", "arm", _NOT_STOPPED),
    StopCode.ARM_DISCONNECTED: StopCodeInfo(
        "the connection to the arm controller was lost", "arm", _NOT_STOPPED
    ),
    StopCode.SCRIPT_NOT_RUNNING: StopCodeInfo(
        "the RTDE control script stopped running on the controller", "arm", _NOT_STOPPED
    ),
    StopCode.ARM_STATE_STALE: StopCodeInfo(
        "the controller's state stream froze or is delayed", "arm", _NOT_STOPPED
    ),
    StopCode.ARM_NOT_READY: StopCodeInfo("the arm is not ready after the reset", "arm"),
    # only while the loop streams servo targets (armed and holding, or moving): then nothing watched
    # the motion for as long as the loop was held off its CPU
    StopCode.LOOP_STARVED: StopCodeInfo(
        "the control loop was held off its CPU longer than the arm-state age limit", "loop", _COMMANDING
    ),
    StopCode.OVERRUN_STREAK: StopCodeInfo(
        "consecutive control cycles missed their deadline", "loop", _NOT_STOPPED
    ),
    StopCode.HOOK_FAILED: StopCodeInfo("a supervisor hook raised; stopping to be safe", "loop"),
    StopCode.TRAJECTORY_ERROR: StopCodeInfo("the trajectory generator failed", "loop"),
    StopCode.LIMIT_VIOLATION: StopCodeInfo("the next servo target was refused by the limit check", "loop"),
    StopCode.CORRECTION_FAILED: StopCodeInfo("the breathing correction failed", "loop"),
    StopCode.PLANNING_FAILED: StopCodeInfo("could not start the needle sequence", "service"),
    StopCode.STALE_REGISTRATION: StopCodeInfo(
        "the live registration is late while moving", "staleness", _MOVING
    ),
    StopCode.SAFETY_CONSOLE_LOST: StopCodeInfo(
        "the safety console left the bus while moving", "liveliness", _MOVING
    ),
    StopCode.AUDIT_UNWRITABLE: StopCodeInfo(
        "the audit log cannot be written (disk full or unwritable): no motion without an audit trail",
        "audit",
        _COMMANDING,
    ),
    StopCode.SERVICE_SHUTDOWN: StopCodeInfo("the service is shutting down", "service"),
    StopCode.UNCLEAN_RESTART: StopCodeInfo(
        "the service restarted after ending without a clean shutdown", "service"
    ),
}


def stop_message(code: StopCode, detail: str = "") -> str:
    """The sentence of ``code``, followed by ``detail`` (what was measured) when there is one."""
    sentence = STOP_CODES[code].sentence
    return f"{sentence}: {detail}" if detail else sentence
