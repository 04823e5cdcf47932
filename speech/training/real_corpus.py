"""Real recordings of people in the manifest format, split by speaker, turned into benchmark trials.

A folder holds ``manifest.csv`` (columns ``path, transcript, speaker, source, license``; paths relative
to the folder) and the audio (WAV or FLAC, one utterance per file).  The shared development set
(``/work/shared/data/realspeech``) has this form; so can a user's own recordings.

Speaker split (:func:`split_of`): a speaker's every clip lies in one part, chosen by a hash of the
speaker id (60 % train, 20 % validation, 20 % test), so a figure on ``validation`` or ``test`` is a
figure on people the models were not trained or tuned on.  Two exceptions, both because the shared set
has some words from one person only:

- the one speaker with "back" (and "front", and the unlabelled ``<none>`` class) is put in
  ``validation`` so that "back" is measured at all (on one person: weak evidence; ``test`` has none);
- the NATO words exist as one take of one voice: those clips (:data:`LETTER_SPEAKERS`) serve as
  letter material in every part, so coordinate figures test new speakers' digits, never new
  speakers' letters.

Trials (:func:`build_trials`): control words (clips whose transcript is a control phrase), coordinates
(a real column word, row word and depth digit spliced with 50-150 ms gaps, as an operator says
"alpha bravo three"), out-of-grammar (every other transcript: yes / no / on / off / zero / other words /
NATO words past the template / lone digits), and noise only (the non-speech stretches of the part's
own recordings: the rooms and microphones the speakers recorded in).
"""

from __future__ import annotations

import csv
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtctl.protocol.language import CONTROL_WORDS, NATO, NUMBER_WORDS, CommandLanguage
from speech.audio import AudioFormatError, noise_floor, read_audio
from speech.settings import AudioSettings

PARTS = ("train", "validation", "test")
# speakers placed by hand (see the module docstring); everything else by hash
SPLIT_OVERRIDES = {"felixchenfy-feiyu_chen": "validation"}
# speakers whose NATO words are the only ones there are: letter material in every part
LETTER_SPEAKERS = ("timkahn-phonetic",)
KINDS = ("control", "coordinate", "out_of_grammar", "noise")
_SPELLINGS = {"juliet": "juliett", "x-ray": "xray"}


class ManifestError(ValueError):
    """A manifest or recording that cannot be used (missing, malformed, unreadable)."""


@dataclass(frozen=True)
class Recording:
    path: Path
    transcript: str  # lowercase words as spoken; NATO spellings normalised to the language's
    speaker: str
    source: str
    license: str


@dataclass
class Trial:
    """One benchmark item: audio (16 kHz float32, before noise), truth and provenance."""

    kind: str  # one of KINDS
    word: str  # what was said ("alpha bravo three", "stop", "yes", "<noise>")
    command: object  # rtctl.protocol.language.Command or None (out-of-grammar, noise)
    speaker: str
    audio: np.ndarray = field(repr=False)
    paths: tuple[str, ...] = ()


def split_of(speaker: str) -> str:
    """The part (train / validation / test) a speaker's recordings belong to (deterministic)."""
    if speaker in SPLIT_OVERRIDES:
        return SPLIT_OVERRIDES[speaker]
    h = int(hashlib.sha256(f"rtctl-realspeech:{speaker}".encode()).hexdigest(), 16) % 10
    return "train" if h < 6 else "validation" if h < 8 else "test"


def read_manifest(folder: str | Path) -> list[Recording]:
    """The recordings listed in ``folder/manifest.csv``.

    Raises
    ------
    ManifestError
        no such folder or manifest, a missing column, an empty manifest, a listed file that is missing.
    """
    root = Path(folder)
    path = root / "manifest.csv"
    if not path.is_file():
        raise ManifestError(f"{root}: no manifest.csv (columns path,transcript,speaker,source,license)")
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = {"path", "transcript", "speaker"} - set(reader.fieldnames or ())
        if missing:
            raise ManifestError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
        out = []
        for line, row in enumerate(reader, start=2):
            if not (row.get("path") or "").strip():
                raise ManifestError(f"{path} line {line}: empty path")
            audio = root / row["path"].strip()
            if not audio.is_file():
                raise ManifestError(f"{path} line {line}: {audio} does not exist")
            words = [_SPELLINGS.get(w, w) for w in (row.get("transcript") or "").strip().lower().split()]
            out.append(
                Recording(
                    audio,
                    " ".join(words),
                    (row.get("speaker") or "").strip() or f"unknown-{line}",
                    (row.get("source") or "").strip(),
                    (row.get("license") or "").strip(),
                )
            )
    if not out:
        raise ManifestError(f"{path}: no recordings listed")
    return out


