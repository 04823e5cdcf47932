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
        self.front_end = front_end or settings.denoise.front_end
        self.engine = engine or settings.recognizer.engine
        self.denoise = build_front_end(self.front_end, settings)
        self.recognizer = build_recognizer(self.engine, language, settings, shared)

    def process(self, samples: np.ndarray) -> PipelineResult:
        """(n,) float32 at the configured rate -> result (never raises for odd audio content)."""
        t0 = time.perf_counter()
        clean = self.denoise(samples)
        t1 = time.perf_counter()
        rec = self.recognizer.recognize(clean, raw=samples)
        return PipelineResult(rec, self.front_end, (t1 - t0) * 1000.0, rec.decode_ms, self.engine)
