"""Utterances for training and benchmarking: commands, out-of-grammar speech, noisy mixtures.

Command texts come from :class:`rtctl.protocol.language.CommandLanguage` (the one
definition); out-of-grammar phrases are theatre talk, single grammar words
and partial grammar paths ("india alpha"), which must all be rejected.
Seeds and voices are split: training and tuning use
:data:`speech.training.synthesis.TUNING_VOICES` and noise seeds below
``HELD_OUT_SEED_BASE``; the reported benchmark uses the held-out ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtctl.protocol.language import Command, CommandLanguage
from speech.settings import AudioSettings
from speech.training.robot_noise import mix_at_snr, robot_noise
from speech.training.synthesis import Voice, random_voice, synthesize

HELD_OUT_SEED_BASE = 1_000_000

OUT_OF_GRAMMAR = [
    "the patient is ready",
    "hand me the needle please",
    "how long until we finish",
    "check the ultrasound image",
    "open the door",
    "that looks good to me",
    "can you move the lamp",
    "what time is it",
    "the weather is nice today",
    "hello doctor",
    "let me see the next slice",
    "is the template aligned",
    "pass the forceps",
    "turn the light off",
    "i think we are done",
    "please wait a moment",
    "call the anaesthetist",
    "where is the probe",
    "give me a minute",
    "record the dose",
    "seed count is fine",
    "bring the cart closer",
    "we need more gel",
    "the image is blurry",
]
PARTIAL_COMMANDS = [
    "india alpha",
    "alpha bravo",
    "charlie",
    "kilo mike",
    "three",
    "delta seven",
    "show",
    "path",
    "echo echo",
    "lima",
]
BABBLE_TEXTS = [
    "we should probably check the numbers again before lunch",
    "the meeting was moved to thursday afternoon",
    "i left my coffee in the other room",
    "did anyone see where the chart went",
    "they said the results look fine",
    "traffic was terrible on the way in this morning",
]


@dataclass(frozen=True)
class Clip:
    """One mixture: ``noisy`` (n,) float32, ``clean`` speech placed in it, the truth, SNR in dB."""

    noisy: np.ndarray
    clean: np.ndarray
    text: str
    command: Command | None  # None: out-of-grammar speech or noise only
    snr_db: float
    voice: str


def babble_bank(settings: AudioSettings, voices: list[str], rng: np.random.Generator) -> list[np.ndarray]:
    """Synthesised background talkers (different sentences than the commands)."""
    return [synthesize(t, random_voice(rng, voices), settings) for t in BABBLE_TEXTS]


def make_clip(
    text: str,
    command: Command | None,
    voice: Voice,
    snr_db: float,
    noise_seed: int,
    settings: AudioSettings,
    bank: list[np.ndarray],
    lead_s: float = 0.5,
    tail_s: float = 0.3,
) -> Clip:
    """Synthesize ``text`` (empty: noise only), place it after ``lead_s`` of noise, mix at ``snr_db``."""
    rate = settings.sample_rate_hz
    rng = np.random.default_rng(noise_seed)
    speech = synthesize(text, voice, settings) if text else np.zeros(int(0.8 * rate), np.float32)
    clean = np.concatenate(
        [np.zeros(int(lead_s * rate), np.float32), speech, np.zeros(int(tail_s * rate), np.float32)]
    )
    noise = robot_noise(clean.size, rate, rng, bank)
    if text:
        noisy = mix_at_snr(clean, noise, snr_db, rate)
    else:  # noise only: at the level speech would have had at this SNR (speech RMS ~ 0.1)
        noisy = (clean + noise * 0.1 / 10 ** (snr_db / 20)).astype(np.float32)
    return Clip(
        noisy=np.clip(noisy, -1, 1), clean=clean, text=text, command=command, snr_db=snr_db, voice=voice.name
    )


def sample_commands(language: CommandLanguage, n: int, rng: np.random.Generator) -> list[Command]:
    """``n`` commands: half targets, half control words (so short words are well represented)."""
    commands = language.all_commands()
    targets = [c for c in commands if c.column]
    controls = [c for c in commands if not c.column]
    out = []
    for k in range(n):
        pool = targets if k % 2 == 0 else controls
        out.append(pool[int(rng.integers(len(pool)))])
    return out
