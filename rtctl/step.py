"""One control step, as a pure function: the next servo target, or why there is none.

No I/O and no clock: the loop reads the arm and the correction, calls :func:`control_step`, then
writes what it returns (the shape of MoveIt Servo's ``getNextJointState``).  The trajectory advances
by one period per call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .motion import CartesianTrajectory, StepStatus, check_servo_target
from .protocol.codes import StopCode

__all__ = ["StepResult", "control_step"]


@dataclass(frozen=True, slots=True)
class StepResult:
    """``target`` (6,) m, rad to send, or None with the stop ``code`` and what was wrong (``detail``).

    ``finished``: the trajectory reached its goal with this target.
    """

    target: np.ndarray | None
    code: StopCode | None = None
    detail: str = ""
    finished: bool = False


def control_step(
    trajectory: CartesianTrajectory,
    correction_m: np.ndarray | None,
    last_target: np.ndarray | None,
    workspace,
    max_step_m: float,
) -> StepResult:
    """The trajectory's next pose plus the breathing ``correction_m`` (3,) m (None: none this cycle),
    checked against ``workspace`` (``[workspace]`` bounds) and the ``max_step_m`` jump from
    ``last_target`` before anything is sent."""
    step = trajectory.step()
    if step.status is StepStatus.ERROR:
        return StepResult(None, StopCode.TRAJECTORY_ERROR, step.detail)
    target = step.pose
    if correction_m is not None:
        target = target.copy()
        target[:3] += correction_m
    refusal = check_servo_target(target, last_target, workspace, max_step_m)
    if refusal:
        return StepResult(None, StopCode.LIMIT_VIOLATION, refusal)
    return StepResult(target, finished=step.status is StepStatus.FINISHED)
