"""Offline grammar recognition with pocketsphinx 5, and the rejection step.

The grammar is :meth:`rtctl.protocol.language.CommandLanguage.jsgf` (the one language
definition) over a lexicon restricted to its words (:mod:`speech.lexicon`);
hypotheses are parsed with :meth:`CommandLanguage.parse`, so a partial
grammar path ("india alpha") fails to parse and is rejected.

Rejection (chosen by measurement, see speech/NOTES.md): pocketsphinx's own
scores (grammar path vs a free phone loop, acoustic score, posterior)
separated right from wrong hypotheses poorly in robot noise, so an
independent torch classifier (:mod:`speech.verifier`) must agree with every
hypothesised word; the confidence is its smallest word posterior.  The
acceptance threshold is asymmetric: "stop" needs less confidence (a missed
stop is worse than a false one), motion commands (go, jogs) more.
"""

from __future__ import annotations

import logging
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtctl.protocol.language import Command, CommandError, CommandKind, CommandLanguage
from speech.audio import to_pcm16
from speech.lexicon import write_dictionary
from speech.settings import RecognizerSettings

log = logging.getLogger(__name__)

# non-words in a segmentation; "(NULL)" marks the grammar's null transitions in the first pass's path
FILLERS = {"<s>", "</s>", "<sil>", "[NOISE]", "[SPEECH]", "NULL", "(NULL)"}
DEFAULT_VERIFIER = Path(__file__).resolve().parent / "weights" / "verifier.pt"


def _ln(density: float) -> float:
    """ln of a pocketsphinx score (the Python API returns exp(score)); an underflow (a score below
    ln 1e-308, only a very poor match) counts as -709."""
    return float(np.log(density)) if density > 1e-308 else -709.0


@dataclass(frozen=True)
class Recognition:
    """Result of one utterance.

    ``command`` is None when rejected; ``reason`` says why (``accepted``, ``no_hypothesis``,
    ``too_short``, ``low_confidence`` or a :class:`CommandError` code such as ``incomplete_target``).
    ``segments`` are the hypothesised words with their first and last 10 ms frame.
    """

    command: Command | None
    text: str
    confidence: float
    reason: str
    segments: tuple[tuple[str, int, int], ...]
    n_frames: int
    decode_ms: float
    # neural ensemble: the smallest network's own posterior of the command (1.0 otherwise)
    member_agreement: float = 1.0
    # neural engine: the largest posterior of a confusable twin of the best command ("AB9" for
    # "AB5") over the command's own (0.0 without twins, or for other engines)
    twin_ratio: float = 0.0
    # what the rejection judged, by name (pocketsphinx's phone loop: the worst word's ratio, ...; the
    # coordinate reader also names its best coordinate)
    evidence: tuple[tuple[str, float | str], ...] = ()

    @property
    def canonical(self) -> str | None:
        return self.command.canonical if self.command else None


