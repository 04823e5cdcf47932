"""The speech node joins a piece to the rejected pieces just before it (noise splits commands), and
never makes two commands of the same audio.

A stand-in pipeline "hears" a command only in audio that holds two tone bursts, so which audio the
node decoded is visible in what it published; one test runs the real recognizer on a split command.
(``join_context_ms`` is 0 here, its default: only rejected pieces are joined.)
"""

from __future__ import annotations

import numpy as np
import pytest
from tone_stream import tone_stream

from speech.node import SpeechNode, wav_blocks
from speech.pipeline import PipelineResult
from speech.recognizer import Recognition

RATE_HZ = 16000


def _bursts(samples: np.ndarray) -> int:
    """Tone bursts in ``samples``: runs of 10 ms frames above -30 dBFS."""
    n = samples.size // 160 * 160
    loud = np.sqrt(np.mean(samples[:n].reshape(-1, 160) ** 2, axis=1)) > 0.03
    return int(np.sum(loud[1:] & ~loud[:-1]) + loud[0]) if loud.size else 0


class TwoBurstPipeline:
    """Hears "alpha alpha three" in audio with exactly two bursts; anything else is rejected."""

    def __init__(self, settings, language):
        self.settings = settings
        self.command = language.parse("AA3")
        self.decoded: list[int] = []  # bursts in each decoded audio, in order

    def process(self, samples: np.ndarray) -> PipelineResult:
        k = _bursts(samples)
        self.decoded.append(k)
        hit = k == 2
        rec = Recognition(self.command if hit else None, "alpha alpha three" if hit else "alpha",
                          0.99 if hit else 0.2, "accepted" if hit else "incomplete_target", (), 0, 1.0)
        return PipelineResult(rec, "raw", 0.5, 1.0)


def _settings(settings, merge_gap_ms: float, join_context_ms: float = 0.0):
    endpoint = settings.endpoint.model_copy(
        update={"merge_gap_ms": merge_gap_ms, "join_context_ms": join_context_ms}
    )
    return settings.model_copy(update={"endpoint": endpoint})


def _run(settings, language, audio, merge_gap_ms=600.0, join_context_ms=0.0):
    pipe = TwoBurstPipeline(_settings(settings, merge_gap_ms, join_context_ms), language)
    done = SpeechNode(pipe, lambda _b: None, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
    return pipe, done


def test_a_split_command_is_decoded_joined_after_its_first_piece_is_rejected(settings, language):
    # two bursts 0.4 s apart: the endpointer (200 ms hangover) cuts two pieces
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 1.0))
    pipe, done = _run(settings, language, audio)
    assert len(done) == 2  # two pieces
    assert [d.message is not None for d in done] == [False, True]
    assert done[1].pieces == 2 and done[1].message.command == "AA3"
    assert pipe.decoded == [1, 2]  # the first piece alone, then both joined (with the gap's audio)


def test_without_joining_the_split_command_is_lost(settings, language):
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 1.0))
    pipe, done = _run(settings, language, audio, merge_gap_ms=0.0)
    assert [d.message for d in done] == [None, None] and pipe.decoded == [1, 1]


def test_pieces_are_used_up_by_a_published_command(settings, language):
    # b1 + b2 make the command; b3 follows 0.4 s later: joined to b2 it would make a second command
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 1.0))
    pipe, done = _run(settings, language, audio)
    assert [d.message.command for d in done if d.message] == ["AA3"]
    assert pipe.decoded == [1, 2, 1]  # b3 decoded alone: b1 and b2 were used up


def test_pieces_further_apart_than_the_gap_are_not_joined(settings, language):
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 1.2), ("b", 0.3), ("g", 1.0))
    pipe, done = _run(settings, language, audio)
    assert [d.message for d in done] == [None, None] and pipe.decoded == [1, 1]


def test_a_joined_window_is_bounded_by_max_utterance(settings, language):
    # bursts 0.4 s apart for 6 s: every piece after the first could join, but never beyond 4 s of audio
    parts = [("g", 0.5)] + [("b", 0.3), ("g", 0.4)] * 9 + [("g", 1.0)]
    endpoint = settings.endpoint.model_copy(update={"max_utterance_s": 1.5})
    s = settings.model_copy(update={"endpoint": endpoint})
    pipe, done = _run(s, language, tone_stream(*parts))
    # 1.5 s of window holds at most two of the 0.7 s burst periods: the first joined decode publishes
    assert [d.message.command for d in done if d.message][:1] == ["AA3"]
    assert max(pipe.decoded) <= 2


