"""The recognizer's pronunciation dictionary, built for exactly the command vocabulary.

Pronunciations come from pocketsphinx's CMU dictionary, with overrides where it
is missing a word (``juliett``, ``xray``) or where its first entry is the wrong
one for commands: a lone letter "a" must be the letter name EY, never the
article AH.  Restricting the dictionary to the vocabulary also makes the
decoder start in milliseconds instead of loading 130 000 words.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

# ARPAbet letter names (the paper's alphabet); the first entry of each is the one spoken
LETTER_PRONUNCIATIONS = {
    "a": ["EY"],
    "b": ["B IY"],
    "c": ["S IY"],
    "d": ["D IY"],
    "e": ["IY"],
    "f": ["EH F"],
    "g": ["JH IY"],
    "h": ["EY CH"],
    "i": ["AY"],
    "j": ["JH EY"],
    "k": ["K EY"],
    "l": ["EH L"],
    "m": ["EH M"],
    "n": ["EH N"],
    "o": ["OW"],
    "p": ["P IY"],
    "q": ["K Y UW"],
    "r": ["AA R"],
    "s": ["EH S"],
    "t": ["T IY"],
    "u": ["Y UW"],
    "v": ["V IY"],
    "w": ["D AH B AH L Y UW"],
    "x": ["EH K S"],
    "y": ["W AY"],
    "z": ["Z IY", "Z EH D"],
}
OVERRIDES = {
    "juliett": ["JH UW L IY EH T", "JH UW L IY AH T"],
    "xray": ["EH K S R EY"],
    "lima": ["L IY M AH", "L AY M AH"],
}
_ENTRY_RE = re.compile(r"^(\S+?)(?:\(\d+\))?\s+(.+)$")


def cmudict_path() -> Path:
    import pocketsphinx

    return Path(pocketsphinx.get_model_path()) / "en-us" / "cmudict-en-us.dict"


def pronunciations(words: list[str], source: Path | None = None) -> dict[str, list[str]]:
    """Pronunciations of ``words`` (lower-case) as ARPAbet phone strings.

    Raises
    ------
    KeyError
        naming every word that has no pronunciation.
    """
    wanted = {w.lower() for w in words}
    out: dict[str, list[str]] = {}
    for w in wanted:
        if w in OVERRIDES:
            out[w] = list(OVERRIDES[w])
        elif len(w) == 1 and w in LETTER_PRONUNCIATIONS:
            out[w] = list(LETTER_PRONUNCIATIONS[w])
    rest = wanted - set(out)
    if rest:
        with open(source or cmudict_path(), encoding="utf-8") as fh:
            for line in fh:
                m = _ENTRY_RE.match(line)
                if m and m.group(1) in rest:
                    out.setdefault(m.group(1), []).append(m.group(2).strip())
    missing = sorted(wanted - set(out))
    if missing:
        raise KeyError(f"no pronunciation for: {', '.join(missing)}")
    return out


def write_dictionary(words: list[str], path: str | os.PathLike) -> None:
    """Write a pocketsphinx dictionary for ``words`` (``word``, ``word(2)`` ... lines)."""
    lines = []
    for w, prons in sorted(pronunciations(words).items()):
        for k, p in enumerate(prons):
            lines.append(f"{w} {p}" if k == 0 else f"{w}({k + 1}) {p}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
