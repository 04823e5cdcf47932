"""Targeting: the operator's selection -> plan target -> robot-frame needle sequence.

Joins the plan (rtctl.protocol.plan), the accepted registration (perception.registration)
and the needle sequence (rtctl.needle) for the service: what a ``go`` moves
to, whether it can (the supervisor's target check), and what AR shows on
seed/plan/active.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from rtctl.needle import NeedleError, NeedleSequence, plan_sequence
from rtctl.protocol.language import Command, CommandKind
from rtctl.protocol.messages import PlanActiveMessage
from rtctl.protocol.plan import Plan, PlanError, load_plan

log = logging.getLogger(__name__)


class Targeting:
    """Plan + registration of one session.

    Parameters
    ----------
    config : rtctl.config.Config
    plan : rtctl.protocol.plan.Plan or None
    registration : perception.registration.Registration or None
        plan -> robot base (mm).  Without it nothing can be targeted (arm is refused).
    """

    def __init__(self, config, plan: Plan | None, registration=None):
        self.config = config
        self.plan = plan
        self.registration = registration
        self._last_planned: tuple | None = None  # (selection, registration, sequence)

    @classmethod
    def from_files(cls, config, plan_path: str | None, registration_path: str | None) -> "Targeting":
        """Load a plan TOML and a registration JSON (``rtctl register --json`` output); errors name
        the file."""
        from perception.registration import Registration

        plan = load_plan(plan_path, config.template) if plan_path else None
        reg = None
        if registration_path:
            try:
                data = json.loads(Path(registration_path).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"registration file {registration_path}: {exc}") from None
            reg = Registration.from_dict(data)
        return cls(config, plan, reg)

    @property
    def valid(self) -> bool:
        """A plan and a proper (non-reflecting) registration are loaded."""
        return self.plan is not None and self.registration is not None and not self.registration.is_reflection

    def _target(self, selection):
        if self.plan is None:
            raise PlanError("no_plan", "no plan is loaded")
        if selection is None or selection.target is None:
            raise PlanError("nothing_selected", "no target is selected")
        cmd = Command(CommandKind.TARGET, column=selection.column, row=selection.row, depth=selection.depth)
        target = self.plan.resolve(cmd)
        off = np.asarray(getattr(selection, "jog_offset_mm", (0.0, 0.0, 0.0)), dtype=float)
        if np.any(off):  # an operator jog shifts the whole needle path (entry and target) in the plan frame
            hole = replace(target.hole, entry_mm=np.asarray(target.hole.entry_mm) + off)
            target = replace(target, hole=hole, point_mm=np.asarray(target.point_mm) + off)
        return target

    def sequence_for(self, selection, tcp_pose=None) -> NeedleSequence:
        """The checked needle sequence for ``selection`` (raises PlanError / NeedleError with a code).

        Planning takes about 0.5 ms; a go plans once in the supervisor's target check and
        starts from the same result in the same loop cycle, so the last one is kept.
        """
        cached = self._last_planned
        if cached is not None and cached[0] == selection and cached[1] is self.registration:
            return cached[2]
        seq = self._plan(selection)
        self._last_planned = (selection, self.registration, seq)
        return seq

    def _plan(self, selection) -> NeedleSequence:
        if self.registration is None:
            raise PlanError("no_registration", "no plan-to-robot registration is accepted")
        target = self._target(selection)
        seq = plan_sequence(target, self.config.template, self.config.arm, self.registration)
        ws = self.config.workspace
        for step in seq.steps:
            for point in (step.start_m, step.end_m):
                if not ws.contains(point):
                    raise PlanError(
                        "outside_workspace",
                        f"{target.name}: {step.kind.value} passes "
                        f"({', '.join(f'{v:.3f}' for v in point)}) m, outside the workspace box",
                    )
        return seq

    def check(self, selection) -> str | None:
        """None if a go towards ``selection`` is possible, else why not (the supervisor's target check)."""
        try:
            self.sequence_for(selection)
        except (PlanError, NeedleError) as exc:
            return str(exc)
        return None

    def plan_active(self, selection):
        """The seed/plan/active message of ``selection`` (None when nothing resolvable is selected)."""
        if selection is None or selection.target is None or self.plan is None:
            return None
        try:
            target = self._target(selection)
        except PlanError as exc:
            log.info("selection %s not in the plan: %s", selection.target, exc)
            return None
        pose = None
        if self.registration is not None:
            try:
                seq = self.sequence_for(selection)
                pose = [float(v) for v in seq.target_m] + [float(v) for v in seq.steps[0].rotvec]
            except (PlanError, NeedleError):
                pose = None
        return PlanActiveMessage(
            time_s=time.time(),
            hole=f"{selection.column}{selection.row}",
            depth_index=int(selection.depth),
            target_mm=[float(v) for v in target.point_mm],
            needle_axis=[float(v) for v in target.axis],
            target_pose_base=pose,
            active=bool(getattr(selection, "path_visible", True)),
        )
