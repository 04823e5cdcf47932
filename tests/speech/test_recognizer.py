"""pocketsphinx on espeak-ng speech: commands recognised, everything else rejected."""

import numpy as np
import pytest

from rtctl.protocol.language import Command, CommandKind

pytestmark = pytest.mark.integration


@pytest.mark.parametrize(
    "text, canonical",
    [
        ("alpha bravo three", "AB3"),
        ("charlie mike nine", "CM9"),
        ("stop", "stop"),
        ("show path", "show path"),
    ],
)
def test_clean_commands_are_recognised(recognizer, say, text, canonical):
    r = recognizer.recognize(say(text))
    assert r.reason == "accepted", (r.text, r.reason, r.confidence)
    assert r.canonical == canonical


@pytest.mark.parametrize("text", ["the weather is nice today", "india alpha", "open the door please"])
def test_out_of_grammar_and_partial_paths_are_rejected(recognizer, say, text):
    r = recognizer.recognize(say(text))
    assert r.command is None, (r.text, r.reason, r.confidence)


def test_noise_alone_is_rejected(recognizer):
    rng = np.random.default_rng(0)
    assert recognizer.recognize((0.05 * rng.standard_normal(24000)).astype(np.float32)).command is None
    assert recognizer.recognize(np.zeros(16000, np.float32)).command is None  # digital silence: no crash


def test_asymmetric_thresholds(recognizer, settings):
    r = settings.recognizer
    assert recognizer.threshold(Command(CommandKind.STOP)) == r.min_confidence_stop
    assert recognizer.threshold(Command(CommandKind.GO)) == r.min_confidence_motion
    assert recognizer.threshold(Command(CommandKind.TARGET, "A", "A", 1)) == r.min_confidence
    assert r.min_confidence_stop <= r.min_confidence < r.min_confidence_motion


def test_verifier_weights_missing_or_corrupt(tmp_path, language, settings):
    from speech.recognizer import GrammarRecognizer

    with pytest.raises(ValueError, match="rtctl train-denoiser"):
        GrammarRecognizer(language, settings.recognizer, verifier_path=tmp_path / "none.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="cannot load word verifier"):
        GrammarRecognizer(language, settings.recognizer, verifier_path=tmp_path / "bad.pt")


@pytest.mark.parametrize("rescoring", [True, False])
def test_a_coordinate_decode_names_only_words_with_or_without_the_lattice_pass(
    language, settings, say, rescoring
):
    from speech.recognizer import GrammarRecognizer

    decoder = GrammarRecognizer(language, settings.recognizer, verify=False, lattice_rescoring=rescoring)
    text, segments, frames = decoder.decode(say("alpha bravo three"))
    # the first pass's path holds the grammar's null transitions, "(NULL)": never words of a command
    assert [w for w, _, _ in segments] == ["alpha", "bravo", "three"], segments
    assert text == "alpha bravo three"
    assert all(0 <= start <= end < frames for _, start, end in segments)


def test_a_grammar_stream_fed_in_blocks_decodes_what_the_whole_decode_does(language, settings, say):
    """Fed 30 ms at a time, pocketsphinx's grammar stream names the same words as the whole-utterance
    decode of the same audio; a finished stream's decoder serves the next stream."""
    from speech.recognizer import WARM_UTTERANCES, GrammarRecognizer

    decoder = GrammarRecognizer(language, settings.recognizer, verify=False, lattice_rescoring=False)
    warm_up = ["alpha bravo three", "charlie delta one", "stop", "left", "echo foxtrot two"]
    assert len(warm_up) == WARM_UTTERANCES
    for text in warm_up:  # a new decoder's cepstral mean is the model's: it first adapts to the speech
        stream = decoder.open_stream()
        assert not stream.warm
        stream.feed(say(text))
        stream.close()
    for text in ("alpha bravo three", "charlie delta one", "stop"):
        x = say(text)
        stream = decoder.open_stream(start_sample=1234)
        assert stream.warm
        for i in range(0, x.size, 480):
            stream.feed(x[i : i + 480])
        assert (stream.start_sample, stream.end_sample) == (1234, 1234 + x.size)
        words, segments, frames = stream.finish()
        assert words == decoder.decode(x)[0] == text
        assert [w for w, _, _ in segments] == text.split()
        assert all(0 <= start <= end < frames for _, start, end in segments)
        with pytest.raises(RuntimeError, match="already finished"):
            stream.finish()
        stream.close()  # a finished stream: nothing more to give back
    assert len(decoder._idle_streams) == 1  # one decoder, reused by each stream in turn


def test_a_grammar_stream_whose_decoder_fails_is_dropped_not_reused():
    """A block pocketsphinx refuses ends the stream: closing it then does nothing (no second error from a
    decoder in an unknown state), and the decoder never serves another stream."""
    from types import SimpleNamespace

    from speech.recognizer import GrammarStream

    class Refusing:
        def start_utt(self):
            pass

        def process_raw(self, pcm, no_search=False, full_utt=False):
            raise RuntimeError("process_raw failed")

        def end_utt(self):
            raise AssertionError("end_utt on a failed decoder")

    owner = SimpleNamespace(_heard={}, _idle_streams=[])
    stream = GrammarStream(owner, Refusing())
    with pytest.raises(RuntimeError, match="process_raw failed"):
        stream.feed(np.zeros(480, np.float32))
    stream.close()
    assert owner._idle_streams == [] and stream.end_sample == 0
