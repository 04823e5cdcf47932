"""One utterance through the speech chain: denoise (chosen front end) -> recognise (chosen engine) ->
decision.

The same object serves `rtctl recognize`, the `rtctl listen` node and the
benchmark, so what is measured is what runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from rtctl.protocol.extras import require_extra
from rtctl.protocol.language import CommandLanguage
from speech.engines import build_recognizer
from speech.front_end import build_front_end
from speech.recognizer import Recognition
from speech.settings import SpeechSettings


@dataclass(frozen=True)
class PipelineResult:
    """Recognition of one utterance with the time spent denoising and decoding (ms, wall clock)."""

    recognition: Recognition
    front_end: str
    denoise_ms: float
    decode_ms: float
    engine: str = "neural"

    @property
    def latency_ms(self) -> float:
        return self.denoise_ms + self.decode_ms

    def as_json(self) -> dict:
        r = self.recognition
        return {
            "command": r.canonical,
            "text": r.text,
            "confidence": round(r.confidence, 4),
            "latency_ms": round(self.latency_ms, 2),
            "reason": r.reason,
            "front_end": self.front_end,
            "engine": self.engine,
            "denoise_ms": round(self.denoise_ms, 2),
            "decode_ms": round(self.decode_ms, 2),
        }


class VoicePipeline:
    """Denoiser + recognizer for one language and settings.

    Parameters
    ----------
    front_end : str or None
        raw | spectral | bp | fusion | enhancer; None = ``settings.denoise.front_end``.
    engine : str or None
        neural | pocketsphinx | both; None = ``settings.recognizer.engine``.
    shared : dict or None
        cache of loaded recognizers shared between pipelines (the benchmark compares front ends
        and engines on one pair of decoders).
    """

    def __init__(
        self,
        settings: SpeechSettings,
        language: CommandLanguage,
        front_end: str | None = None,
        engine: str | None = None,
        shared: dict | None = None,
    ):
        require_extra("speech recognition", "speech")
        self.settings = settings
        self.language = language
        self.front_end = front_end or settings.denoise.front_end
        self.engine = engine or settings.recognizer.engine
        self.denoise = build_front_end(self.front_end, settings)
        self.recognizer = build_recognizer(self.engine, language, settings, shared)

    def grammar_stream(self, start_sample: int = 0):
        """A pocketsphinx grammar decode to feed with the stream while an utterance is spoken (see
        ``process(decoded=)``), or None: only the embedding engine takes one, and only on raw audio (the
        stream hears the microphone's samples, not a denoised utterance)."""
        opener = getattr(self.recognizer, "open_grammar_stream", None)
        return opener(start_sample) if opener is not None and self.front_end == "raw" else None

    @property
    def hears_stop_early(self) -> bool:
        """Whether :meth:`stop_posterior` works: only the embedding engine's classifier gives one."""
        return hasattr(self.recognizer, "stop_posterior")

    def stop_posterior(self, samples: np.ndarray) -> float:
        """P(stop) of (n,) float32 audio (denoised by the front end first) by the engine's classifier alone,
        for the speech node's early stop; ValueError for an engine without one (:attr:`hears_stop_early`)."""
        if not self.hears_stop_early:
            raise ValueError(f"the {self.engine} engine gives no stop posterior")
        return self.recognizer.stop_posterior(self.denoise(samples))

    def process(self, samples: np.ndarray, decoded=None) -> PipelineResult:
        """(n,) float32 at the configured rate -> result (never raises for odd audio content).

        ``decoded``: a callable giving the grammar decode of exactly ``samples`` from a stream of
        :meth:`grammar_stream` (finished only if the decision needs it), or None."""
        t0 = time.perf_counter()
        clean = self.denoise(samples)
        t1 = time.perf_counter()
        if decoded is None:
            rec = self.recognizer.recognize(clean, raw=samples)
        else:
            rec = self.recognizer.recognize(clean, raw=samples, decoded=decoded)
        return PipelineResult(rec, self.front_end, (t1 - t0) * 1000.0, rec.decode_ms, self.engine)