def test_context_brings_in_audio_that_never_made_a_piece(settings, language):
    # a 0.1 s burst is below min_speech_ms (150): no piece of its own; 0.45 s later (beyond the 0.3 s
    # pre-roll of the next piece) the second burst
    audio = tone_stream(("g", 0.8), ("b", 0.1), ("g", 0.45), ("b", 0.3), ("g", 1.0))
    pipe, done = _run(settings, language, audio, join_context_ms=0.0)
    assert [d.message for d in done] == [None] and pipe.decoded == [1]
    pipe, done = _run(settings, language, audio, join_context_ms=800.0)
    assert [(d.message.command, d.joined) for d in done if d.message] == [("AA3", True)]
    assert pipe.decoded == [2]  # the context window first, and it was accepted


def test_context_never_reaches_back_into_audio_a_command_used(settings, language):
    # b1 + b2 make the command; b3 0.5 s later: 0.8 s of context would take b2 in again
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 0.5), ("b", 0.3), ("g", 1.0))
    pipe, done = _run(settings, language, audio, merge_gap_ms=0.0, join_context_ms=800.0)
    assert [d.message.command for d in done if d.message] == ["AA3"]
    assert pipe.decoded[-1] == 1  # b3 with its context holds b3 only


@pytest.mark.integration
def test_the_recognizer_hears_a_command_the_endpointer_split(config, language, say):
    """Continuous "echo foxtrot three" that an endpointer set to 20 dB above the floor cuts in two
    (as noise does to a weak word): EF3 only when the node joins the pieces."""
    from speech.endpointing import utterances
    from speech.pipeline import VoicePipeline

    audio = np.concatenate([say("echo foxtrot three"), np.zeros(8000, np.float32) + np.float32(1e-3)])
    strict = config.speech.model_copy(
        update={"endpoint": config.speech.endpoint.model_copy(update={"threshold_db": 20.0})}
    )
    assert len(list(utterances(wav_blocks(audio, 320, RATE_HZ), strict.endpoint, RATE_HZ))) == 2
    results = {}
    for gap in (0.0, 600.0):
        pipe = VoicePipeline(_settings(strict, gap), language, "raw")
        done = SpeechNode(pipe, lambda _b: None, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
        results[gap] = [(d.message.command, d.pieces) for d in done if d.message]
    assert results[0.0] == []  # each piece alone is a partial command: rejected
    assert results[600.0] == [("EF3", 2)]


def test_a_joined_decode_can_be_held_to_a_higher_confidence(settings, language):
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 1.0))
    strict = settings.model_copy(
        update={"endpoint": settings.endpoint.model_copy(update={"join_min_confidence": 1.0})}
    )
    # the stand-in's 0.99 is below 1.0: the joined command is refused
    pipe, done = _run(strict, language, audio)
    assert [d.message for d in done] == [None, None] and pipe.decoded == [1, 2, 1]


class TailPipeline:
    """Hears ``word`` in audio with one short burst (< 0.3 s of loud audio); a long burst is speech it
    rejects (``first_reason``); anything with two bursts (the joined decode) is rejected too."""

    def __init__(self, settings, language, word: str, first_reason: str):
        self.settings = settings
        self.command = language.parse(word)
        self.word, self.first_reason = word, first_reason

    def process(self, samples: np.ndarray) -> PipelineResult:
        n = samples.size // 160 * 160
        loud_s = float(np.sum(np.sqrt(np.mean(samples[:n].reshape(-1, 160) ** 2, axis=1)) > 0.03)) / 100
        if _bursts(samples) == 1 and loud_s < 0.3:
            rec = Recognition(self.command, self.word, 0.95, "accepted", (), 0, 1.0)
        else:
            rec = Recognition(None, "", 0.3, self.first_reason if _bursts(samples) == 1 else "no_command",
                              (), 0, 1.0)
        return PipelineResult(rec, "raw", 0.5, 1.0)


