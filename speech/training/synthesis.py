"""Test and training speech from Debian synthesisers (called as programs): espeak-ng, flite, festival.

A voice is named by a string: a plain espeak-ng voice ("en-us+m3"), or
``"flite:<voice>"`` (flite -voice, e.g. "flite:slt") or
``"festival:<voice>"`` (a festival voice_<name> function, e.g.
"festival:kal_diphone").  Every synthesiser's output is read back through
:func:`speech.audio.read_wav`, so it arrives resampled to 16 kHz with the
same preprocessing as any input file.

espeak-ng reads a lone letter "A" as the article "uh"; single letters are
therefore written as their names ("ay", "bee") before synthesis, for every
synthesiser (SSML say-as would also work, but with ``-m`` espeak-ng 1.51
drops the voice variant when speed and pitch are given).

Only espeak-ng voices are used by the benchmark (tuning, validation and
held-out sets); flite and festival voices are extra *training* variety
so CI, which does not train, does not need them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass

import numpy as np

from speech.audio import read_wav
from speech.settings import AudioSettings

# English voices of espeak-ng 1.51 with their variants; the first ones are for tuning and
# training, the held-out ones only for the reported benchmark figures.
# Measured on clean commands (random speed and pitch): the en-us acoustic model gets 95-100 % on
# en-us male variants, 70-80 % on some female and accented variants, 15-50 % on en-029 (Caribbean) and
# en-gb-x-gbcwmd (West Midlands), which are therefore left out.  Both sets mix easy and hard voices.
TUNING_VOICES = ["en-us", "en-us+m3", "en-us+f5", "en-us+klatt", "en-gb-x-rp", "en-us+f1", "en-gb-scotland"]
HELD_OUT_VOICES = [
    "en-us+m1",
    "en-us+f2",
    "en-us+klatt3",
    "en-us+m6",
    "en-us+f4",
    "en-us-nyc",
    "en-gb-x-gbclan",
]
# espeak-ng variants in neither set and never trained on: an estimate of unseen-voice accuracy for
# choosing between models (`rtctl bench speech --validation`) that does not touch the held-out voices.
VALIDATION_VOICES = [
    "en-us+m2",
    "en-us+m4",
    "en-us+f3",
    "en-us+klatt2",
    "en-us+m7",
    "en-gb-x-rp+m5",
    "en-gb-scotland+klatt4",
]
# A wider espeak-ng training pool (``[speech.training] recognizer_espeak_variants``): the
# human-like variants of espeak-ng 1.51 that are in neither the held-out nor the validation set, each
# spoken with any of the training dialects.  Left out: every variant of HELD_OUT_VOICES and
# VALIDATION_VOICES, whisper / echo / robot / joke variants (whisper, whisperf, Demonic, UniRobot,
# anikaRobot, robosoft*, RicishayMax*, Tweaky, fast, "Mr serious").  The dialects are the tuning
# voices' three plus en-gb, en-029 and en-gb-x-gbcwmd; never the held-out dialects en-us-nyc and
# en-gb-x-gbclan.  espeak-ng silently ignores an unknown variant, so tests check that each exists.
TRAINING_VARIANTS = (
    "adam Alex Alicia Andrea Andy Annie antonio aunty belinda benjamin boris caleb croak david Denis "
    "Diogo ed edward edward2 Gene Gene2 gustave announcer Henrique Hugo iven iven2 iven3 iven4 Jacky "
    "john kaukovalta Lee linda marcelo Marco Mario max Michael michel miguel Mike Nguyen pablo paul "
    "pedro quincy rob robert steph steph2 steph3 Storm zac anika AnxiousAndy f1 f5 grandma grandpa "
    "klatt klatt5 klatt6 m3 m8 norbert sandro shelby travis victor"
).split()
TRAINING_DIALECTS = ["en-us", "en-gb-x-rp", "en-gb-scotland", "en-gb", "en-029", "en-gb-x-gbcwmd"]


def variant_voices() -> list[str]:
    """Every training dialect with every training variant ("en-gb+aunty"), 6 x 70 voices (four of them,
    such as "en-us+m3", are also tuning voices, so a pool with both draws those twice as often)."""
    return [f"{d}+{v}" for d in TRAINING_DIALECTS for v in TRAINING_VARIANTS]


# other synthesisers, training only (flite's awb_time is a limited-domain clock voice: left out)
FLITE_VOICES = ["flite:kal", "flite:kal16", "flite:awb", "flite:rms", "flite:slt"]
FESTIVAL_VOICES = ["festival:kal_diphone", "festival:ked_diphone", "festival:cmu_us_slt_arctic_hts"]
SYNTHESISERS = ("espeak-ng", "flite", "festival")  # each is also the name of its program
# Debian packages per synthesiser (festival: the program and the three voices above)
DEBIAN_PACKAGES = {
    "espeak-ng": "espeak-ng",
    "flite": "flite",
    "festival": "festival festvox-kallpc16k festvox-kdlpc16k festvox-us-slt-hts",
}
# median f0 (Hz) of each flite / festival voice at its default settings, measured on "alpha bravo three"
# (autocorrelation): the centre that the espeak-style pitch 0..99 scales (50 = the voice's own pitch)
_BASE_F0_HZ = {
    "flite:kal": 100.0,
    "flite:kal16": 96.0,
    "flite:awb": 131.0,
    "flite:rms": 96.0,
    "flite:slt": 180.0,
    "festival:kal_diphone": 108.0,
    "festival:ked_diphone": 108.0,
}
ESPEAK_DEFAULT_WPM = 175  # espeak-ng's default speed: flite / festival stretch durations by 175 / wpm


class SynthesisError(RuntimeError):
    """A synthesiser is missing or failed."""


@dataclass(frozen=True)
class Voice:
    """A voice (see the module doc for names) with speed (words per minute) and pitch (0..99, 50 = own)."""

    name: str
    speed_wpm: int = 160
    pitch: int = 50


def synthesiser_of(name: str) -> str:
    """ "espeak-ng", "flite" or "festival" for a voice name."""
    engine = name.split(":", 1)[0] if ":" in name else "espeak-ng"
    if engine not in SYNTHESISERS:
        raise SynthesisError(
            f"voice {name!r}: unknown synthesiser {engine!r} (known: {', '.join(SYNTHESISERS)})"
        )
    return engine


def espeak_available() -> bool:
    return shutil.which("espeak-ng") is not None


def missing_synthesisers(engines) -> list[str]:
    """Those of ``engines`` whose program is not installed, each with its Debian install line."""
    out = []
    for e in engines:
        if e not in SYNTHESISERS:
            raise SynthesisError(f"unknown synthesiser {e!r} (known: {', '.join(SYNTHESISERS)})")
        if shutil.which(e) is None:
            out.append(f"{e} (Debian: apt-get install -y {DEBIAN_PACKAGES[e]})")
    return out


def voices_of(engines, espeak_variants: bool = False) -> list[str]:
    """The training voice pool of ``engines``: espeak-ng tuning voices (with ``espeak_variants``
    also :func:`variant_voices`), flite and festival voices."""
    espeak = TUNING_VOICES + (variant_voices() if espeak_variants else [])
    pool = {"espeak-ng": espeak, "flite": FLITE_VOICES, "festival": FESTIVAL_VOICES}
    return [v for e in engines for v in pool[e]]


# letter names written so espeak-ng says the name, not the article ("a" -> "uh")
LETTER_NAMES = dict(
    zip(
        "abcdefghijklmnopqrstuvwxyz",
        (
            "ay bee see dee ee eff gee aitch eye jay kay ell em en oh pee cue are ess tee you vee "
            "double-you ex why zed"
        ).split(),
        strict=True,
    )
)


def speakable(text: str) -> str:
    """``text`` with single letters replaced by their spelled names."""
    return " ".join(LETTER_NAMES.get(w.lower(), w) if len(w) == 1 else w for w in text.split())


def _stretch(voice: Voice) -> float:
    return ESPEAK_DEFAULT_WPM / max(1, int(voice.speed_wpm))


def _f0_hz(voice: Voice) -> float | None:
    """Target mean f0: the voice's own scaled by 2^((pitch - 50) / 100) (0.71x .. 1.41x); None: no control."""
    base = _BASE_F0_HZ.get(voice.name)
    return None if base is None else base * 2 ** ((int(voice.pitch) - 50) / 100)


