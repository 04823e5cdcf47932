"""The needle sequence for one seed target, as pure data, and the no-lateral-motion rule.

A sequence is four steps in the robot base frame (metres, UR rotation vectors):

1. ``approach``: free-space move to the standoff pose, ``standoff_mm`` before the
   hole's entry face on the needle axis, tool z along the needle (speed left to
   the control loop's Ruckig limits);
2. ``insert``: straight along the axis to the target depth at
   ``insertion_speed_mm_s``;
3. ``deposit``: pulse the applicator's digital output (a step record here; the
   arm adapter fires it through ur-rtde);
4. ``retract``: straight back along the axis to the standoff pose at
   ``retraction_speed_mm_s``.

:class:`NeedleCorridor` is the line through the hole along the needle axis.
Once the tip is past the entry face it is inside the plate or the body, and
any motion off that line, or any change of the needle's orientation (which
swings the shaft through tissue), is refused with :class:`NeedleError`
(``lateral_motion_inserted``).  The motion code checks every segment and jog
with :meth:`NeedleCorridor.check_segment` before executing it.

The breathing correction moves the patient and the corridor together: check
segments in the corrected frame (:meth:`NeedleCorridor.shifted`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from rtctl.config import ArmSettings
from rtctl.protocol.plan import SeedTarget, TemplateSettings

# orientation changes below this are numerical noise, not a swing of the shaft
ORIENTATION_TOLERANCE_RAD = 1e-4


class NeedleError(ValueError):
    """A needle motion that must not happen.  ``code`` is stable for events and audit."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


class PlanToBase(Protocol):
    """Anything that maps plan mm to base mm: :class:`perception.registration.Registration`."""

    def apply(self, points_mm) -> np.ndarray: ...

    def apply_direction(self, vectors) -> np.ndarray: ...


class StepKind(str, enum.Enum):
    APPROACH = "approach"
    INSERT = "insert"
    DEPOSIT = "deposit"
    RETRACT = "retract"


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class NeedleStep:
    """One step.  Positions are the needle tip (the TCP) in the base frame, metres.

    ``speed_m_s`` is None for the approach (the loop's Ruckig limits apply);
    ``digital_output`` and ``pulse_s`` are set for the deposit only.
    """

    kind: StepKind
    start_m: np.ndarray
    end_m: np.ndarray
    rotvec: np.ndarray
    speed_m_s: float | None = None
    digital_output: int | None = None
    pulse_s: float | None = None

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end_m - self.start_m))

    @property
    def duration_s(self) -> float | None:
        """Duration at constant speed (insert / retract), the pulse for deposit, None for approach."""
        if self.kind is StepKind.DEPOSIT:
            return self.pulse_s
        if self.speed_m_s is None:
            return None
        return self.length_m / self.speed_m_s

    @property
    def end_pose(self) -> list[float]:
        """UR pose at the end: [x, y, z] m and a rotation vector (rad)."""
        return [*map(float, self.end_m), *map(float, self.rotvec)]

    def to_dict(self) -> dict:
        return {
            "kind": self.kind.value,
            "start_m": self.start_m.tolist(),
            "end_m": self.end_m.tolist(),
            "rotvec": self.rotvec.tolist(),
            "speed_m_s": self.speed_m_s,
            "digital_output": self.digital_output,
            "pulse_s": self.pulse_s,
        }


