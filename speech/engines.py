"""The recognition engine chosen in config ([speech.recognizer] engine): neural, pocketsphinx or both.

Every engine has ``recognize(samples, raw=None) -> Recognition`` and ``language``.

- ``neural``: :class:`speech.neural.NeuralRecognizer` (in-domain CTC network, grammar-constrained
  decoding, posterior confidence).
- ``pocketsphinx``: :class:`speech.recognizer.GrammarRecognizer` (JSGF grammar + word verifier).
- ``embedding``: :class:`speech.embedding.EmbeddingRecognizer` (a classifier on Google's speech
  embedding, trained on real speakers; coordinates through pocketsphinx's grammar decode).
- ``both``: :class:`AgreementRecognizer`: the neural engine decides; a command other than stop is
  accepted only when pocketsphinx decodes the same command; stop is accepted when either engine
  accepts it (a missed stop is worse than a false one).  pocketsphinx runs only when its opinion
  can change the outcome.
"""

from __future__ import annotations

import dataclasses
import time

from rtctl.protocol.language import CommandKind, CommandLanguage
from speech.choices import ENGINES  # the names live where a parser imports them cheaply


class AgreementRecognizer:
    """Neural primary, pocketsphinx agreement required (stop: either engine alone)."""

    def __init__(self, neural, pocketsphinx, agreement: str = "accepted"):
        """``agreement``: ``accepted`` (pocketsphinx must accept the same command) or ``hypothesis``
        (its grammar decode must name the same command, whatever its own rejection says)."""
        self.neural = neural
        self.pocketsphinx = pocketsphinx
        self.language = neural.language
        self.agreement = agreement

    def _pocketsphinx_says(self, p):
        if self.agreement == "accepted" or not p.text:
            return p.command
        try:
            return self.language.parse(p.text)
        except ValueError:
            return None

    def recognize(self, samples, raw=None):
        t0 = time.perf_counter()
        n = self.neural.recognize(samples, raw)
        if n.command is not None and n.command.kind is CommandKind.STOP:
            return n
        p = self.pocketsphinx.recognize(samples, raw)
        ms = (time.perf_counter() - t0) * 1000.0
        if n.command is None:
            if p.command is not None and p.command.kind is CommandKind.STOP:
                return dataclasses.replace(p, reason="accepted", decode_ms=ms)
            return dataclasses.replace(n, decode_ms=ms)
        if self._pocketsphinx_says(p) == n.command:
            return dataclasses.replace(n, decode_ms=ms)
        return dataclasses.replace(n, command=None, reason="engines_disagree", decode_ms=ms)


def build_recognizer(engine: str, language: CommandLanguage, settings, shared: dict | None = None):
    """The engine called ``engine`` for ``settings`` (SpeechSettings).

    ``shared``: a dict that caches the neural and pocketsphinx recognizers between calls (the
    benchmark builds several pipelines on one pair).

    Raises
    ------
    ValueError
        unknown engine, or weights missing / not loadable (names the file and the training command).
    """
    if engine not in ENGINES:
        raise ValueError(f"unknown recognition engine {engine!r}; choose one of {', '.join(ENGINES)}")
    cache = {} if shared is None else shared
    rate = settings.audio.sample_rate_hz

    def get(name):
        if name not in cache:
            if name == "embedding":
                from speech.embedding import EmbeddingRecognizer

                cache[name] = EmbeddingRecognizer(language, settings.recognizer, rate)
            elif name == "neural":
                from speech.neural import NeuralRecognizer

                cache[name] = NeuralRecognizer(language, settings.recognizer, rate)
            else:
                from speech.recognizer import GrammarRecognizer

                cache[name] = GrammarRecognizer(language, settings.recognizer, rate)
        return cache[name]

    if engine == "both":
        return AgreementRecognizer(get("neural"), get("pocketsphinx"), settings.recognizer.agreement)
    return get(engine)
