"""Offline grammar recognition with pocketsphinx 5, and the rejection step.

The grammar is :meth:`rtctl.language.CommandLanguage.jsgf` (the one language
definition); hypotheses are parsed with :meth:`CommandLanguage.parse`, so a
partial grammar path ("india alpha") fails to parse and is rejected.

Rejection (chosen by measurement, see speech/NOTES.md): each utterance is
decoded twice, once constrained by the grammar and once by a free phone
loop (pocketsphinx's allphone search with its phone bigram).  The phone loop
is the garbage model: for in-grammar speech the grammar path scores almost
as well as the best phone sequence; for other speech, noise or a partial
command the grammar path is forced through wrong phones and scores far
worse.  The per-frame log-likelihood ratio, mapped through a logistic,
is the confidence.  The acceptance threshold is asymmetric: "stop" needs
less confidence (a missed stop is worse than a false one), motion commands
(go, jogs) more.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtctl.language import Command, CommandError, CommandKind, CommandLanguage
from speech.audio import to_pcm16
from speech.confidence import FILLERS as CONFIDENCE_FILLERS
from speech.confidence import ConfidenceModel, decoder_features
from speech.lexicon import write_dictionary
from speech.settings import RecognizerSettings

log = logging.getLogger(__name__)

FRAME_S = 0.01  # pocketsphinx feature frame
FILLERS = CONFIDENCE_FILLERS


@dataclass(frozen=True)
class Recognition:
    """Result of one utterance.

    ``command`` is None when rejected; ``reason`` says why (``accepted``, ``no_hypothesis``,
    ``too_short``, ``low_confidence`` or a :class:`CommandError` code such as ``incomplete_target``).
    ``features`` are the decoder measurements the confidence was computed from.
    """

    command: Command | None
    text: str
    confidence: float
    reason: str
    features: dict
    n_frames: int
    decode_ms: float

    @property
    def canonical(self) -> str | None:
        return self.command.canonical if self.command else None


class GrammarRecognizer:
    """pocketsphinx decoder for one :class:`CommandLanguage` at ``sample_rate_hz``."""

    def __init__(self, language: CommandLanguage, settings: RecognizerSettings, sample_rate_hz: int = 16000,
                 confidence_model: "ConfidenceModel | None" = None):
        from pocketsphinx import Config, Decoder, get_model_path

        self.language = language
        self.settings = settings
        model = Path(get_model_path()) / "en-us"
        self._tmp = tempfile.TemporaryDirectory(prefix="rtctl-speech-")
        dict_path = Path(self._tmp.name) / "commands.dict"
        write_dictionary(language.vocabulary(), dict_path)
        config = Config(hmm=str(model / "en-us"), dict=str(dict_path), samprate=float(sample_rate_hz),
                        loglevel="ERROR", lm=None)
        self._decoder = Decoder(config)
        self._decoder.add_jsgf_string("grammar", language.jsgf())
        self._decoder.add_allphone_file("phones", str(model / "en-us-phone.lm.bin"))
        self.confidence_model = confidence_model or ConfidenceModel.default()

    def _decode(self, search: str, pcm: bytes) -> tuple[str, float, int, list, float]:
        """(hypothesis, log path score, frames, word segments, posterior) of one search."""
        d = self._decoder
        d.activate_search(search)
        d.start_utt()
        d.process_raw(pcm, no_search=False, full_utt=True)
        d.end_utt()
        hyp = d.hyp()
        if hyp is None:
            return "", float("nan"), d.n_frames(), [], 0.0
        segs = [(g.word, g.start_frame, g.end_frame, g.ascore, g.prob) for g in d.seg()]
        return hyp.hypstr, math.log(max(hyp.score, 1e-300)), d.n_frames(), segs, float(hyp.prob)

    def threshold(self, command: Command) -> float:
        """Confidence needed to accept ``command`` (asymmetric policy)."""
        if command.kind is CommandKind.STOP:
            return self.settings.min_confidence_stop
        if command.moves_arm:
            return self.settings.min_confidence_motion
        return self.settings.min_confidence

    def recognize(self, samples: np.ndarray) -> Recognition:
        """Decode one utterance, (n,) float32 at the decoder's rate; never raises for odd audio."""
        t0 = time.perf_counter()
        pcm = to_pcm16(np.asarray(samples, dtype=np.float32))
        text, g_score, n_frames, segs, prob = self._decode("grammar", pcm)
        words = [w for w in text.split() if w not in FILLERS]
        text = " ".join(words)

        def result(command, conf, reason, feats=None):
            return Recognition(command, text, conf, reason, feats or {}, n_frames,
                               (time.perf_counter() - t0) * 1000.0)

        if n_frames < self.settings.min_frames:
            return result(None, 0.0, "too_short")
        if not words:
            return result(None, 0.0, "no_hypothesis")
        _, p_score, _, _, _ = self._decode("phones", pcm)
        feats = decoder_features(segs, g_score, p_score, n_frames, prob)
        conf = self.confidence_model.confidence(feats)
        try:
            command = self.language.parse(text)
        except CommandError as err:
            return result(None, conf, err.code, feats)
        if conf < self.threshold(command):
            return result(None, conf, "low_confidence", feats)
        return result(command, conf, "accepted", feats)
