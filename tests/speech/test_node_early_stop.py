"""The speech node's early stop: a stop is published while noise still holds the utterance open.

A stand-in pipeline gives P(stop) by rule (so which checks ran is visible); one test asks the shipped
embedding classifier for the posterior of espeak-ng words.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from tone_stream import tone_stream

from speech.node import SpeechNode, wav_blocks
from speech.pipeline import PipelineResult
from speech.recognizer import Recognition
from speech.settings import EndpointSettings

RATE_HZ = 16000


class StopPipeline:
    """P(stop) from ``p_of(seconds of audio checked, number of the check)``; a whole-utterance decode
    hears "go" (so a decode of the utterance after an early stop would show as a second command)."""

    front_end, engine = "raw", "embedding"
    hears_stop_early = True

    def __init__(self, settings, language, p_of):
        self.settings = settings
        self.language = language
        self.p_of = p_of
        self.checked: list[float] = []  # seconds of audio in each check
        self.decoded = 0

    def stop_posterior(self, samples: np.ndarray) -> float:
        self.checked.append(samples.size / RATE_HZ)
        return self.p_of(samples.size / RATE_HZ, len(self.checked))

    def process(self, samples: np.ndarray) -> PipelineResult:
        self.decoded += 1
        rec = Recognition(self.language.parse("go"), "go", 0.99, "accepted", (), samples.size // 160, 1.0)
        return PipelineResult(rec, "raw", 0.5, 1.0)


def _settings(settings, **endpoint):
    ep = settings.endpoint.model_copy(update={"decode_while_speaking": False, **endpoint})
    return settings.model_copy(update={"endpoint": ep})


def _run(pipe, audio):
    sent = []
    done = SpeechNode(pipe, sent.append, first_seq=0).feed(wav_blocks(audio, 320, RATE_HZ))
    return done, sent


def test_stop_is_published_while_noise_holds_the_utterance_open(settings, language):
    s = _settings(settings)
    pipe = StopPipeline(s, language, lambda sec, k: 0.9)
    audio = tone_stream(("g", 1.0), ("b", 3.0), ("g", 1.0))  # one 3 s utterance, as loud noise keeps it
    done, sent = _run(pipe, audio)
    assert [p.result.recognition.reason for p in done] == ["early_stop", "after_early_stop"]
    early, rest = done
    assert early.message.command == language.parse("stop").canonical and len(sent) == 1
    # three checks 100 ms apart from the first voiced frame, then stop: long before the utterance ends
    assert len(pipe.checked) == s.endpoint.early_stop_checks == 3
    assert pipe.checked[-1] == pytest.approx(s.endpoint.pre_roll_ms / 1000 + 0.3, abs=0.03)
    assert early.speech_end_s < 1.5 < rest.speech_end_s
    assert pipe.decoded == 0  # the rest of that utterance is used up, not decoded (no "go" after the stop)
    assert rest.message is None


def test_checks_must_hear_stop_in_a_row(settings, language):
    """P(stop) high at every other check only: no early stop, the utterance is decoded at its end."""
    s = _settings(settings)
    pipe = StopPipeline(s, language, lambda sec, k: 0.9 if k % 2 else 0.1)
    done, sent = _run(pipe, tone_stream(("g", 1.0), ("b", 2.0), ("g", 1.0)))
    assert [p.result.recognition.reason for p in done] == ["accepted"]
    assert pipe.decoded == 1 and len(sent) == 1
    assert len(pipe.checked) >= 15  # every 100 ms of the 2 s utterance was checked


def test_below_the_threshold_no_early_stop(settings, language):
    s = _settings(settings)
    threshold = s.recognizer.embedding.min_confidence_early_stop
    pipe = StopPipeline(s, language, lambda sec, k: threshold - 0.01)
    done, _ = _run(pipe, tone_stream(("g", 1.0), ("b", 1.0), ("g", 1.0)))
    assert [p.result.recognition.reason for p in done] == ["accepted"]


def test_off_or_unsupported_changes_nothing(settings, language):
    pipe = StopPipeline(_settings(settings, early_stop_check_ms=0.0), language, lambda sec, k: 0.9)
    done, _ = _run(pipe, tone_stream(("g", 1.0), ("b", 1.0), ("g", 1.0)))
    assert pipe.checked == [] and [p.result.recognition.reason for p in done] == ["accepted"]
    pipe = StopPipeline(_settings(settings), language, lambda sec, k: 0.9)
    pipe.hears_stop_early = False  # an engine without a stop posterior (neural, pocketsphinx)
    done, _ = _run(pipe, tone_stream(("g", 1.0), ("b", 1.0), ("g", 1.0)))
    assert pipe.checked == [] and [p.result.recognition.reason for p in done] == ["accepted"]


def test_the_next_utterance_is_checked_and_decoded_afresh(settings, language):
    """After an early stop the next utterance starts its own checks (the first utterance's audio is used)."""
    s = _settings(settings)
    pipe = StopPipeline(s, language, lambda sec, k: 0.9 if k <= 3 else 0.0)
    done, sent = _run(pipe, tone_stream(("g", 1.0), ("b", 2.0), ("g", 1.5), ("b", 0.8), ("g", 1.0)))
    assert [p.result.recognition.reason for p in done] == ["early_stop", "after_early_stop", "accepted"]
    assert len(sent) == 2 and pipe.decoded == 1  # stop, then the second utterance's go
    # the second utterance's checks start from its own onset: each checked span is shorter than 1.3 s
    assert max(pipe.checked[3:]) < 0.3 + 0.8 + 0.2


def test_a_failing_check_never_stops_the_node(settings, language, caplog):
    """The classifier raising inside a check: logged, and the utterance is still decided at its end."""
    s = _settings(settings)

    def broken(sec, k):
        raise RuntimeError("onnxruntime: bad input")

    pipe = StopPipeline(s, language, broken)
    with caplog.at_level("WARNING", logger="speech.node"):
        done, sent = _run(pipe, tone_stream(("g", 1.0), ("b", 1.0), ("g", 1.0)))
    assert [p.result.recognition.reason for p in done] == ["accepted"] and len(sent) == 1
    assert "early stop check failed (RuntimeError: onnxruntime: bad input)" in caplog.text


@pytest.mark.parametrize("field,value", [("early_stop_check_ms", -1.0), ("early_stop_check_ms", 20.0),
                                         ("early_stop_checks", 0), ("early_stop_checks", 21)])
def test_early_stop_settings_out_of_range_are_refused(field, value):
    with pytest.raises(ValidationError, match=field):
        EndpointSettings(**{field: value})


def test_shipped_classifier_gives_stop_a_high_posterior(say, language, settings):
    """The engine's stop posterior (what the node's checks ask): high for a spoken stop, low for go and
    for noise."""
    from speech.embedding import EmbeddingRecognizer
    from speech.pipeline import VoicePipeline

    pipe = VoicePipeline(settings, language, "raw", "embedding")
    assert pipe.hears_stop_early and isinstance(pipe.recognizer, EmbeddingRecognizer)
    threshold = settings.recognizer.embedding.min_confidence_early_stop
    assert pipe.stop_posterior(say("stop")) >= threshold
    assert pipe.stop_posterior(say("go")) < threshold
    assert pipe.stop_posterior(say("left")) < threshold
    floor = (np.random.default_rng(3).standard_normal(24000) * 3e-3).astype(np.float32)
    assert pipe.stop_posterior(floor) < threshold
    assert pipe.stop_posterior(np.zeros(100, np.float32)) == 0.0  # shorter than min_frames
