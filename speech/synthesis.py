"""Test and training speech from espeak-ng (a Debian package, called as a program).

espeak-ng reads a lone letter "A" as the article "uh"; single letters are
therefore written as their names ("ay", "bee") before synthesis (SSML
say-as would also work, but with ``-m`` espeak-ng 1.51 drops the voice
variant when speed and pitch are given).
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


class SynthesisError(RuntimeError):
    """espeak-ng is missing or failed."""


@dataclass(frozen=True)
class Voice:
    """An espeak-ng voice with speed (words per minute) and pitch (0..99)."""

    name: str
    speed_wpm: int = 160
    pitch: int = 50


def espeak_available() -> bool:
    return shutil.which("espeak-ng") is not None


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


def synthesize(text: str, voice: Voice, settings: AudioSettings) -> np.ndarray:
    """Speak ``text`` with espeak-ng; returns (n,) float32 at ``settings.sample_rate_hz``.

    Raises
    ------
    SynthesisError
        espeak-ng missing (Debian: apt-get install espeak-ng) or failing.
    """
    exe = shutil.which("espeak-ng")
    if exe is None:
        raise SynthesisError("espeak-ng is not installed (Debian: apt-get install -y espeak-ng)")
    # a file, not --stdout: the streamed WAV header carries no length
    with tempfile.TemporaryDirectory(prefix="espeak-") as tmp:
        path = os.path.join(tmp, "speech.wav")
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
            speakable(text),
        ]
        try:
            subprocess.run(cmd, capture_output=True, check=True, timeout=30)
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
            raise SynthesisError(f"espeak-ng failed for {text!r} with voice {voice.name}: {exc}") from None
        return read_wav(path, settings)


def random_voice(rng: np.random.Generator, names: list[str]) -> Voice:
    """A voice from ``names`` with random speed (130..200 wpm) and pitch (25..75)."""
    return Voice(str(rng.choice(names)), int(rng.integers(130, 201)), int(rng.integers(25, 76)))
