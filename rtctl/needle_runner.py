"""Runs a needle sequence on the control loop: approach, insert, deposit, retract.

Loop thread only.  Each motion step is one Ruckig move (insertion and
retraction at their configured speeds); the deposit is a digital-output pulse
and the runner waits for it to end before retracting.  The sequence was
checked against its corridor when it was planned (no lateral motion while the
needle is inside the template); the runner only moves along those segments.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from rtctl.needle import NeedleSequence, StepKind

log = logging.getLogger(__name__)


class NeedleRunner:
    """Step through a :class:`~rtctl.needle.NeedleSequence` on a :class:`~rtctl.loop.ControlLoop`.

    Parameters
    ----------
    loop : ControlLoop
    on_done : callable() -> None
        the whole sequence finished (the service reports ``arrived``).
    on_step : callable(StepKind) -> None, optional
        each step started (telemetry, audit).
    """

    def __init__(self, loop, on_done: Callable[[], None], on_step: Callable[[StepKind], None] | None = None):
        self.loop = loop
        self.on_done = on_done
        self.on_step = on_step
        self.sequence: NeedleSequence | None = None
        self.index = -1
        self.deposits = 0

    @property
    def running(self) -> bool:
        return self.sequence is not None

    @property
    def step_kind(self) -> StepKind | None:
        if self.sequence is None or self.index < 0:
            return None
        return self.sequence.steps[self.index].kind

    def start(self, sequence: NeedleSequence) -> None:
        """Begin with the approach (the loop must not be halted)."""
        self.sequence = sequence
        self.index = -1
        self._next()

    def abort(self) -> None:
        """Forget the sequence (after a stop: the loop already halted the arm)."""
        if self.sequence is not None:
            log.info("needle sequence %s aborted at %s", self.sequence.target_name, self.step_kind)
        self.sequence = None
        self.index = -1

    def _next(self) -> None:
        seq = self.sequence
        if seq is None:
            return
        self.index += 1
        if self.index >= len(seq.steps):
            log.info("needle sequence %s done", seq.target_name)
            self.sequence = None
            self.index = -1
            self.on_done()
            return
        step = seq.steps[self.index]
        if self.on_step is not None:
            self.on_step(step.kind)
        if step.kind is StepKind.DEPOSIT:
            self.loop.pulse_output(step.digital_output, step.pulse_s)
            self.deposits += 1
            return
        self.loop.move_to(step.end_pose, step.speed_m_s)

    def on_motion_finished(self) -> None:
        """The loop finished a motion: the next step (the loop's ``motion_finished``)."""
        if self.sequence is not None and self.step_kind is not StepKind.DEPOSIT:
            self._next()

    def cycle(self) -> None:
        """Per cycle: a deposit step ends when its pulse is over."""
        if self.sequence is not None and self.step_kind is StepKind.DEPOSIT and not self.loop.pulses_pending:
            self._next()