@pytest.mark.parametrize(
    ("word", "first_reason", "published"),
    [
        ("go", "no_command", []),  # after rejected speech: the tail of something longer
        ("go", "noise", ["go"]),  # after noise (a servo burst): a command of its own
        ("stop", "no_command", ["stop"]),  # stop is never held back
    ],
)
def test_a_piece_right_after_rejected_speech_gives_only_stop(
    settings, language, word, first_reason, published
):
    # a 0.6 s burst (rejected), 0.4 s gap, a 0.2 s burst: two pieces within merge_gap_ms
    audio = tone_stream(("g", 0.5), ("b", 0.6), ("g", 0.4), ("b", 0.2), ("g", 1.0))
    pipe = TailPipeline(_settings(settings, 600.0), language, word, first_reason)
    done = SpeechNode(pipe, lambda _b: None, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
    assert len(done) == 2 and done[1].after_rejected == 1
    assert [d.message.command for d in done if d.message] == [language.parse(w).canonical for w in published]
    if not published:
        assert done[1].result.recognition.reason == "after_rejected_speech"
    off = settings.model_copy(update={"endpoint": _settings(settings, 600.0).endpoint.model_copy(
        update={"after_speech_stop_only": False})})
    pipe = TailPipeline(off, language, word, first_reason)
    done = SpeechNode(pipe, lambda _b: None, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
    assert [d.message.command for d in done if d.message] == [language.parse(word).canonical]


class _RecordingStream:
    """Stands in for a pocketsphinx grammar stream: keeps what it was fed; its "decode" is that audio."""

    def __init__(self, start_sample: int, log: list):
        self.start_sample = self.end_sample = start_sample
        self.fed: list[np.ndarray] = []
        self.open = True
        log.append(self)

    def feed(self, samples):
        assert self.open
        self.fed.append(np.array(samples, copy=True))
        self.end_sample += samples.size

    def finish(self):
        self.open = False
        return np.concatenate(self.fed) if self.fed else np.zeros(0, np.float32), [], 0

    def close(self):
        self.open = False


class StreamingTwoBurstPipeline(TwoBurstPipeline):
    """TwoBurstPipeline that takes streams, and checks that a streamed decode heard exactly its audio."""

    def __init__(self, settings, language):
        super().__init__(settings, language)
        self.streams: list[_RecordingStream] = []
        self.streamed: list[bool] = []  # per decode given a stream: it heard exactly the decoded samples

    def grammar_stream(self, start_sample: int = 0):
        return _RecordingStream(start_sample, self.streams)

    def process(self, samples, decoded=None):
        if decoded is not None:
            heard, _, _ = decoded()
            self.streamed.append(np.array_equal(heard, samples))
        return super().process(samples)


@pytest.mark.parametrize("join_context_ms", [0.0, 800.0])
def test_pieces_are_decoded_from_streams_that_heard_exactly_their_audio(settings, language, join_context_ms):
    """Fed while the pieces were spoken, the streams hold the same samples the node then decodes, for the
    piece alone and for the piece joined to the rejected one before it; none is left open."""
    audio = tone_stream(("g", 1.2), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 1.0))
    pipe = StreamingTwoBurstPipeline(_settings(settings, 600.0, join_context_ms), language)
    done = SpeechNode(pipe, lambda _b: None, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
    assert [d.message is not None for d in done] == [False, True] and done[1].pieces == 2
    assert pipe.decoded == ([1, 2] if join_context_ms == 0 else [1, 1, 2])  # with context: joined, then alone
    assert pipe.streamed and all(pipe.streamed), pipe.streamed
    assert len(pipe.streamed) == len(pipe.decoded)  # every decode came from a stream
    assert not any(s.open for s in pipe.streams)


def test_streams_off_or_unavailable_change_nothing(settings, language):
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 1.0))
    base = _settings(settings, 600.0)
    endpoint = base.endpoint.model_copy(update={"decode_while_speaking": False})
    pipe = StreamingTwoBurstPipeline(base.model_copy(update={"endpoint": endpoint}), language)
    done = SpeechNode(pipe, lambda _b: None, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
    assert not pipe.streams and not pipe.streamed
    plain, plain_done = _run(settings, language, audio)  # a pipeline without grammar_stream
    def heard(pieces):
        return [d.message.command if d.message else None for d in pieces]

    assert heard(done) == heard(plain_done) == [None, "AA3"] and pipe.decoded == plain.decoded


class _FailingStream(_RecordingStream):
    def feed(self, samples):
        raise RuntimeError("pocketsphinx refused the block")


def test_a_stream_that_fails_leaves_the_piece_to_the_whole_decode(settings, language):
    audio = tone_stream(("g", 0.5), ("b", 0.3), ("g", 0.4), ("b", 0.3), ("g", 1.0))
    pipe = StreamingTwoBurstPipeline(_settings(settings, 600.0), language)
    pipe.grammar_stream = lambda start_sample=0: _FailingStream(start_sample, pipe.streams)
    done = SpeechNode(pipe, lambda _b: None, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
    assert [d.message.command if d.message else None for d in done] == [None, "AA3"]
    assert pipe.streams and not pipe.streamed and pipe.decoded == [1, 2]  # opened, failed, decoded whole