def read_audio_file(path: Path, settings) -> np.ndarray:
    """One recording as preprocessed 16 kHz float32 (speech.audio.read_audio; ManifestError names it)."""
    try:
        return read_audio(path, settings)
    except AudioFormatError as exc:
        raise ManifestError(str(exc)) from None


def speech_mask(x: np.ndarray, rate_hz: int, margin_db: float = 15.0) -> np.ndarray:
    """Per 10 ms frame: True where the frame is within ``margin_db`` of the clip's loudest frames and
    6 dB above its quietest (the room), whichever is higher."""
    k = rate_hz // 100
    frames = x[: x.size // k * k].reshape(-1, k).astype(np.float64)
    db = 10 * np.log10(np.mean(frames**2, axis=1) + 1e-12)
    return db > max(np.percentile(db, 95) - margin_db, np.percentile(db, 10) + 6.0)


def trim(x: np.ndarray, rate_hz: int, pad_s: float = 0.05, margin_db: float = 30.0) -> np.ndarray:
    """The clip from its first to its last frame within ``margin_db`` of its loudest (plus ``pad_s``):
    the isolated word with its weak consonants ("six", "eight")."""
    m = speech_mask(x, rate_hz, margin_db)
    if not m.any():
        return x
    k = rate_hz // 100
    a = max(0, int(m.argmax()) * k - int(pad_s * rate_hz))
    b = min(x.size, (m.size - int(m[::-1].argmax())) * k + int(pad_s * rate_hz))
    return x[a:b]


def room_noise(clips: list[np.ndarray], rate_hz: int, seconds: float, rng: np.random.Generator) -> np.ndarray:
    """``seconds`` of the recordings' own non-speech frames (room tone, microphone hiss, breaths),
    concatenated from clips drawn at random; zeros when none has a quiet stretch."""
    k = rate_hz // 100
    pieces, total, need = [], 0, int(seconds * rate_hz)
    order = rng.permutation(len(clips)) if clips else []
    for i in order:
        x = clips[int(i)]
        m = speech_mask(x, rate_hz, margin_db=25.0)
        frames = x[: m.size * k].reshape(-1, k)
        quiet = frames[~m].ravel()
        if quiet.size >= k * 5:
            pieces.append(quiet - quiet.mean())
            total += quiet.size
        if total >= need:
            break
    if not pieces:
        return np.zeros(need, np.float32)
    return np.resize(np.concatenate(pieces), need).astype(np.float32)


def _command_of(language: CommandLanguage, text: str):
    try:
        return language.parse(text)
    except ValueError:
        return None


def _letter_words(language: CommandLanguage) -> set[str]:
    return {NATO[ord(c) - ord("A")] for c in set(language.columns) | set(language.rows)}


def kind_of(language: CommandLanguage, transcript: str) -> str:
    """control (a control phrase), letter / digit (coordinate material) or out_of_grammar."""
    if transcript in CONTROL_WORDS:
        return "control"
    if transcript in _letter_words(language):
        return "letter"
    if transcript in NUMBER_WORDS and 1 <= NUMBER_WORDS.index(transcript) <= language.n_depths:
        return "digit"
    return "out_of_grammar"


def build_trials(
    recordings: list[Recording],
    language: CommandLanguage,
    settings,
    part: str,
    rng: np.random.Generator,
    n_coordinates: int = 100,
    n_lone_digits: int = 40,
    n_noise: int = 40,
    max_per_word: int = 0,
    progress=None,
    max_per_speaker_word: int = 0,
) -> list[Trial]:
    """The trials of ``part`` ("all" = every recording; letters of :data:`LETTER_SPEAKERS` in any part).

    ``max_per_word`` > 0 caps the clips of one word (a quick run), ``max_per_speaker_word`` > 0 those
    of one word by one speaker (so that one prolific speaker does not stand for a word); digits beyond
    the coordinates and ``n_lone_digits`` lone digits (out of grammar) are left out.
    """
    rate = settings.sample_rate_hz
    if part != "all" and part not in PARTS:
        raise ManifestError(f"unknown part {part!r}; choose one of all, {', '.join(PARTS)}")
    chosen = [
        r
        for r in recordings
        if part == "all" or split_of(r.speaker) == part
        or (r.speaker in LETTER_SPEAKERS and kind_of(language, r.transcript) == "letter")
    ]
    if max_per_speaker_word > 0:
        seen: dict[tuple[str, str], int] = {}
        kept = []
        for r in chosen:
            key = (r.speaker, r.transcript)
            seen[key] = seen.get(key, 0) + 1
            if seen[key] <= max_per_speaker_word:
                kept.append(r)
        chosen = kept
    by_word: dict[str, list[Recording]] = {}
    for r in chosen:
        by_word.setdefault(r.transcript, []).append(r)
    if max_per_word > 0:
        for w, rs in by_word.items():
            if len(rs) > max_per_word:
                idx = rng.choice(len(rs), max_per_word, replace=False)
                by_word[w] = [rs[int(i)] for i in sorted(idx)]
    cache: dict[Path, np.ndarray] = {}

    def audio(r: Recording) -> np.ndarray:
        if r.path not in cache:
            cache[r.path] = read_audio_file(r.path, settings)
        return cache[r.path]

    trials: list[Trial] = []
    letters: dict[str, list[Recording]] = {}
    digits: list[Recording] = []
    for w in sorted(by_word):
        for r in by_word[w]:
            k = kind_of(language, w)
            if k == "letter":
                letters.setdefault(w, []).append(r)
            elif k == "digit":
                digits.append(r)
            else:
                trials.append(
                    Trial(k, w or "<none>", _command_of(language, w) if k == "control" else None,
                          r.speaker, audio(r), (str(r.path),))
                )
    if progress:
        progress(f"{len(trials)} control / out-of-grammar clips read")
    order = [digits[int(i)] for i in rng.permutation(len(digits))]
    used = 0
    letter_words = [w for w in (NATO[ord(c) - ord("A")] for c in language.columns) if w in letters]
    row_words = [w for w in (NATO[ord(c) - ord("A")] for c in language.rows) if w in letters]
    if letter_words and row_words:
        for _ in range(min(n_coordinates, len(order))):
            d = order[used]
            used += 1
            col = letters[letter_words[int(rng.integers(len(letter_words)))]]
            row = letters[row_words[int(rng.integers(len(row_words)))]]
            parts = [col[int(rng.integers(len(col)))], row[int(rng.integers(len(row)))], d]
            words = " ".join(p.transcript for p in parts)
            pieces = []
            for j, p in enumerate(parts):
                if j:
                    gap = int(rng.uniform(0.05, 0.15) * rate)  # the floor, as around every clip
                    floor_rms = 10 ** (settings.noise_floor_dbfs / 20)
                    pieces.append((rng.standard_normal(gap) * floor_rms).astype(np.float32))
                pieces.append(trim(audio(p), rate))
            trials.append(
                Trial("coordinate", words, language.parse(words), d.speaker, np.concatenate(pieces),
                      tuple(str(p.path) for p in parts))
            )
    for d in order[used : used + n_lone_digits]:
        trials.append(Trial("out_of_grammar", d.transcript, None, d.speaker, audio(d), (str(d.path),)))
    speech_clips = [t.audio for t in trials if t.kind != "coordinate"]
    for _ in range(n_noise):
        x = room_noise(speech_clips, rate, float(rng.uniform(0.6, 1.5)), rng)
        trials.append(Trial("noise", "<noise>", None, "<room>", x, ()))
    return trials


def place(
    x: np.ndarray, rate_hz: int, lead_s: float = 0.3, tail_s: float = 0.3, floor_dbfs: float = -50.0
) -> np.ndarray:
    """``x`` with ``lead_s`` / ``tail_s`` around it (the endpointer's pre-roll and hangover), filled with
    the white noise floor every preprocessed signal has (exact digital zeros never reach a decoder:
    they break pocketsphinx and the log-mel normalisation of the neural engine)."""
    floor = AudioSettings(noise_floor_dbfs=floor_dbfs)
    n_lead, n_tail = int(lead_s * rate_hz), int(tail_s * rate_hz)
    pad = noise_floor(n_lead + n_tail, floor, seed=x.size)
    return np.concatenate([pad[:n_lead], x.astype(np.float32), pad[n_lead:]])
