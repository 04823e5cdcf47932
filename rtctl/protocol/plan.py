"""The guide plate (template) and the implant plan, in the plan frame (mm).

The template is a plate of holes on a square grid (``[template]`` in the
config): hole ``"AA"`` is column A, row A, at ``origin_mm`` on the entry face;
column B is one ``hole_pitch_mm`` along ``column_direction``, row B one pitch
along ``row_direction``.  Needles go through the plate along
``needle_direction``.

A plan file (TOML, validated with pydantic) lists needle paths by hole and,
per path, the seed targets by depth along the needle from the entry face::

    name = "demo"
    [[paths]]
    hole = "FG"
    depths_mm = [45.0, 50.0, 55.0]     # targets FG1, FG2, FG3

A parsed target command (:class:`rtctl.protocol.language.Command`, e.g. "FG2")
resolves to a :class:`SeedTarget`: the plan-frame target point, the entry
point on the plate and the needle axis.  Unknown holes and depths are refused
with :class:`PlanError` (a reason code and a sentence).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rtctl.protocol.language import Command, CommandKind
from rtctl.protocol.section import Section


class TemplateSettings(Section):
    """The guide plate (template): a grid of holes named by column and row letters."""

    n_columns: int = Field(13, ge=1, le=26)
    n_rows: int = Field(13, ge=1, le=26)
    n_depths: int = Field(9, ge=1, le=20)  # seed targets per needle path, indices 1..n
    hole_pitch_mm: float = Field(5.0, gt=0.0, le=20.0)
    # pose of the plate in the plan frame: hole AA's centre on the entry face, and unit
    # directions of increasing column, increasing row and of needle insertion (perpendicular to the plate)
    origin_mm: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0], min_length=3, max_length=3)
    column_direction: list[float] = Field(default_factory=lambda: [1.0, 0.0, 0.0], min_length=3, max_length=3)
    row_direction: list[float] = Field(default_factory=lambda: [0.0, 1.0, 0.0], min_length=3, max_length=3)
    needle_direction: list[float] = Field(default_factory=lambda: [0.0, 0.0, 1.0], min_length=3, max_length=3)
    thickness_mm: float = Field(20.0, gt=0.0, le=60.0)  # the needle is inside the plate past the entry face
    max_target_depth_mm: float = Field(250.0, gt=0.0, le=400.0)  # deepest target a plan may name
    standoff_mm: float = Field(10.0, ge=1.0, le=100.0)  # approach pose this far before the entry face
    insertion_speed_mm_s: float = Field(5.0, ge=0.5, le=50.0)
    retraction_speed_mm_s: float = Field(10.0, ge=0.5, le=50.0)
    lateral_tolerance_mm: float = Field(0.1, ge=0.01, le=2.0)  # off-axis motion refused while inserted

    @model_validator(mode="after")
    def _plate_pose(self) -> "TemplateSettings":
        names = ("origin_mm", "column_direction", "row_direction", "needle_direction")
        for name in names:
            vec = getattr(self, name)
            if not all(math.isfinite(v) and abs(v) <= 1e4 for v in vec):
                raise ValueError(f"{name} must be 3 finite numbers within +-1e4, got {vec}")
        units = {}
        for name in names[1:]:
            vec = getattr(self, name)
            norm = math.sqrt(sum(v * v for v in vec))
            if norm < 1e-9:
                raise ValueError(f"{name} must be a non-zero direction, got {vec}")
            units[name] = [v / norm for v in vec]
        pairs = (
            ("column_direction", "row_direction"),
            ("column_direction", "needle_direction"),
            ("row_direction", "needle_direction"),
        )
        for a, b in pairs:
            cos = abs(sum(x * y for x, y in zip(units[a], units[b], strict=True)))
            if cos > 1e-3:
                raise ValueError(f"{a} and {b} must be perpendicular (|cos| = {cos:.4f} > 0.001)")
        return self


FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class PlanError(ValueError):
    """A plan or target that cannot be used.  ``code`` is stable for events and audit."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