class GrammarRecognizer:
    """pocketsphinx decoder for one :class:`CommandLanguage` at ``sample_rate_hz``.

    Parameters
    ----------
    verify : bool
        require the word verifier's agreement (False only to collect raw hypotheses for training).
    verifier_path : path or None
        verifier weights; default speech/weights/verifier.pt.
    lattice_rescoring : bool
        pocketsphinx's second pass over the word lattice ("bestpath"); False keeps the first pass's
        hypothesis.
    """

    def __init__(
        self,
        language: CommandLanguage,
        settings: RecognizerSettings,
        sample_rate_hz: int = 16000,
        verify: bool = True,
        verifier_path: str | Path | None = None,
        lattice_rescoring: bool = True,
    ):
        from pocketsphinx import Config, Decoder, get_model_path

        self.language = language
        self.settings = settings
        model = Path(get_model_path()) / "en-us"
        self._tmp = tempfile.TemporaryDirectory(prefix="rtctl-speech-")
        dict_path = Path(self._tmp.name) / "commands.dict"
        write_dictionary(language.vocabulary(), dict_path)
        self._config = dict(
            hmm=str(model / "en-us"),
            dict=str(dict_path),
            samprate=float(sample_rate_hz),
            loglevel="FATAL",
            lm=None,
            bestpath=bool(lattice_rescoring),
        )  # partial paths are logged as errors; we handle them
        self._decoder = self._grammar_decoder()
        self._idle_streams: list = []  # decoders of finished streams, reused (loading one takes ~0.1 s)
        self._heard: dict[int, int] = {}  # utterances each stream decoder has finished, by id()
        self.verifier = None
        self._loop = None
        if verify and settings.rejection == "phone_loop":
            # a second decoder: the free phone loop whose scores the grammar words must approach
            self._loop = Decoder(
                Config(
                    hmm=str(model / "en-us"),
                    allphone=str(model / "en-us-phone.lm.bin"),
                    dict=str(dict_path),
                    samprate=float(sample_rate_hz),
                    loglevel="FATAL",
                    lm=None,
                )
            )
        elif verify:
            from speech.verifier import Verifier

            path = Path(verifier_path) if verifier_path else DEFAULT_VERIFIER
            if not path.exists():
                raise ValueError(
                    f"word verifier weights {path} missing; make them with `rtctl train-denoiser`"
                )
            self.verifier = Verifier.load(path)

    def _grammar_decoder(self):
        from pocketsphinx import Config, Decoder

        d = Decoder(Config(**self._config))
        d.add_jsgf_string("grammar", self.language.jsgf())
        d.activate_search("grammar")
        return d

    def _segments(self, decoder=None) -> list[tuple[str, int, int]]:
        # "juliett(2)" is the second pronunciation of juliett: report the word
        return [
            (re.sub(r"\(\d+\)$", "", g.word), g.start_frame, g.end_frame)
            for g in (decoder or self._decoder).seg()
            if g.word not in FILLERS
        ]

    def open_stream(self, start_sample: int = 0) -> GrammarStream:
        """A grammar decode fed while the operator speaks (:class:`GrammarStream`), on a decoder of its own;
        ``start_sample``: where its audio starts in the caller's stream."""
        decoder = self._idle_streams.pop() if self._idle_streams else self._grammar_decoder()
        return GrammarStream(self, decoder, start_sample)

    def decode(self, samples: np.ndarray) -> tuple[str, list[tuple[str, int, int]], int]:
        """Grammar decode of (n,) float32: (words, word segments, frames)."""
        d = self._decoder
        d.start_utt()
        d.process_raw(to_pcm16(np.asarray(samples, dtype=np.float32)), no_search=False, full_utt=True)
        d.end_utt()
        hyp = d.hyp()
        segs = self._segments() if hyp is not None else []
        return " ".join(w for w, _, _ in segs), segs, d.n_frames()

    def _loop_phones(self, pcm: bytes) -> list[tuple[int, int, float]]:
        """The free phone loop's best path: (start frame, end frame, ln acoustic score) per phone."""
        d = self._loop
        d.start_utt()
        d.process_raw(pcm, full_utt=True)
        d.end_utt()
        return [(g.start_frame, g.end_frame, _ln(g.ascore)) for g in d.seg()] if d.hyp() is not None else []

    def word_ratios(self, samples: np.ndarray, words) -> list[float]:
        """Per word segment (start, end, ln acoustic score): its score minus the phone loop's over the
        same frames, in nats per 10 ms frame (pocketsphinx's scores are relative to each frame's best
        senone, so both are <= 0 and the loop is close to 0)."""
        phones = self._loop_phones(to_pcm16(np.asarray(samples, dtype=np.float32)))
        out = []
        for start, end, ln_score in words:
            loop = 0.0
            for ps, pe, pa in phones:  # the loop's phones pro rata of their overlap with the word
                overlap = min(end, pe) - max(start, ps) + 1
                if overlap > 0:
                    loop += pa * overlap / (pe - ps + 1)
            out.append((ln_score - loop) / max(1, end - start + 1))
        return out

    def _loop_decision(self, samples, command) -> tuple[float, tuple[tuple[str, float], ...]]:
        """(worst word ratio, evidence) for the last grammar decode's words."""
        words = [
            (g.start_frame, g.end_frame, _ln(g.ascore)) for g in self._decoder.seg() if g.word not in FILLERS
        ]
        ratios = self.word_ratios(samples, words)
        worst = min(ratios) if ratios else -1e9
        shortest_ms = min((e - s + 1) * 10.0 for s, e, _ in words) if words else 0.0
        mean = float(np.mean(ratios)) if ratios else -1e9
        evidence = (("loop_ratio_min", worst), ("loop_ratio_mean", mean), ("shortest_word_ms", shortest_ms))
        return worst, evidence

    def loop_threshold(self, command: Command) -> float:
        """Worst-word ratio needed to accept ``command`` (asymmetric: stop lowest)."""
        p = self.settings.phone_loop
        if command.kind is CommandKind.STOP:
            return p.min_ratio_stop
        if command.moves_arm:
            return p.min_ratio_motion
        if command.kind is CommandKind.TARGET:
            return p.min_ratio_target
        return p.min_ratio_control

    def align(self, samples: np.ndarray, text: str) -> list[tuple[str, int, int]]:
        """Forced alignment of ``text`` (vocabulary words) to (n,) audio: word segments."""
        d = self._decoder
        d.set_align_text(text)
        try:
            d.start_utt()
            d.process_raw(to_pcm16(np.asarray(samples, dtype=np.float32)), full_utt=True)
            d.end_utt()
            return self._segments() if d.hyp() is not None else []
        finally:
            d.activate_search("grammar")

    def threshold(self, command: Command) -> float:
        """Confidence needed to accept ``command`` (asymmetric policy)."""
        if command.kind is CommandKind.STOP:
            return self.settings.min_confidence_stop
        if command.moves_arm:
            return self.settings.min_confidence_motion
        return self.settings.min_confidence

    def recognize(self, samples: np.ndarray, raw: np.ndarray | None = None) -> Recognition:
        """Decode and decide one utterance, (n,) float32 at the decoder's rate; never raises for odd audio.

        ``raw`` is the audio before denoising: the verifier was trained on (and judges) undenoised
        audio, whatever front end feeds the decoder; default ``samples``.
        """
        t0 = time.perf_counter()
        text, segs, n_frames = self.decode(samples)

        evidence: tuple = ()

        def result(command, conf, reason):
            return Recognition(
                command, text, conf, reason, tuple(segs), n_frames, (time.perf_counter() - t0) * 1000.0,
                evidence=evidence,
            )

        if n_frames < self.settings.min_frames:
            return result(None, 0.0, "too_short")
        if not segs:
            return result(None, 0.0, "no_hypothesis")
        try:
            command = self.language.parse(text)
        except CommandError as err:
            return result(None, 0.0, err.code)
        if self._loop is not None:
            worst, evidence = self._loop_decision(samples, command)
            # reported as a confidence in (0, 1]: exp of the worst word's ratio
            conf = float(np.exp(max(worst, -50.0)))
            if worst < self.loop_threshold(command):
                return result(None, conf, "low_confidence")
            p = self.settings.phone_loop
            if command.kind is not CommandKind.STOP and dict(evidence)["shortest_word_ms"] < p.min_word_ms:
                return result(None, conf, "too_short_word")  # a stop is never held back by it
            return result(command, conf, "accepted")
        conf = (
            1.0 if self.verifier is None else self.verifier.agreement(samples if raw is None else raw, segs)
        )
        if conf < self.threshold(command):
            return result(None, conf, "low_confidence")
        return result(command, conf, "accepted")