def _need(engine: str) -> str:
    exe = shutil.which(engine)
    if exe is None:
        raise SynthesisError(
            f"{engine} is not installed (Debian: apt-get install -y {DEBIAN_PACKAGES[engine]})"
        )
    return exe


def _run(cmd: list[str], what: str, stdin: str | None = None, timeout_s: float = 30.0) -> None:
    try:
        subprocess.run(cmd, input=stdin, capture_output=True, check=True, timeout=timeout_s, text=True)
    except subprocess.CalledProcessError as exc:
        raise SynthesisError(f"{what} failed: {exc}: {(exc.stderr or '').strip()[-300:]}") from None
    except subprocess.TimeoutExpired as exc:
        raise SynthesisError(f"{what} timed out: {exc}") from None


def _espeak(text: str, voice: Voice, path: str) -> None:
    exe = _need("espeak-ng")
    cmd = [
        exe,
        "-v",
        voice.name,
        "-s",
        str(int(voice.speed_wpm)),
        "-p",
        str(int(voice.pitch)),
        "-w",
        path,
        text,
    ]
    _run(cmd, f"espeak-ng for {text!r} with voice {voice.name}")


def _flite(text: str, voice: Voice, path: str) -> None:
    exe = _need("flite")
    cmd = [exe, "-voice", voice.name.split(":", 1)[1], "--setf", f"duration_stretch={_stretch(voice):.3f}"]
    f0 = _f0_hz(voice)
    if f0 is not None:
        cmd += ["--setf", f"int_f0_target_mean={f0:.1f}"]
    _run(cmd + ["-t", text, "-o", path], f"flite for {text!r} with voice {voice.name}")