def _unit(vec) -> np.ndarray:
    v = np.asarray(vec, dtype=float)
    return v / np.linalg.norm(v)


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class TemplateHole:
    """One hole of the plate: its name letters and the centre of its entry face (plan frame, mm)."""

    column: str
    row: str
    entry_mm: np.ndarray

    @property
    def name(self) -> str:
        return f"{self.column}{self.row}"


class Template:
    """Guide-plate geometry from ``[template]``.

    Parameters
    ----------
    settings : TemplateSettings
    """

    def __init__(self, settings: TemplateSettings):
        self.settings = settings
        self.columns = [chr(ord("A") + i) for i in range(settings.n_columns)]
        self.rows = [chr(ord("A") + i) for i in range(settings.n_rows)]
        self.origin_mm = np.asarray(settings.origin_mm, dtype=float)
        self.column_direction = _unit(settings.column_direction)
        self.row_direction = _unit(settings.row_direction)
        self.needle_axis = _unit(settings.needle_direction)  # unit, plan frame
        self.pitch_mm = settings.hole_pitch_mm
        self.thickness_mm = settings.thickness_mm

    def hole(self, column: str, row: str) -> TemplateHole:
        """The hole at ``column``, ``row`` (letters).

        Raises
        ------
        PlanError
            ``hole_not_on_template``.
        """
        if column not in self.columns or row not in self.rows:
            raise PlanError(
                "hole_not_on_template",
                f"hole {column}{row} is not on the template (columns A..{self.columns[-1]}, "
                f"rows A..{self.rows[-1]})",
            )
        i, j = self.columns.index(column), self.rows.index(row)
        entry = self.origin_mm + self.pitch_mm * (i * self.column_direction + j * self.row_direction)
        return TemplateHole(column, row, entry)

    def hole_named(self, name: str) -> TemplateHole:
        """The hole called ``name`` ("AA")."""
        if not isinstance(name, str) or len(name) != 2 or not name.isalpha():
            raise PlanError("bad_hole_name", f"a hole is named by two letters, column then row, got {name!r}")
        return self.hole(name[0].upper(), name[1].upper())

    def holes(self) -> list[TemplateHole]:
        """Every hole, column-major."""
        return [self.hole(c, r) for c in self.columns for r in self.rows]


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class SeedTarget:
    """A resolved seed target in the plan frame.

    Attributes
    ----------
    hole : TemplateHole
    depth_index : int
        1-based index along the path.
    depth_mm : float
        distance from the entry face along the needle axis, mm.
    point_mm : (3,) float
        the target, plan frame, mm.
    axis : (3,) float
        unit needle direction (insertion), plan frame.
    """

    hole: TemplateHole
    depth_index: int
    depth_mm: float
    point_mm: np.ndarray
    axis: np.ndarray

    @property
    def name(self) -> str:
        """The command that names this target ("AA3")."""
        return f"{self.hole.name}{self.depth_index}"

    @property
    def entry_mm(self) -> np.ndarray:
        return self.hole.entry_mm


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class NeedlePath:
    """A planned needle path: a hole and its targets' depths (mm, increasing)."""

    hole: TemplateHole
    depths_mm: tuple[float, ...]
    axis: np.ndarray

    def target(self, depth_index: int) -> SeedTarget:
        if not 1 <= depth_index <= len(self.depths_mm):
            raise PlanError(
                "depth_not_planned",
                f"path {self.hole.name} has targets 1..{len(self.depths_mm)}, not {depth_index}",
            )
        depth = self.depths_mm[depth_index - 1]
        return SeedTarget(self.hole, depth_index, depth, self.hole.entry_mm + depth * self.axis, self.axis)


# ---------------------------------------------------------------- the file schema
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NeedlePathSpec(_Strict):
    hole: str = Field(pattern=r"^[A-Za-z]{2}$")
    depths_mm: list[FiniteFloat] = Field(min_length=1, max_length=20)
    note: str = Field("", max_length=200)


class PlanFile(_Strict):
    """What a plan file may contain."""

    name: str = Field(min_length=1, max_length=100)
    description: str = Field("", max_length=2000)
    paths: list[NeedlePathSpec] = Field(min_length=1, max_length=26 * 26)