# utterances a stream decoder must have heard before its live cepstral mean is trusted: from the
# model's initial mean, the first utterance of a session decoded in blocks was wrong (an espeak-ng
# "alpha bravo three" heard as "foxtrot bravo three"); pocketsphinx moves the mean at each utterance's end
WARM_UTTERANCES = 5


class GrammarStream:
    """pocketsphinx's grammar decode of audio fed as it arrives (``feed``), ended by ``finish``.

    Why: decoded after the end of speech, a coordinate waits 70-150 ms for pocketsphinx to go over the
    whole utterance; fed block by block while it is spoken, only the last block and the end of the
    utterance are left.  Fed in blocks, pocketsphinx normalises the cepstra with its running (live)
    mean, carried from the utterances this decoder heard before, instead of the utterance's own mean
    (``decode``): the hypotheses can differ (speech/NOTES.md measures it), and until the decoder has
    heard ``WARM_UTTERANCES`` utterances (``warm``) its mean is the model's, not this microphone's.
    ``start_sample`` and ``end_sample`` (stream sample indices) say which audio it has heard, so a caller
    uses it only for exactly that audio.
    """

    def __init__(self, owner: GrammarRecognizer, decoder, start_sample: int = 0):
        self._owner = owner
        self._d = decoder
        self.start_sample = start_sample
        self.end_sample = start_sample
        self._d.start_utt()
        self._open = True
        self.warm = owner._heard.get(id(decoder), 0) >= WARM_UTTERANCES

    def feed(self, samples: np.ndarray) -> None:
        """Decode the next (n,) float32 samples of the stream."""
        if self._open and samples.size:
            pcm = to_pcm16(np.asarray(samples, dtype=np.float32))
            try:
                self._d.process_raw(pcm, no_search=False, full_utt=False)
            except RuntimeError:
                self._open = False  # its decoder's state is unknown: dropped, never given back
                raise
            self.end_sample += samples.size

    def finish(self) -> tuple[str, list[tuple[str, int, int]], int]:
        """End the utterance: (words, word segments, frames) as :meth:`GrammarRecognizer.decode` gives them;
        the decoder goes back to its recognizer for the next stream."""
        if not self._open:
            raise RuntimeError("grammar stream already finished")
        self._d.end_utt()  # in live mode this also moves the decoder's cepstral mean
        self._open = False
        self._owner._heard[id(self._d)] = self._owner._heard.get(id(self._d), 0) + 1
        segs = self._owner._segments(self._d) if self._d.hyp() is not None else []
        out = (" ".join(w for w, _, _ in segs), segs, self._d.n_frames())
        self._owner._idle_streams.append(self._d)
        return out

    def close(self) -> None:
        """Give the decoder back without a result (the utterance went another way)."""
        if self._open:
            self.finish()
