"""Shared fixtures of the speech tests: settings, the language, synthesised speech (espeak-ng)."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import load_config
from rtctl.protocol.language import CommandLanguage
from speech.training.synthesis import Voice, espeak_available, synthesize

RATE_HZ = 16000


@pytest.fixture(scope="session")
def espeak():
    """Skip a test that synthesises speech when espeak-ng is missing (.ci/setup installs it)."""
    if not espeak_available():
        pytest.skip("espeak-ng not installed (.ci/setup installs it)")


@pytest.fixture(scope="session")
def config():
    return load_config()


@pytest.fixture(scope="session")
def settings(config):
    return config.speech


@pytest.fixture(scope="session")
def language(config):
    return CommandLanguage.from_config(config)


@pytest.fixture(scope="session")
def say(settings, espeak):
    """``say(text)`` -> espeak-ng speech with 0.5 s leading and 0.3 s trailing floor noise, (n,) float32."""
    cache: dict[str, np.ndarray] = {}

    def _say(text: str) -> np.ndarray:
        if text not in cache:
            x = synthesize(text, Voice("en-us", 160, 50), settings.audio)
            rng = np.random.default_rng(len(text))
            floor = 10 ** (settings.audio.noise_floor_dbfs / 20)
            pad = lambda n: (floor * rng.standard_normal(n)).astype(np.float32)  # noqa: E731
            cache[text] = np.concatenate([pad(8000), x, pad(4800)])
        return cache[text]

    return _say


@pytest.fixture(scope="session")
def recognizer(language, settings):
    from speech.recognizer import GrammarRecognizer

    return GrammarRecognizer(language, settings.recognizer, settings.audio.sample_rate_hz)
