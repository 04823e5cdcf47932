"""The speech node: audio -> endpointing -> denoise -> recognise -> seed/voice/command on Zenoh.

``main(conf, ...)`` follows the zenoh-python node shape: it opens the
session (`rtctl listen`: the operator's login), declares the node's liveliness token
(``seed/alive/operator/speech`` under the ACL) and a
publisher, and publishes one :class:`rtctl.protocol.messages.VoiceCommandMessage`
per accepted utterance.  Rejected utterances publish nothing (logged).

Sequence numbers start at the wall-clock time in milliseconds and count up,
so a restarted node never reuses a sequence number the gateway has already
seen (it dedupes by seq per sender).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from types import SimpleNamespace

import numpy as np

from rtctl.protocol.bus import Keys
from rtctl.protocol.language import CommandKind
from rtctl.protocol.messages import VoiceCommandMessage, encode
from speech.endpointing import Endpointer
from speech.pipeline import PipelineResult, VoicePipeline
from speech.recognizer import Recognition

log = logging.getLogger(__name__)

# rejection reasons that mean "no speech in this piece" (anything else was heard as some speech)
NOT_SPEECH = frozenset({"noise", "too_short"})


@dataclass(frozen=True)
class Published:
    """What the node did with one utterance (``message`` is None when it was rejected)."""

    result: PipelineResult
    message: VoiceCommandMessage | None
    end_of_speech_to_publish_ms: float  # hangover + denoise + decode(s), on this machine
    pieces: int = 1  # endpointed pieces the decided audio spans (> 1: joined to rejected ones before it)
    joined: bool = False  # decided on the piece with stream audio before it (rejected pieces, context)
    after_rejected: int = 0  # rejected pieces it followed within merge_gap_ms (0: a piece on its own)
    # pocketsphinx's work on this piece while it was spoken (decode_while_speaking), ms: not in
    # end_of_speech_to_publish_ms, but it must keep up with the audio for that figure to hold
    streamed_ms: float = 0.0
    # where the endpointer put the end of speech, in seconds of the stream (of the last piece it spans)
    speech_end_s: float = 0.0


def wav_blocks(
    samples: np.ndarray, block: int, rate_hz: int, realtime: bool = False, stop: threading.Event | None = None
) -> Iterable[np.ndarray]:
    """Cut a file's samples into microphone-sized blocks (paced in real time when ``realtime``)."""
    stop = stop or threading.Event()
    start = time.monotonic()
    for k, i in enumerate(range(0, samples.size, block)):
        if stop.is_set():
            return
        if realtime:  # wait until this block would have arrived from a microphone
            delay = start + k * block / rate_hz - time.monotonic()
            if delay > 0:
                stop.wait(delay)
        yield samples[i : i + block]


