"""A stand-in for :class:`rtctl.targeting.Targeting` that keeps the arm in a small box: each go moves
between two poses, for benchmarks and tests that measure the service's command path, not planning.

Given to :class:`rtctl.service.Service` in place of a plan and a registration: every go is an approach
(Ruckig at the loop's limits) from wherever the arm stands to the farther of ``home`` (the TCP pose of
the first go) and ``home + offset_m``.  A stop part-way leaves the arm between them, so hundreds of
go / stop trials stay within ``offset_m`` of where they began, and no needle ever enters a template.
"""

from __future__ import annotations

import numpy as np

from rtctl.needle import NeedleCorridor, NeedleSequence, NeedleStep, StepKind


class JogTargeting:
    """Every selection is valid; a go approaches the farther of two poses ``offset_m`` apart (m).

    A single-axis offset makes Ruckig's Cartesian move fail (see rtctl.motion): give it on all three
    axes.
    """

    plan = None
    registration = None  # no live registration is compared against (no breathing correction)
    valid = True

    def __init__(self, offset_m=(0.008, 0.005, 0.003)):
        self.offset_m = np.asarray(offset_m, dtype=float)
        if self.offset_m.shape != (3,) or not np.all(np.isfinite(self.offset_m)):
            raise ValueError(f"offset_m must be 3 finite numbers (m), got {offset_m!r}")
        self.home_pose: np.ndarray | None = None
        self.goes = 0

    def check(self, selection) -> str | None:
        """The supervisor's target check: nothing to refuse."""
        return None

    def sequence_for(self, selection, tcp_pose=None) -> NeedleSequence:
        """An approach-only sequence from ``tcp_pose`` (6,) to the farther of the two poses."""
        if tcp_pose is None:
            raise ValueError("JogTargeting needs the TCP pose of the go")
        pose = np.asarray(tcp_pose, dtype=float)
        if self.home_pose is None:
            self.home_pose = pose.copy()
        self.goes += 1
        home = self.home_pose[:3]
        away = home + self.offset_m
        goal = away if np.linalg.norm(pose[:3] - away) >= np.linalg.norm(pose[:3] - home) else home
        rotvec = self.home_pose[3:].copy()
        axis = self.offset_m / np.linalg.norm(self.offset_m)
        step = NeedleStep(StepKind.APPROACH, pose[:3].copy(), goal.copy(), rotvec)
        corridor = NeedleCorridor(goal.copy(), axis, rotvec, 0.0)
        return NeedleSequence("jog", goal.copy(), goal.copy(), corridor, (step,))

    def plan_active(self, selection):
        """No plan to show."""
        return None
