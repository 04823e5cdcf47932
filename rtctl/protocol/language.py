"""The command language, defined once for every producer and consumer.

A guide-plate (template) hole is named by column then row, and a seed target
on that hole's needle path by its depth index: ``"AA3"`` = column A, row A,
target 3 (the paper's notation; it also uses ``"BC7"``).  Control words:
arm, disarm, go (confirm), cancel, stop, up / down / left / right (jog by the
configured step), next / back, show path / hide path.

Three forms of the same command:

- canonical written form: ``"AA3"`` for a target, lowercase words for the
  rest (``"stop"``, ``"go"``, ``"show path"``); consoles type it, audit logs
  record it;
- spoken form: NATO words by default (``"alpha alpha three"``) because spoken
  letter names are confused with each other (E/B, D/B, G/C, A/K, L/M were
  measured here); the paper's letter names are selectable;
- recognizer grammar: JSGF generated from the same tables (:meth:`jsgf`).

Safety rule: the word "stop" anywhere in an utterance or text means stop,
whatever else was said.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from pydantic import Field

from rtctl.protocol.section import Section

NATO = (
    "alpha bravo charlie delta echo foxtrot golf hotel india juliett kilo lima mike "
    "november oscar papa quebec romeo sierra tango uniform victor whiskey xray yankee zulu"
).split()
LETTERS = [chr(ord("a") + i) for i in range(26)]
NUMBER_WORDS = (
    "zero one two three four five six seven eight nine ten eleven twelve thirteen "
    "fourteen fifteen sixteen seventeen eighteen nineteen twenty"
).split()


class LanguageSettings(Section):
    """The command language shared by speech, consoles and the gateway."""

    spoken_alphabet: str = Field("nato", pattern=r"^(nato|letters)$")
    jog_step_mm: float = Field(1.0, gt=0.0, le=10.0)


class CommandKind(str, enum.Enum):
    TARGET = "target"
    ARM = "arm"
    DISARM = "disarm"
    GO = "go"
    CANCEL = "cancel"
    STOP = "stop"
    JOG = "jog"
    NEXT = "next"
    BACK = "back"
    SHOW_PATH = "show path"
    HIDE_PATH = "hide path"


class JogDirection(str, enum.Enum):
    UP = "up"
    DOWN = "down"
    LEFT = "left"
    RIGHT = "right"


# written/spoken word(s) -> (kind, jog direction); synonyms map to one kind
CONTROL_WORDS: dict[str, tuple[CommandKind, JogDirection | None]] = {
    "arm": (CommandKind.ARM, None),
    "disarm": (CommandKind.DISARM, None),
    "go": (CommandKind.GO, None),
    "confirm": (CommandKind.GO, None),
    "cancel": (CommandKind.CANCEL, None),
    "stop": (CommandKind.STOP, None),
    "up": (CommandKind.JOG, JogDirection.UP),
    "down": (CommandKind.JOG, JogDirection.DOWN),
    "left": (CommandKind.JOG, JogDirection.LEFT),
    "right": (CommandKind.JOG, JogDirection.RIGHT),
    "next": (CommandKind.NEXT, None),
    "back": (CommandKind.BACK, None),
    "show path": (CommandKind.SHOW_PATH, None),
    "hide path": (CommandKind.HIDE_PATH, None),
}


class CommandError(ValueError):
    """Text that is not a command of the language.

    ``code`` is a stable reason code for audit and events, ``str(err)`` a sentence.
    """

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Command:
    """One parsed command.  ``column``/``row`` are upper-case letters, ``depth`` 1-based."""

    kind: CommandKind
    column: str | None = None
    row: str | None = None
    depth: int | None = None
    direction: JogDirection | None = None

    @property
    def canonical(self) -> str:
        """Canonical written form: ``"AA3"``, ``"go"``, ``"up"``, ``"show path"``."""
        if self.kind is CommandKind.TARGET:
            return f"{self.column}{self.row}{self.depth}"
        if self.kind is CommandKind.JOG:
            return self.direction.value  # type: ignore[union-attr]
        return self.kind.value

    @property
    def moves_arm(self) -> bool:
        """True for commands that can move the arm (go and jogs); targets only change AR."""
        return self.kind in (CommandKind.GO, CommandKind.JOG)


_TARGET_RE = re.compile(r"^([A-Za-z])([A-Za-z])(\d{1,2})$")


class CommandLanguage:
    """The grammar for one template: ``n_columns`` x ``n_rows`` holes, depths 1..``n_depths``.

    Parameters
    ----------
    n_columns, n_rows : int
        holes per template row / column; named A, B, ... (at most 26).
    n_depths : int
        seed targets per needle path, indices 1..n_depths (at most 20).
    spoken_alphabet : "nato" or "letters"
        how columns and rows are spoken.
    """

    def __init__(
        self, n_columns: int = 13, n_rows: int = 13, n_depths: int = 9, spoken_alphabet: str = "nato"
    ):
        if not 1 <= n_columns <= 26 or not 1 <= n_rows <= 26:
            raise ValueError(f"template must have 1..26 columns and rows, got {n_columns} x {n_rows}")
        if not 1 <= n_depths <= 20:
            raise ValueError(f"n_depths must be 1..20, got {n_depths}")
        if spoken_alphabet not in ("nato", "letters"):
            raise ValueError(f"spoken_alphabet must be 'nato' or 'letters', got {spoken_alphabet!r}")
        self.columns = [chr(ord("A") + i) for i in range(n_columns)]
        self.rows = [chr(ord("A") + i) for i in range(n_rows)]
        self.n_depths = n_depths
        self.spoken_alphabet = spoken_alphabet
        words = NATO if spoken_alphabet == "nato" else LETTERS
        self._letter_to_word = {chr(ord("A") + i): words[i] for i in range(26)}
        # both alphabets are understood when parsing; only one is generated for the recognizer
        self._word_to_letter = {w: chr(ord("A") + i) for i, w in enumerate(NATO)}
        self._word_to_letter.update({"x-ray": "X", "juliet": "J"})
        if spoken_alphabet == "letters":
            self._word_to_letter.update({w: chr(ord("A") + i) for i, w in enumerate(LETTERS)})
        self._number_to_word = {i: NUMBER_WORDS[i] for i in range(1, n_depths + 1)}
        self._word_to_number = {w: i for i, w in enumerate(NUMBER_WORDS)}

    @classmethod
    def from_config(cls, config) -> "CommandLanguage":
        """The language of ``config.template`` spoken with ``config.language.spoken_alphabet``."""
        t = config.template
        return cls(t.n_columns, t.n_rows, t.n_depths, config.language.spoken_alphabet)

    # ---------------------------------------------------------------- parsing
    def parse(self, text: str) -> Command:
        """Parse written (``"AA3"``, ``"show path"``) or spoken (``"alpha alpha three"``) text.

        Raises
        ------
        CommandError
            ``empty``, ``unknown_command``, ``unknown_column``, ``unknown_row``,
            ``depth_out_of_range`` or ``incomplete_target``, with a sentence.
        """
        if not isinstance(text, str):
            raise CommandError("not_text", f"command must be text, got {type(text).__name__}")
        norm = " ".join(text.strip().lower().replace(",", " ").split())
        if not norm:
            raise CommandError("empty", "empty command")
        tokens = norm.split()
        if "stop" in tokens:  # safety rule: stop always wins
            return Command(CommandKind.STOP)
        if norm in CONTROL_WORDS:
            kind, direction = CONTROL_WORDS[norm]
            return Command(kind, direction=direction)
        m = _TARGET_RE.match(norm.replace(" ", ""))
        if m and len(tokens) <= 3:
            return self._target(m.group(1).upper(), m.group(2).upper(), int(m.group(3)), text)
        if tokens[0] in self._word_to_letter:
            if len(tokens) != 3:
                raise CommandError(
                    "incomplete_target",
                    f"{text!r}: a target is column, row and depth (e.g. 'alpha alpha three')",
                )
            col = self._word_to_letter.get(tokens[0])
            row = self._word_to_letter.get(tokens[1])
            depth = self._word_to_number.get(tokens[2])
            if row is None:
                raise CommandError("unknown_row", f"{text!r}: {tokens[1]!r} is not a row name")
            if depth is None:
                raise CommandError("depth_out_of_range", f"{text!r}: {tokens[2]!r} is not a depth number")
            return self._target(col, row, depth, text)
        raise CommandError("unknown_command", f"{text!r} is not a command")

    def _target(self, col: str, row: str, depth: int, text: str) -> Command:
        if col not in self.columns:
            raise CommandError(
                "unknown_column", f"{text!r}: column {col} is not on the template (A..{self.columns[-1]})"
            )
        if row not in self.rows:
            raise CommandError(
                "unknown_row", f"{text!r}: row {row} is not on the template (A..{self.rows[-1]})"
            )
        if not 1 <= depth <= self.n_depths:
            raise CommandError(
                "depth_out_of_range", f"{text!r}: depth {depth} is outside 1..{self.n_depths}"
            )
        return Command(CommandKind.TARGET, column=col, row=row, depth=depth)

    # ---------------------------------------------------------------- generation
    def spoken(self, command: Command) -> str:
        """The words an operator says for ``command`` ("alpha alpha three")."""
        if command.kind is CommandKind.TARGET:
            return " ".join(
                (
                    self._letter_to_word[command.column],  # type: ignore[index]
                    self._letter_to_word[command.row],  # type: ignore[index]
                    self._number_to_word[command.depth],  # type: ignore[index]
                )
            )
        return command.canonical

    def all_commands(self) -> list[Command]:
        """Every command of the language (targets first, then one per control word)."""
        out = [
            Command(CommandKind.TARGET, column=c, row=r, depth=d)
            for c in self.columns
            for r in self.rows
            for d in range(1, self.n_depths + 1)
        ]
        seen = set()
        for kind, direction in CONTROL_WORDS.values():
            if (kind, direction) not in seen:
                seen.add((kind, direction))
                out.append(Command(kind, direction=direction))
        return out

    def vocabulary(self) -> list[str]:
        """Every word the recognizer must know."""
        words = {self._letter_to_word[c] for c in set(self.columns) | set(self.rows)}
        words |= set(self._number_to_word.values())
        for phrase in CONTROL_WORDS:
            words |= set(phrase.split())
        return sorted(words)

    def jsgf(self, name: str = "seed") -> str:
        """A JSGF grammar accepting exactly the spoken commands (pocketsphinx ``set_jsgf_string``)."""
        col = " | ".join(self._letter_to_word[c] for c in self.columns)
        row = " | ".join(self._letter_to_word[r] for r in self.rows)
        depth = " | ".join(self._number_to_word[d] for d in range(1, self.n_depths + 1))
        control = " | ".join(sorted(CONTROL_WORDS))
        return (
            "#JSGF V1.0;\n"
            f"grammar {name};\n"
            "public <command> = <target> | <control>;\n"
            "<target> = <column> <row> <depth>;\n"
            f"<column> = {col};\n"
            f"<row> = {row};\n"
            f"<depth> = {depth};\n"
            f"<control> = {control};\n"
        )