def _scheme_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _festival_lines(text: str, voice: Voice, path: str) -> list[str]:
    """Scheme for one utterance: duration stretch, pitch (diphone voices' linear-regression intonation)."""
    lines = [f"(Parameter.set 'Duration_Stretch {_stretch(voice):.3f})"]  # the HTS voice ignores it
    f0 = _f0_hz(voice)
    if f0 is not None:
        lines.append(
            f"(set! int_lr_params '((target_f0_mean {f0:.1f}) (target_f0_std {0.15 * f0:.1f}) "
            "(model_f0_mean 170) (model_f0_std 34)))"
        )
    lines.append(f"(set! utt1 (Utterance Text {_scheme_string(text)}))")
    lines.append(f"(utt.synth utt1) (utt.save.wave utt1 {_scheme_string(path)} 'riff)")
    return lines


def _festival(jobs: list[tuple[str, Voice, str]]) -> None:
    """Synthesise many utterances of one festival voice in one festival process (its start-up,
    ~0.2 s, would otherwise dominate: 4 utterances took 0.25 s in one process, 0.25 s each apart)."""
    exe = _need("festival")
    name = jobs[0][1].name.split(":", 1)[1]
    script = [f"(voice_{name})"] + [line for t, v, p in jobs for line in _festival_lines(t, v, p)]
    with tempfile.NamedTemporaryFile("w", suffix=".scm", delete=False) as fh:
        fh.write("\n".join(script) + "\n")
    try:
        _run(
            [exe, "-b", fh.name],
            f"festival voice {name} ({len(jobs)} utterances)",
            timeout_s=30 + 2 * len(jobs),
        )
    finally:
        os.unlink(fh.name)


def synthesize(text: str, voice: Voice, settings: AudioSettings) -> np.ndarray:
    """Speak ``text``; returns (n,) float32 at ``settings.sample_rate_hz``.

    Raises
    ------
    SynthesisError
        the voice's synthesiser missing (with its Debian install line) or failing.
    """
    return synthesize_many([(text, voice)], settings)[0]


def synthesize_many(
    requests: list[tuple[str, Voice]], settings: AudioSettings, chunk: int = 200
) -> list[np.ndarray]:
    """Speak every (text, voice) of ``requests`` (in order); festival voices are batched per voice in
    processes of up to ``chunk`` utterances."""
    out: list[np.ndarray | None] = [None] * len(requests)
    # files, not stdout: streamed WAVs carry no length
    with tempfile.TemporaryDirectory(prefix="synth-") as tmp:
        batches: dict[str, list[tuple[str, Voice, str, int]]] = {}
        for i, (text, voice) in enumerate(requests):
            engine = synthesiser_of(voice.name)
            path = os.path.join(tmp, f"{i}.wav")
            words = speakable(text)
            if engine == "festival":
                batches.setdefault(voice.name, []).append((words, voice, path, i))
                continue
            (_espeak if engine == "espeak-ng" else _flite)(words, voice, path)
            out[i] = read_wav(path, settings)
            os.unlink(path)
        for jobs in batches.values():
            for k in range(0, len(jobs), chunk):
                part = jobs[k : k + chunk]
                _festival([(t, v, p) for t, v, p, _ in part])
                for t, v, p, i in part:
                    if not os.path.exists(p):
                        raise SynthesisError(f"festival wrote no audio for {t!r} with voice {v.name}")
                    out[i] = read_wav(p, settings)
                    os.unlink(p)
    return out  # type: ignore[return-value]


def random_voice(rng: np.random.Generator, names: list[str]) -> Voice:
    """A voice from ``names`` with random speed (130..200 wpm) and pitch (25..75)."""
    return Voice(str(rng.choice(names)), int(rng.integers(130, 201)), int(rng.integers(25, 76)))