class Plan:
    """Needle paths by hole, checked against a template.

    Parameters
    ----------
    spec : PlanFile
    template : Template

    Raises
    ------
    PlanError
        ``invalid_plan`` naming every problem (hole off the template, repeated
        hole, more targets than ``n_depths``, depths not increasing, inside the
        plate or deeper than ``max_target_depth_mm``).
    """

    def __init__(self, spec: PlanFile, template: Template):
        self.name = spec.name
        self.description = spec.description
        self.template = template
        problems: list[str] = []
        paths: dict[str, NeedlePath] = {}
        t = template.settings
        for k, p in enumerate(spec.paths):
            where = f"paths[{k}] (hole {p.hole.upper()})"
            try:
                hole = template.hole_named(p.hole)
            except PlanError as exc:
                problems.append(f"{where}: {exc}")
                continue
            if hole.name in paths:
                problems.append(f"{where}: hole {hole.name} is planned twice")
            if len(p.depths_mm) > t.n_depths:
                problems.append(
                    f"{where}: {len(p.depths_mm)} targets but the language names only 1..{t.n_depths}"
                )
            d = p.depths_mm
            if any(b <= a for a, b in zip(d, d[1:], strict=False)):
                problems.append(f"{where}: depths_mm must increase along the path, got {d}")
            if d[0] <= t.thickness_mm:
                problems.append(f"{where}: depth {d[0]} mm is inside the {t.thickness_mm} mm plate")
            if d[-1] > t.max_target_depth_mm:
                problems.append(
                    f"{where}: depth {d[-1]} mm exceeds max_target_depth_mm {t.max_target_depth_mm}"
                )
            paths[hole.name] = NeedlePath(hole, tuple(float(x) for x in d), template.needle_axis)
        if problems:
            raise PlanError("invalid_plan", f"plan {spec.name!r}: " + "; ".join(problems))
        self.paths = paths

    @classmethod
    def from_dict(cls, data: dict[str, Any], template: Template, source: str = "plan") -> "Plan":
        try:
            spec = PlanFile.model_validate(data)
        except ValidationError as err:
            lines = [f"{'.'.join(map(str, e['loc'])) or '(root)'}: {e['msg']}" for e in err.errors()]
            raise PlanError("invalid_plan", f"{source}: " + "; ".join(lines)) from None
        return cls(spec, template)

    @classmethod
    def load(cls, path: str | Path, template: Template) -> "Plan":
        """Read and validate a TOML plan file."""
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError:
            raise PlanError("plan_not_found", f"plan file not found: {path}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # a non-UTF-8 file is not TOML either
            raise PlanError("invalid_plan", f"plan file {path} is not valid TOML: {exc}") from None
        return cls.from_dict(data, template, str(path))

    def resolve(self, command: Command) -> SeedTarget:
        """The plan-frame target named by a parsed target command ("AA3").

        Raises
        ------
        PlanError
            ``not_a_target``, ``hole_not_on_template``, ``no_path_at_hole`` or
            ``depth_not_planned``.
        """
        if command.kind is not CommandKind.TARGET:
            raise PlanError("not_a_target", f"{command.canonical!r} does not name a seed target")
        hole = self.template.hole(command.column, command.row)  # type: ignore[arg-type]
        path = self.paths.get(hole.name)
        if path is None:
            raise PlanError(
                "no_path_at_hole", f"the plan {self.name!r} has no needle path at hole {hole.name}"
            )
        return path.target(int(command.depth))  # type: ignore[arg-type]

    def targets(self) -> list[SeedTarget]:
        """Every planned target, path by path."""
        return [p.target(i) for p in self.paths.values() for i in range(1, len(p.depths_mm) + 1)]

    def target_points_mm(self) -> np.ndarray:
        """(k, 3) plan-frame points of :meth:`targets`, for predicted TRE."""
        pts = [t.point_mm for t in self.targets()]
        return np.array(pts).reshape(-1, 3)


def load_plan(path: str | Path, template_settings: TemplateSettings) -> Plan:
    """Convenience: a validated plan for the configured template."""
    return Plan.load(path, Template(template_settings))


__all__ = [
    "NeedlePath",
    "Plan",
    "PlanError",
    "PlanFile",
    "SeedTarget",
    "Template",
    "TemplateHole",
    "load_plan",
]
