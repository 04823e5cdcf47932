"""The speech node: audio -> endpointing -> denoise -> recognise -> seed/voice/command on Zenoh.

``main(conf, ...)`` follows the zenoh-python node shape: it opens the
session (`rtctl listen`: the operator's login), declares the node's liveliness token
(``seed/alive/operator/speech`` under the ACL) and a
publisher, and publishes one :class:`rtctl.messages.VoiceCommandMessage`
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
from dataclasses import dataclass

import numpy as np

from rtctl.bus import Keys
from rtctl.messages import VoiceCommandMessage, encode
from speech.endpointing import Endpointer
from speech.pipeline import PipelineResult, VoicePipeline

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Published:
    """What the node did with one utterance (``message`` is None when it was rejected)."""

    result: PipelineResult
    message: VoiceCommandMessage | None
    end_of_speech_to_publish_ms: float  # hangover + denoise + decode, on this machine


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
    """Runs blocks through the endpointer and pipeline; publishes via ``publish(bytes)``."""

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

    def _handle(self, utt, emitted_wall_s: float) -> Published:
        # the endpointer decided `hangover` after the end of speech; that is when speech ended
        audio_end_wall = emitted_wall_s - (utt.emitted_s - utt.speech_end_s)
        result = self.pipeline.process(utt.samples)
        rec = result.recognition
        msg = None
        if rec.command is not None:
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
            log.info(
                "published %s (%r, confidence %.2f, seq %d)", msg.command, msg.text, msg.confidence, msg.seq
            )
        else:
            log.info(
                "rejected utterance: %s (heard %r, confidence %.2f)", rec.reason, rec.text, rec.confidence
            )
        latency = (utt.emitted_s - utt.speech_end_s) * 1000.0 + result.latency_ms
        return Published(result, msg, latency)

    def feed(self, blocks: Iterable[np.ndarray]) -> list[Published]:
        """Process a stream of (n,) float32 blocks to its end (flushing the last utterance)."""
        out = []
        for b in blocks:
            for utt in self.endpointer.push(b):
                out.append(self._handle(utt, time.time()))
        for utt in self.endpointer.flush():
            out.append(self._handle(utt, time.time()))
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
    :func:`safety.access.open_session` with the operator's login) or on a session opened from ``conf``;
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
    """True once a service's liveliness token (``<prefix>/alive/service/**``) is seen, within ``timeout_s``."""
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
