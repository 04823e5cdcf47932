"""The active selection: what AR shows and what a go would move to, never the arm itself.

Target commands ("AA3"), next / back, jogs and show / hide path change only
this object (published on seed/plan/active); the arm moves only when the
supervisor accepts ``go``, and then towards the selection as it was at that
moment.  Each change makes a new immutable object with ``version + 1``, so a
telemetry thread can publish it on change by comparing versions, without a
lock.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from rtctl.protocol.language import Command, CommandKind, JogDirection

# jog directions in the template plane of the plan frame: x along the columns (A, B, ...), y along the rows
JOG_AXES_MM: dict[JogDirection, tuple[float, float, float]] = {
    JogDirection.RIGHT: (1.0, 0.0, 0.0),
    JogDirection.LEFT: (-1.0, 0.0, 0.0),
    JogDirection.UP: (0.0, 1.0, 0.0),
    JogDirection.DOWN: (0.0, -1.0, 0.0),
}


class SelectionError(ValueError):
    """A selection change that cannot be applied (``code`` + sentence); the selection is unchanged."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True, slots=True)
class ActiveSelection:
    """The selected needle path and seed target, the operator's jog offset and the path display.

    Attributes
    ----------
    column, row : str or None
        template hole letters ("A".."M" by default); None = nothing selected.
    depth : int or None
        seed target index on that path, 1-based.
    jog_offset_mm : (3,) tuple of float, mm
        offset from the planned target in the plan frame (x along columns, y along rows).
    path_visible : bool
        whether AR shows the needle path.
    version : int
        increases by one on every change.
    """

    column: str | None = None
    row: str | None = None
    depth: int | None = None
    jog_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    path_visible: bool = True
    version: int = 0

    @property
    def target(self) -> str | None:
        """Canonical name of the selected target ("AA3") or None."""
        if self.column is None:
            return None
        return f"{self.column}{self.row}{self.depth}"

    @property
    def hole(self) -> str | None:
        """Template hole ("AA") of the selected path, or None."""
        return None if self.column is None else f"{self.column}{self.row}"

    def apply(
        self, command: Command, n_depths: int, jog_step_mm: float, max_jog_offset_mm: float
    ) -> "ActiveSelection":
        """The selection after a display command (target, next, back, jog, show/hide path, cancel).

        Raises
        ------
        SelectionError
            ``no_target`` (next/back/jog without a target), ``no_next_target``,
            ``no_previous_target``, ``jog_limit`` (offset would exceed
            ``max_jog_offset_mm`` on an axis), ``not_a_display_command``.
        """
        k = command.kind
        if k is CommandKind.TARGET:
            same_path = (command.column, command.row) == (self.column, self.row)
            offset = self.jog_offset_mm if same_path else (0.0, 0.0, 0.0)  # an offset belongs to one path
            return replace(
                self,
                column=command.column,
                row=command.row,
                depth=command.depth,
                jog_offset_mm=offset,
                version=self.version + 1,
            )
        if k is CommandKind.SHOW_PATH or k is CommandKind.HIDE_PATH:
            return replace(self, path_visible=k is CommandKind.SHOW_PATH, version=self.version + 1)
        if k is CommandKind.CANCEL:
            return ActiveSelection(path_visible=self.path_visible, version=self.version + 1)
        if k not in (CommandKind.NEXT, CommandKind.BACK, CommandKind.JOG):
            raise SelectionError(
                "not_a_display_command", f"{command.canonical!r} does not change the selection"
            )
        if self.column is None:
            raise SelectionError(
                "no_target", f"{command.canonical}: no target is selected (say e.g. AA3 first)"
            )
        if k is CommandKind.NEXT:
            if self.depth >= n_depths:  # type: ignore[operator]
                raise SelectionError(
                    "no_next_target", f"next: {self.target} is the last target on path {self.hole}"
                )
            return replace(self, depth=self.depth + 1, version=self.version + 1)  # type: ignore[operator]
        if k is CommandKind.BACK:
            if self.depth <= 1:  # type: ignore[operator]
                raise SelectionError(
                    "no_previous_target", f"back: {self.target} is the first target on path {self.hole}"
                )
            return replace(self, depth=self.depth - 1, version=self.version + 1)  # type: ignore[operator]
        axis = JOG_AXES_MM[command.direction]  # type: ignore[index]
        offset = tuple(o + a * jog_step_mm for o, a in zip(self.jog_offset_mm, axis, strict=True))
        if any(abs(o) > max_jog_offset_mm + 1e-9 for o in offset):
            raise SelectionError(
                "jog_limit",
                f"{command.canonical}: offset {offset} mm would exceed the jog limit {max_jog_offset_mm} mm",
            )
        return replace(self, jog_offset_mm=offset, version=self.version + 1)  # type: ignore[arg-type]