class SpeechNode:
    """Runs blocks through the endpointer and pipeline; publishes via ``publish(bytes)``.

    Noise splits commands: a servo burst or a weak stop closure ends an utterance in the middle of
    "echo | foxtrot three", and a weak first word may never make a piece at all.  So each piece is
    first decoded with the stream audio before it: back to the start of the rejected pieces it
    follows within ``[speech.endpoint] merge_gap_ms`` of each other, and at least
    ``join_context_ms`` back, never more than ``max_utterance_s`` in all; if that yields no command,
    the piece alone is decoded, as a plain endpointer node would.  Audio up to the end of a piece
    that made a command is used up: no later decode reaches back into it, so no audio yields two
    commands.  A piece decided alone right after a rejected piece that was speech gives only stop
    (``after_speech_stop_only``): it is most likely the tail of something longer, as the last word of
    a split coordinate.  Speech is any rejection but ``NOT_SPEECH`` (only the embedding engine says
    "noise"; for the other engines every rejected piece counts as speech, the cautious side).

    ``decode_while_speaking``: from a piece's onset, pocketsphinx is fed the audio each decode of it would
    start from (the piece alone, and joined), so that after the end of speech only the last block is left
    to decode; a decode uses its stream only when the stream heard exactly its samples and its decoder
    has adapted to the microphone (``GrammarStream.warm``), otherwise it decodes whole as before.

    Early stop (``early_stop_check_ms`` > 0, pipelines with :attr:`VoicePipeline.hears_stop_early`): noise
    can keep an utterance open long after the operator stopped speaking, and a stop must not wait for it.
    So the open utterance's audio so far is classified every ``early_stop_check_ms``; when
    ``early_stop_checks`` checks in a row give P(stop) >= ``min_confidence_early_stop``, stop is published
    at once, the utterance's audio is used up, and when it ends it is not decoded (reason
    ``after_early_stop``: anything said after a stop in the same breath is not taken; the arm is stopped
    and only the safety officer can reset it).
    """

    def __init__(
        self,
        pipeline: VoicePipeline,
        publish: Callable[[bytes], None],
        sender: str = "speech",
        first_seq: int | None = None,
    ):
        s = pipeline.settings
        self.pipeline = pipeline
        self.publish = publish
        self.sender = sender
        self.rate_hz = s.audio.sample_rate_hz
        self.hangover_s = s.endpoint.hangover_ms / 1000.0
        self.endpointer = Endpointer(s.endpoint, self.rate_hz)
        self.seq = int(time.time() * 1000) if first_seq is None else first_seq
        self.merge_gap_s = s.endpoint.merge_gap_ms / 1000.0
        self.max_window_s = s.endpoint.max_utterance_s
        # the stream's last max_window_s of audio, ending at sample _recent_end of the stream
        self._recent = np.zeros(0, dtype=np.float32)
        self._recent_end = 0
        # rejected pieces a following piece may join: (Utterance, whether it was heard as speech)
        self._rejected: list[tuple[object, bool]] = []
        self.after_speech_stop_only = s.endpoint.after_speech_stop_only
        self.context_s = s.endpoint.join_context_ms / 1000.0
        self.join_min_confidence = s.endpoint.join_min_confidence
        self._used_s = 0.0  # stream time up to which audio has made a published command
        # pocketsphinx fed while a piece is spoken: "alone" from its onset, "joined" from where its joined
        # decode would start; used only when the decode's audio turns out to be exactly what they heard
        self.decode_while_speaking = s.endpoint.decode_while_speaking
        self._streams: dict = {}
        self._streams_onset: float | None = None
        self._streamed_ms = 0.0  # work of the open piece's streams so far
        # early stop: checks of the open utterance (onset, checks in a row that heard stop, next check's
        # stream time); the onset of an utterance that gave an early stop (its end is not decoded)
        hears = bool(getattr(pipeline, "hears_stop_early", False))
        self.early_stop_s = s.endpoint.early_stop_check_ms / 1000.0 if hears else 0.0
        self.early_stop_checks = s.endpoint.early_stop_checks
        self.min_early_stop = s.recognizer.embedding.min_confidence_early_stop
        self._first_voiced_s = s.endpoint.pre_roll_ms / 1000.0  # after an onset (its pre-roll)
        self._watch: tuple[float, int, float] | None = None
        self._stopped_onset: float | None = None

    def _remember(self, block: np.ndarray) -> None:
        keep = int(self.max_window_s * self.rate_hz) + block.size
        self._recent = np.concatenate([self._recent, np.asarray(block, dtype=np.float32)])[-keep:]
        self._recent_end += block.size

    def _sample(self, t_s: float) -> int:
        return int(round(t_s * self.rate_hz))

    def _stream_audio(self, start_s: float, end_s: float) -> np.ndarray:
        """The stream's samples between two stream times (s), as far as they are still kept."""
        return self._samples_between(self._sample(start_s), self._sample(end_s))

    def _samples_between(self, i0: int, i1: int) -> np.ndarray:
        first = self._recent_end - self._recent.size
        i0 = max(i0, first) - first
        i1 = min(i1, self._recent_end) - first
        return self._recent[i0:max(i0, i1)]

    def _joined_start_s(self, utt, chain) -> float:
        """Where the decode of ``utt`` with the stream audio before it starts (s): the rejected pieces it
        joins, ``join_context_ms``, never audio already used nor more than ``max_utterance_s``."""
        start_s = chain[0][0].start_s if chain else utt.start_s
        if self.context_s > 0:
            start_s = min(start_s, utt.start_s - self.context_s)
        return max(start_s, self._used_s, utt.emitted_s - self.max_window_s)

    def _close_streams(self) -> None:
        for stream in self._streams.values():
            stream.close()
        self._streams, self._streams_onset, self._streamed_ms = {}, None, 0.0

    def _follow(self) -> None:
        """While a piece is spoken, feed pocketsphinx with it (streams opened at its onset)."""
        ep = self.endpointer
        if not self.decode_while_speaking or not ep.in_speech or ep.onset_s == self._stopped_onset:
            if self._streams:  # the endpointer dropped the piece (too short): nothing will ask for them
                self._close_streams()
            return
        now = ep.consumed_samples
        if self._streams_onset != ep.onset_s:
            self._close_streams()
            piece = SimpleNamespace(start_s=ep.onset_s, emitted_s=now / self.rate_hz)  # its end: unknown
            chain = self._joinable(piece) if self.merge_gap_s > 0 else []
            starts = {"alone": piece.start_s}
            joined_s = self._joined_start_s(piece, chain)
            if joined_s < piece.start_s - 0.05:
                starts["joined"] = joined_s
            opener = getattr(self.pipeline, "grammar_stream", None)
            kept_from = self._recent_end - self._recent.size
            for name, start_s in starts.items():
                if self._sample(start_s) < kept_from:  # its start is no longer kept: decoded whole later
                    continue
                stream = opener(self._sample(start_s)) if opener is not None else None
                if stream is None:  # this engine or front end cannot stream
                    self.decode_while_speaking = False
                    self._close_streams()
                    return
                self._streams[name] = stream
            self._streams_onset = ep.onset_s
        t0 = time.perf_counter()
        try:
            for stream in self._streams.values():
                stream.feed(self._samples_between(stream.end_sample, now))
        except RuntimeError as exc:  # pocketsphinx refused a block: this piece is decoded whole
            log.warning("grammar stream failed (%s); the piece will be decoded whole", exc)
            self._streams = {}  # its decoders are not given back: their state is unknown
            return
        self._streamed_ms += (time.perf_counter() - t0) * 1000.0

    def _process(self, samples: np.ndarray, decoded) -> PipelineResult:
        if decoded is None:
            return self.pipeline.process(samples)
        return self.pipeline.process(samples, decoded=decoded)

    def _streamed(self, name: str, start_s: float, end_s: float):
        """The decode of the stream's audio from start_s to end_s by the stream ``name``, as a callable, when
        that stream heard exactly that audio's start (it is fed the rest on the call); else None."""
        stream = self._streams.get(name)
        i0, i1 = self._sample(start_s), self._sample(end_s)
        if stream is None or stream.start_sample != i0 or stream.end_sample > i1:
            return None
        if not getattr(stream, "warm", True):  # its cepstral mean has not adapted yet: decode whole
            return None

        def finish():
            stream.feed(self._samples_between(stream.end_sample, i1))
            return stream.finish()

        return finish

    def _joinable(self, utt) -> list:
        """The rejected pieces ``utt`` joins: each within merge_gap_s of the next, all in the window."""
        chain = []
        nxt = utt
        for prev, heard in reversed(self._rejected):
            too_far = nxt.start_s - prev.emitted_s > self.merge_gap_s
            if too_far or utt.emitted_s - prev.start_s > self.max_window_s:
                break
            chain.insert(0, (prev, heard))
            nxt = prev
        return chain

    def _a_tail(self, rec, chain) -> bool:
        """A command other than stop from a piece decided alone right after rejected speech: most likely
        the tail of a longer utterance (a coordinate the endpointer split), so not taken."""
        if not self.after_speech_stop_only or rec.command is None or rec.command.kind is CommandKind.STOP:
            return False
        return any(heard for _, heard in chain)

    def _joined_accepted(self, rec) -> bool:
        """A joined decode is a second chance at the audio: its command may need more confidence."""
        if rec.command is None:
            return False
        return rec.command.kind is CommandKind.STOP or rec.confidence >= self.join_min_confidence

    def _decide(self, utt) -> tuple[PipelineResult, int, bool, int]:
        """(result, pieces, joined, after_rejected): first the piece with the stream audio before it (the
        rejected pieces it joins, ``join_context_ms``), then the piece alone."""
        chain = self._joinable(utt) if self.merge_gap_s > 0 else []
        start_s = self._joined_start_s(utt, chain)
        joined = None
        if start_s < utt.start_s - 0.05:  # at least 50 ms more than the piece: worth a decode
            joined = self._process(self._stream_audio(start_s, utt.emitted_s),
                                   self._streamed("joined", start_s, utt.emitted_s))
            if self._joined_accepted(joined.recognition):
                self._rejected = []
                self._used_s = utt.emitted_s
                return joined, len(chain) + 1, True, len(chain)
        alone = self._process(utt.samples, self._streamed("alone", utt.start_s, utt.emitted_s))
        rec = alone.recognition
        if self._a_tail(rec, chain):
            alone = replace(alone, recognition=replace(rec, command=None, reason="after_rejected_speech"))
        if alone.recognition.command is not None:
            self._rejected = []
            self._used_s = utt.emitted_s
        else:
            self._rejected = chain + [(utt, rec.reason not in NOT_SPEECH)]
        if joined is not None:  # both decodes before this command or rejection count
            alone = replace(alone, denoise_ms=alone.denoise_ms + joined.denoise_ms,
                            decode_ms=alone.decode_ms + joined.decode_ms)
        return alone, 1, False, len(chain)

    def _send(self, rec, audio_end_wall: float, how: str = "") -> VoiceCommandMessage:
        msg = VoiceCommandMessage(
            seq=self.seq,
            text=rec.text,
            sender=self.sender,
            command=rec.canonical,
            confidence=round(rec.confidence, 4),
            audio_end_time_s=audio_end_wall,
        )
        self.seq += 1
        self.publish(encode(msg))
        log.info("published %s (%r, confidence %.2f, seq %d%s)", msg.command, msg.text, msg.confidence,
                 msg.seq, how)
        return msg

    def _watch_for_stop(self, wall_s: float) -> Published | None:
        """The early stop's check of the open utterance, when one is due; the Published stop, or None."""
        ep = self.endpointer
        if self.early_stop_s <= 0 or not ep.in_speech or ep.onset_s == self._stopped_onset:
            return None
        onset = ep.onset_s
        if self._watch is None or self._watch[0] != onset:  # a new utterance: checks from its first frame
            self._watch = (onset, 0, onset + self._first_voiced_s + self.early_stop_s)
        _, run, due_s = self._watch
        now_s = ep.consumed_samples / self.rate_hz
        if now_s < due_s:
            return None
        t0 = time.perf_counter()
        try:
            p_stop = self.pipeline.stop_posterior(self._stream_audio(max(onset, self._used_s), now_s))
        except Exception as exc:  # noqa: BLE001 - a failed check must never stop the node hearing stops
            log.warning("early stop check failed (%s: %s); the utterance is decided at its end",
                        type(exc).__name__, exc)
            p_stop = 0.0
        check_ms = (time.perf_counter() - t0) * 1000.0
        run = run + 1 if p_stop >= self.min_early_stop else 0
        self._watch = (onset, run, now_s + self.early_stop_s)
        if run < self.early_stop_checks:
            return None
        speech_end_s = ep.last_voiced_end_s
        stop = self.pipeline.language.parse("stop")
        rec = Recognition(stop, "stop", p_stop, "early_stop", (), int(round((now_s - onset) * 100)), check_ms,
                          evidence=(("p_stop", p_stop), ("early_stop_checks", float(run))))
        result = PipelineResult(rec, self.pipeline.front_end, 0.0, check_ms, self.pipeline.engine)
        how = f", while the utterance is open ({run} checks)"
        msg = self._send(rec, wall_s - (now_s - speech_end_s), how)
        self._rejected = []
        self._used_s = now_s
        self._stopped_onset = onset
        self._close_streams()
        latency = (now_s - speech_end_s) * 1000.0 + check_ms
        return Published(result, msg, latency, speech_end_s=speech_end_s)

    def _after_early_stop(self, utt) -> Published:
        """The end of an utterance that gave an early stop: used up, not decoded (logged)."""
        self._used_s = max(self._used_s, utt.emitted_s)
        log.info("utterance after an early stop ends (%.2f s of audio): not decoded",
                 utt.emitted_s - utt.start_s)
        rec = Recognition(None, "", 0.0, "after_early_stop", (), int(utt.samples.size // 160), 0.0)
        result = PipelineResult(rec, self.pipeline.front_end, 0.0, 0.0, self.pipeline.engine)
        latency = (utt.emitted_s - utt.speech_end_s) * 1000.0
        return Published(result, None, latency, speech_end_s=utt.speech_end_s)

    def _handle(self, utt, emitted_wall_s: float) -> Published:
        # the endpointer decided `hangover` after the end of speech; that is when speech ended
        audio_end_wall = emitted_wall_s - (utt.emitted_s - utt.speech_end_s)
        if utt.start_s == self._stopped_onset:
            return self._after_early_stop(utt)
        result, pieces, joined, after_rejected = self._decide(utt)
        rec = result.recognition
        msg = None
        if rec.command is not None:
            how = f", decoded with {pieces - 1} rejected piece(s) and context before it" if joined else ""
            msg = self._send(rec, audio_end_wall, how)
        else:
            log.info(
                "rejected utterance: %s (heard %r, confidence %.2f)", rec.reason, rec.text, rec.confidence
            )
        latency = (utt.emitted_s - utt.speech_end_s) * 1000.0 + result.latency_ms
        return Published(result, msg, latency, pieces, joined, after_rejected, self._streamed_ms,
                         utt.speech_end_s)

    def _handle_piece(self, utt, emitted_wall_s: float) -> Published:
        try:
            return self._handle(utt, emitted_wall_s)
        finally:
            self._close_streams()  # this piece's streams are spent, used or not

    def feed(self, blocks: Iterable[np.ndarray]) -> list[Published]:
        """Process a stream of (n,) float32 blocks to its end (flushing the last utterance)."""
        out = []
        try:
            for b in blocks:
                self._remember(b)
                for utt in self.endpointer.push(b):
                    out.append(self._handle_piece(utt, time.time()))
                self._follow()
                early = self._watch_for_stop(time.time())
                if early is not None:
                    out.append(early)
            for utt in self.endpointer.flush():
                out.append(self._handle_piece(utt, time.time()))
        finally:
            self._close_streams()
        return out


def main(
    conf,
    pipeline: VoicePipeline,
    blocks: Iterable[np.ndarray],
    keys: Keys,
    node_name: str = "speech",
    ready: threading.Event | None = None,
    session=None,
    token_key: str | None = None,
    wait_for_service_s: float = 0.0,
) -> list[Published]:
    """Publish commands heard in ``blocks`` on ``session`` (an open Zenoh session, closed here; e.g.
    :func:`rtctl.protocol.bus.open_session` with the operator's login) or on a session opened from ``conf``;
    return what was done.

    ``token_key``: the node's liveliness token (default ``<prefix>/alive/<node_name>``; under the ACL an
    operator may only declare ``<prefix>/alive/operator/**``).  ``wait_for_service_s`` > 0: wait that
    long for the service's liveliness token before the first block (a WAV file's commands would
    otherwise be published before the peers have met, and be lost); without it, go on with a warning.
    """
    import zenoh

    with session if session is not None else zenoh.open(conf) as session:
        token = session.liveliness().declare_token(token_key or keys.alive(node_name))
        publisher = session.declare_publisher(keys.voice_command)
        if wait_for_service_s > 0 and not _service_seen(session, keys, wait_for_service_s):
            log.warning("no service seen on the bus within %.0f s; publishing anyway", wait_for_service_s)
        if ready is not None:
            ready.set()
        try:
            node = SpeechNode(pipeline, publisher.put, sender=node_name)
            return node.feed(blocks)
        finally:
            publisher.undeclare()
            token.undeclare()


def _service_seen(session, keys: Keys, timeout_s: float) -> bool:
    """True once a service's liveliness token (``<prefix>/alive/service/**``) is seen, within
    ``timeout_s``."""
    import zenoh

    seen = threading.Event()

    def on_token(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()

    sub = session.liveliness().declare_subscriber(keys.alive("service/**"), on_token, history=True)
    try:
        return seen.wait(timeout_s)
    finally:
        sub.undeclare()