def needle_rotvec(axis, reference=(1.0, 0.0, 0.0)) -> np.ndarray:
    """UR rotation vector of a tool frame whose z axis is ``axis`` (base frame, unit or not).

    The tool x axis is ``reference`` projected off the needle axis (any
    other reference if they are parallel): the needle is symmetric about its
    axis, so the roll only has to be fixed, not chosen.
    """
    z = np.asarray(axis, dtype=float)
    z = z / np.linalg.norm(z)
    ref = np.asarray(reference, dtype=float)
    x = ref - (ref @ z) * z
    if np.linalg.norm(x) < 1e-6:
        ref = np.array([0.0, 1.0, 0.0])
        x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Rotation.from_matrix(np.column_stack([x, y, z])).as_rotvec()


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class NeedleCorridor:
    """The needle line through a hole, base frame.

    Attributes
    ----------
    entry_m : (3,) float
        centre of the hole's entry face, m.
    axis : (3,) float
        unit insertion direction.
    rotvec : (3,) float
        the needle orientation (UR rotation vector) while inserted.
    lateral_tolerance_m : float
    """

    entry_m: np.ndarray
    axis: np.ndarray
    rotvec: np.ndarray
    lateral_tolerance_m: float

    def depth_m(self, point_m) -> float:
        """Signed distance of the tip past the entry face along the axis, m (negative: outside)."""
        return float((np.asarray(point_m, dtype=float) - self.entry_m) @ self.axis)

    def lateral_m(self, point_m) -> float:
        """Distance of the tip from the needle line, m."""
        d = np.asarray(point_m, dtype=float) - self.entry_m
        return float(np.linalg.norm(d - (d @ self.axis) * self.axis))

    def inserted(self, point_m) -> bool:
        """True once the tip is past the entry face (inside the plate or the body)."""
        return self.depth_m(point_m) > 0.0

    def check_segment(self, start_m, end_m, start_rotvec=None, end_rotvec=None) -> None:
        """Refuse a straight tip motion that leaves the needle line while inserted.

        A segment touching the inside at either end must keep both ends on the
        line (within ``lateral_tolerance_m``) and the orientation unchanged;
        a straight segment with both ends outside never enters.

        Raises
        ------
        NeedleError
            ``not_finite`` or ``lateral_motion_inserted``.
        """
        start = np.asarray(start_m, dtype=float)
        end = np.asarray(end_m, dtype=float)
        if (
            start.shape != (3,)
            or end.shape != (3,)
            or not (np.isfinite(start).all() and np.isfinite(end).all())
        ):
            raise NeedleError(
                "not_finite", f"segment ends must be finite (3,) points in m, got {start}, {end}"
            )
        if not (self.inserted(start) or self.inserted(end)):
            return
        for name, p in (("start", start), ("end", end)):
            off = self.lateral_m(p)
            if off > self.lateral_tolerance_m:
                raise NeedleError(
                    "lateral_motion_inserted",
                    f"refused: the needle is inside the template/body and the segment {name} is "
                    f"{off * 1000:.3f} mm off the needle axis "
                    f"(tolerance {self.lateral_tolerance_m * 1000:.3f} mm)",
                )
        for name, rv in (("start", start_rotvec), ("end", end_rotvec)):
            if rv is None:
                continue
            turn = (
                Rotation.from_rotvec(self.rotvec).inv() * Rotation.from_rotvec(np.asarray(rv, float))
            ).magnitude()
            if turn > ORIENTATION_TOLERANCE_RAD:
                raise NeedleError(
                    "lateral_motion_inserted",
                    f"refused: the needle is inside the template/body and the segment {name} turns it "
                    f"by {np.degrees(turn):.3f} deg off its axis",
                )

    def shifted(self, offset_m) -> "NeedleCorridor":
        """The corridor moved by a translation (breathing correction), m."""
        return NeedleCorridor(
            self.entry_m + np.asarray(offset_m, dtype=float), self.axis, self.rotvec, self.lateral_tolerance_m
        )


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class NeedleSequence:
    """Approach, insert, deposit, retract for one target, with the corridor they must keep to."""

    target_name: str
    target_m: np.ndarray
    standoff_m: np.ndarray
    corridor: NeedleCorridor
    steps: tuple[NeedleStep, ...] = field(default=())

    def step(self, kind: StepKind) -> NeedleStep:
        return next(s for s in self.steps if s.kind is kind)

    def to_dict(self) -> dict:
        return {
            "target": self.target_name,
            "target_m": self.target_m.tolist(),
            "standoff_m": self.standoff_m.tolist(),
            "steps": [s.to_dict() for s in self.steps],
        }


def check_sequence(sequence: NeedleSequence) -> None:
    """Check every motion step of ``sequence`` against its corridor (raises :class:`NeedleError`)."""
    for s in sequence.steps:
        sequence.corridor.check_segment(s.start_m, s.end_m, s.rotvec, s.rotvec)


def plan_sequence(
    target: SeedTarget,
    template: TemplateSettings,
    arm: ArmSettings,
    plan_to_base: PlanToBase | None = None,
    start_m=None,
    reference_x=(1.0, 0.0, 0.0),
) -> NeedleSequence:
    """Build and check the needle sequence for a resolved target.

    Parameters
    ----------
    target : SeedTarget
        plan frame (mm).
    template : TemplateSettings
        standoff, speeds, lateral tolerance.
    arm : ArmSettings
        the applicator's digital output and pulse length.
    plan_to_base : PlanToBase, optional
        the accepted registration; None when plan frame = base frame (tests).
    start_m : (3,) float, optional
        current tip position, m; the approach starts here (default: the standoff point).
    reference_x : (3,) float
        base-frame direction that fixes the tool roll about the needle.

    Raises
    ------
    NeedleError
        ``reflected_registration`` when the transform mirrors space, or a
        corridor violation (which would be a bug here).
    """
    if plan_to_base is not None and getattr(plan_to_base, "is_reflection", False):
        raise NeedleError(
            "reflected_registration", "the registration is a reflection (det -1): refusing to plan"
        )
    if plan_to_base is None:
        entry_mm, target_mm, axis = target.entry_mm, target.point_mm, target.axis
    else:
        entry_mm = plan_to_base.apply(target.entry_mm)
        target_mm = plan_to_base.apply(target.point_mm)
        axis = plan_to_base.apply_direction(target.axis)
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    entry_m = np.asarray(entry_mm, dtype=float) / 1000.0
    target_m = np.asarray(target_mm, dtype=float) / 1000.0
    standoff_m = entry_m - template.standoff_mm / 1000.0 * axis
    rotvec = needle_rotvec(axis, reference_x)
    corridor = NeedleCorridor(entry_m, axis, rotvec, template.lateral_tolerance_mm / 1000.0)
    start = standoff_m if start_m is None else np.asarray(start_m, dtype=float)
    steps = (
        NeedleStep(StepKind.APPROACH, start, standoff_m, rotvec),
        NeedleStep(StepKind.INSERT, standoff_m, target_m, rotvec, template.insertion_speed_mm_s / 1000.0),
        NeedleStep(
            StepKind.DEPOSIT,
            target_m,
            target_m,
            rotvec,
            digital_output=arm.deposit_digital_output,
            pulse_s=arm.deposit_pulse_s,
        ),
        NeedleStep(StepKind.RETRACT, target_m, standoff_m, rotvec, template.retraction_speed_mm_s / 1000.0),
    )
    sequence = NeedleSequence(target.name, target_m, standoff_m, corridor, steps)
    if corridor.inserted(start):
        raise NeedleError(
            "start_inserted",
            "the tip is already past the entry face: retract along the needle before approaching",
        )
    check_sequence(sequence)
    return sequence
