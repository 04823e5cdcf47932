"""Endpointing: cut utterances out of continuous audio by frame energy against a tracked noise floor.

A frame (``frame_ms``) is voiced when its energy is ``threshold_db`` above
the noise floor (8 dB: with 10 dB only 57 % of commands at 10 dB SNR came out in
one piece; the lower threshold cuts more noise bursts, which the recognizer
rejects, and the speech node joins the pieces noise still splits, see
``speech.node``).  The floor follows the quietest level: it drops at once
to a quieter frame and rises with time constant ``noise_adapt_s`` during
unvoiced frames, so a servo that keeps running becomes the floor instead of
an endless utterance.  An utterance starts at the first voiced frame and
ends after ``hangover_ms`` without voiced frames.

Hangover: 200 ms by default.  The pauses inside one command ("alpha | alpha
| three", stop closures like the "t" in "delta") are shorter than about
150 ms for espeak-ng and for careful speakers, so 200 ms keeps a command in
one piece; each extra millisecond of hangover is a millisecond of latency
between end of speech and the published command, whose budget is 300 ms.
Utterances also keep ``pre_roll_ms`` of audio before the onset (the
leading noise spectral subtraction estimates from, Eq 13) and are cut at
``max_utterance_s``.  Voiced runs shorter than ``min_speech_ms`` (clicks,
relay snaps) are dropped.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from speech.settings import EndpointSettings


@dataclass(frozen=True)
class Utterance:
    """Audio of one utterance, (n,) float32, with times in seconds of the input stream.

    ``speech_end_s`` is when the last voiced frame ended (end of speech);
    ``emitted_s`` when the endpointer decided (speech_end_s + hangover).
    """

    samples: np.ndarray
    start_s: float
    speech_end_s: float
    emitted_s: float


class Endpointer:
    """Streaming endpointer: ``push(block)`` yields finished :class:`Utterance` objects."""

    def __init__(self, settings: EndpointSettings, rate_hz: int = 16000):
        self.s = settings
        self.rate_hz = rate_hz
        self.frame = max(1, int(round(settings.frame_ms * rate_hz / 1000.0)))
        self._pending = np.zeros(0, dtype=np.float32)
        self._pre: collections.deque[np.ndarray] = collections.deque(
            maxlen=max(1, int(round(settings.pre_roll_ms / settings.frame_ms)))
        )
        self._floor_db: float | None = None
        self._frames_seen = 0
        self._utt: list[np.ndarray] | None = None
        self._utt_start = 0
        self._last_voiced = 0
        self._voiced_frames = 0
        self._rise = settings.frame_ms / 1000.0 / settings.noise_adapt_s  # per-frame smoothing factor

    @property
    def in_speech(self) -> bool:
        return self._utt is not None

    @property
    def onset_s(self) -> float | None:
        """Where the open utterance starts (its pre-roll included), in seconds of the stream; None between
        utterances."""
        return self._t(self._utt_start) if self._utt is not None else None

    @property
    def last_voiced_end_s(self) -> float | None:
        """Where the open utterance's last voiced frame ends (s of the stream): its end of speech so far;
        None between utterances."""
        return self._t(self._last_voiced + 1) if self._utt is not None else None

    @property
    def consumed_samples(self) -> int:
        """Samples of the stream the endpointer has judged (whole frames; the rest waits for more)."""
        return self._frames_seen * self.frame

    def _t(self, frames: int) -> float:
        return frames * self.frame / self.rate_hz

    def _finish(self) -> Utterance | None:
        utt, self._utt = self._utt, None
        voiced_ms = self._voiced_frames * self.s.frame_ms
        if utt is None or voiced_ms < self.s.min_speech_ms:
            return None
        # keep the hangover audio: it carries the tail of the last word and trailing noise
        return Utterance(
            np.concatenate(utt),
            self._t(self._utt_start),
            self._t(self._last_voiced + 1),
            self._t(self._frames_seen),
        )

    def _frame(self, x: np.ndarray) -> Utterance | None:
        e_db = 10.0 * np.log10(float(np.mean(x.astype(np.float64) ** 2)) + 1e-12)
        if self._floor_db is None:
            self._floor_db = e_db
        voiced = e_db > self._floor_db + self.s.threshold_db
        out = None
        if self._utt is None:
            if voiced:
                self._utt = list(self._pre) + [x]
                self._utt_start = self._frames_seen - len(self._pre)
                self._last_voiced = self._frames_seen
                self._voiced_frames = 1
            else:
                self._pre.append(x)
        else:
            self._utt.append(x)
            if voiced:
                self._last_voiced = self._frames_seen
                self._voiced_frames += 1
            silent_ms = (self._frames_seen - self._last_voiced) * self.s.frame_ms
            too_long = (
                self._frames_seen - self._utt_start
            ) * self.s.frame_ms >= self.s.max_utterance_s * 1000
            if silent_ms >= self.s.hangover_ms or too_long:
                self._frames_seen += 1
                out = self._finish()
                self._frames_seen -= 1
                self._pre.clear()
        # the floor: down at once, up slowly, and only from frames that are not speech
        if e_db < self._floor_db:
            self._floor_db = e_db
        elif not voiced:
            self._floor_db += self._rise * (e_db - self._floor_db)
        elif self._utt is not None and (self._frames_seen - self._utt_start) * self.s.frame_ms > 2000:
            # a long voiced run is more likely machinery than speech: let the floor creep up
            self._floor_db += 0.1 * self._rise * (e_db - self._floor_db)
        self._frames_seen += 1
        return out

    def push(self, block: np.ndarray) -> Iterator[Utterance]:
        """Feed (n,) float32 audio; yields utterances that ended inside it."""
        data = np.concatenate([self._pending, np.asarray(block, dtype=np.float32)])
        n = data.size // self.frame
        for i in range(n):
            u = self._frame(data[i * self.frame : (i + 1) * self.frame])
            if u is not None:
                yield u
        self._pending = data[n * self.frame :]

    def flush(self) -> Iterator[Utterance]:
        """End of stream: an utterance still open is finished."""
        if self._utt is not None:
            u = self._finish()
            if u is not None:
                yield u


def utterances(
    blocks: Iterable[np.ndarray], settings: EndpointSettings, rate_hz: int = 16000
) -> Iterator[Utterance]:
    """All utterances in a stream of blocks (then flushed)."""
    ep = Endpointer(settings, rate_hz)
    for b in blocks:
        yield from ep.push(b)
    yield from ep.flush()
