"""The embedding engine (speech/embedding.py): decision rules with a stand-in classifier, the shipped
classifier on espeak-ng speech, and (when the shared recordings are there) on real held-out speakers."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from speech import embedding

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "realspeech"
if not REAL.is_dir():
    REAL = Path("/work/shared/data/realspeech")


def test_classes_and_labels(language):
    names = embedding.classes()
    assert names[-3:] == [embedding.COORDINATE, embedding.GARBAGE, embedding.NOISE]
    assert "stop" in names and "show path" in names and len(names) == 17
    assert embedding.label_of(language, "left") == "left"
    assert embedding.label_of(language, "alpha bravo three") == embedding.COORDINATE
    for text in ("alpha bravo", "yes", "", "show", "stop stop", "alpha bravo three three"):
        assert embedding.label_of(language, text) == embedding.GARBAGE, text


class _FixedNet:
    """Stands in for the classifier: the posteriors given (the rest of the mass on garbage)."""

    def __init__(self, probs: dict[str, float]):
        names = embedding.classes()
        p = np.zeros(len(names))
        for k, v in probs.items():
            p[names.index(k)] = v
        p[names.index(embedding.GARBAGE)] += 1.0 - p.sum()
        self.logits = np.log(np.maximum(p, 1e-9))

    def __call__(self, emb, mask):
        import torch

        return torch.tensor(self.logits, dtype=torch.float32)[None]


class _Decoder:
    def __init__(self, text):
        self.text = text

    def decode(self, samples):
        return self.text, [(w, 0, 10) for w in self.text.split()], 100


def _engine(language, settings, probs, decoded="alpha bravo three"):
    eng = object.__new__(embedding.EmbeddingRecognizer)
    eng.language, eng.settings = language, settings.recognizer
    eng.net, eng.classes, eng.words, eng.reader = _FixedNet(probs), embedding.classes(), None, None
    eng.embed = lambda x: np.zeros((5, embedding.EMBED_DIM), np.float32)
    eng._coordinates, eng._rate = _Decoder(decoded), 16000
    return eng


def test_stop_wins_at_its_lower_threshold(language, settings):
    x = np.zeros(16000, np.float32)
    e = settings.recognizer.embedding
    assert e.min_confidence_stop < min(e.min_confidence_motion, e.min_confidence_control)
    r = _engine(language, settings, {"stop": e.min_confidence_stop + 0.01}).recognize(x)
    # garbage held the larger share, stop its threshold
    assert r.canonical == language.parse("stop").canonical and r.reason == "accepted"
    r = _engine(language, settings, {"left": e.min_confidence_motion - 0.01}).recognize(x)
    assert r.command is None and r.reason == "low_confidence"
    r = _engine(language, settings, {"left": e.min_confidence_motion + 0.01}).recognize(x)
    assert r.canonical == language.parse("left").canonical
    # go and confirm are one command: their posteriors add up
    half = e.min_confidence_go / 2 + 0.01
    r = _engine(language, settings, {"go": half, "confirm": half}).recognize(x)
    assert r.canonical == language.parse("go").canonical
    assert dict(r.evidence)["p_go"] == pytest.approx(half, abs=1e-4)


class _CountingDecoder(_Decoder):
    def __init__(self, text):
        super().__init__(text)
        self.calls = 0

    def decode(self, samples):
        self.calls += 1
        return super().decode(samples)


def test_go_has_its_own_threshold(language, settings):
    """go / confirm (it starts the arm) is held to min_confidence_go, the jogs to min_confidence_motion:
    a site that lowers the jogs' does not lower go's."""
    x = np.zeros(16000, np.float32)
    e = settings.recognizer.embedding.model_copy(update={"min_confidence_motion": 0.6,
                                                          "min_confidence_go": 0.8})
    lowered = SimpleNamespace(recognizer=settings.recognizer.model_copy(update={"embedding": e}))
    for word, accepted in (("go", False), ("confirm", False), ("right", True), ("up", True)):
        r = _engine(language, lowered, {word: 0.7}).recognize(x)
        assert (r.command is not None) is accepted, word
        assert accepted or r.reason == "low_confidence"
    r = _engine(language, lowered, {"go": 0.45, "confirm": 0.4}).recognize(x)
    assert r.canonical == language.parse("go").canonical


def _agreement_on(settings, at: float = 0.5):
    """The speech settings with pocketsphinx's agreement accepting down to ``at`` (off by default)."""
    e = settings.recognizer.embedding.model_copy(update={"min_confidence_agreed": at})
    return SimpleNamespace(recognizer=settings.recognizer.model_copy(update={"embedding": e}))


def test_an_unsure_control_word_needs_the_decoder_to_hear_the_same_command(language, settings):
    """With the agreement on, a jog below its own threshold is accepted only when pocketsphinx decodes that
    command; below min_confidence_agreed the decoder is not even asked, and stop never waits for it."""
    x = np.zeros(16000, np.float32)
    assert settings.recognizer.embedding.min_confidence_agreed == 1.0  # off unless a site sets it
    off = settings
    settings = _agreement_on(settings)
    e = settings.recognizer.embedding
    assert e.min_confidence_agreed < e.min_confidence_motion
    unsure = {"left": (e.min_confidence_agreed + e.min_confidence_motion) / 2}
    for decoded, want in (("left", "left"), ("right", None), ("alpha bravo three", None), ("", None)):
        eng = _engine(language, settings, unsure)
        eng._coordinates = _CountingDecoder(decoded)
        r = eng.recognize(x)
        assert eng._coordinates.calls == 1
        assert r.canonical == (language.parse(want).canonical if want else None), decoded
        assert dict(r.evidence)["decoder_agrees"] == (1.0 if want else 0.0)
        assert r.reason == ("accepted" if want else "low_confidence")
        assert r.confidence == pytest.approx(unsure["left"], abs=1e-4)  # the classifier's, not raised
    for probs in ({"left": e.min_confidence_agreed - 0.05}, {"left": e.min_confidence_motion + 0.05},
                  {"stop": e.min_confidence_stop + 0.01}):
        eng = _engine(language, settings, probs)
        eng._coordinates = _CountingDecoder("left")
        eng.recognize(x)
        assert eng._coordinates.calls == 0, probs
    # go / confirm starts the arm: never on the decoder's agreement, however close
    for word in ("go", "confirm"):
        eng = _engine(language, settings, {word: unsure["left"]})
        eng._coordinates = _CountingDecoder(word)
        r = eng.recognize(x)
        assert r.command is None and r.reason == "low_confidence" and eng._coordinates.calls == 0, word
    eng = _engine(language, off, unsure)
    eng._coordinates = _CountingDecoder("left")
    assert eng.recognize(x).command is None and eng._coordinates.calls == 0


def test_coordinates_come_from_the_decoder_and_must_be_targets(language, settings):
    x = np.zeros(16000, np.float32)
    high = {embedding.COORDINATE: 0.99}
    ab3 = language.parse("alpha bravo three").canonical
    assert _engine(language, settings, high).recognize(x).canonical == ab3
    r = _engine(language, settings, high, decoded="stop").recognize(x)
    assert r.command is None and r.reason == "not_a_target"
    r = _engine(language, settings, high, decoded="alpha bravo").recognize(x)
    assert r.command is None and r.reason == "incomplete_target"
    r = _engine(language, settings, {embedding.COORDINATE: 0.4}).recognize(x)  # not the best class
    assert r.command is None and r.reason == "no_command"
    r = _engine(language, settings, {embedding.NOISE: 0.99}).recognize(x)
    assert r.command is None and r.reason == "noise"


def test_missing_package_is_named(monkeypatch):
    monkeypatch.setattr(embedding.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ValueError, match="openwakeword==0.4.0"):
        embedding.model_dir()


def test_corrupt_weights_are_named(tmp_path):
    bad = tmp_path / "embedding_classifier.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="cannot load embedding classifier"):
        embedding.load_classifier(bad)
    with pytest.raises(ValueError, match="missing"):
        embedding.load_classifier(tmp_path / "absent.pt")


def test_a_file_with_members_averages_their_posteriors(tmp_path):
    import torch

    torch.manual_seed(0)
    n = len(embedding.classes())
    nets = [embedding.build_classifier(n, width=16).eval() for _ in range(3)]
    for k, net in enumerate(nets):  # distinct members: a mean that ignored one would differ
        with torch.no_grad():
            net.head[-1].bias.add_(torch.linspace(-2, 2, n) * (k - 1))
    path = tmp_path / "ensemble.pt"
    embedding.save_classifier(path, nets[0], embedding.classes(), {"width": 16}, {}, members=nets[1:])
    loaded, names, _, words = embedding.load_classifier(path)
    emb = np.random.default_rng(1).standard_normal((7, embedding.EMBED_DIM)).astype(np.float32)
    each = np.stack([embedding.posteriors(net, emb) for net in nets])
    assert names == embedding.classes() and words is None
    assert np.abs(each[0] - each[2]).max() > 0.01
    np.testing.assert_allclose(embedding.posteriors(loaded, emb), each.mean(axis=0), atol=1e-6)
    single = tmp_path / "single.pt"
    embedding.save_classifier(single, nets[0], embedding.classes(), {"width": 16}, {})
    np.testing.assert_allclose(embedding.posteriors(embedding.load_classifier(single)[0], emb), each[0],
                               atol=1e-6)


@pytest.fixture(scope="module")
def engine(language, settings):
    return embedding.EmbeddingRecognizer(language, settings.recognizer, settings.audio.sample_rate_hz,
                                         coordinates=_Decoder(""))


def test_embedding_shape_and_models_come_from_the_package():
    d = embedding.model_dir()
    assert d.parts[-3:] == ("openwakeword", "resources", "models")
    e = embedding.SpeechEmbedding()
    out = e(np.random.default_rng(0).standard_normal(32000).astype(np.float32) * 0.01)
    # 2 s: 198 log-mel frames, 76-frame windows every 8 frames
    assert out.shape[1] == embedding.EMBED_DIM and 14 <= out.shape[0] <= 16
    assert np.all(np.isfinite(out))
    assert e(np.zeros(100, np.float32)).shape[0] >= 1  # short input padded, not an error
    # only the two ONNX files are read: openWakeWord's own code (its model downloader) never runs
    assert "openwakeword" not in sys.modules


def test_shipped_classifier_on_espeak_speech(engine, say, language):
    """The shipped weights hear clear synthetic control words and reject noise and a sentence."""
    heard = {w: engine.recognize(say(w)).canonical for w in ("stop", "left", "cancel", "disarm")}
    assert heard["stop"] == language.parse("stop").canonical, heard
    right = sum(heard[w] == language.parse(w).canonical for w in heard)
    assert right >= 3, heard
    assert engine.recognize(say("the weather is nice today")).command is None
    floor = (np.random.default_rng(3).standard_normal(24000) * 3e-3).astype(np.float32)
    assert engine.recognize(floor).command is None


def test_shipped_engine_on_committed_fixtures(language, settings):
    """End to end through pocketsphinx for the coordinate: a clean target and a confirm are accepted,
    noise only and a sentence are rejected (committed espeak-ng fixtures, no shared data)."""
    from speech.audio import read_wav

    fixtures = Path(__file__).resolve().parent / "fixtures"
    eng = embedding.EmbeddingRecognizer(language, settings.recognizer, settings.audio.sample_rate_hz)

    def heard(name):
        return eng.recognize(read_wav(fixtures / name, settings.audio)).canonical

    assert heard("cm9_clean.wav") == language.parse("charlie mike nine").canonical
    assert heard("confirm_20db.wav") == language.parse("confirm").canonical
    assert heard("noise_only.wav") is None
    assert heard("oog_clean.wav") is None


@pytest.mark.skipif(not (REAL / "manifest.csv").is_file(), reason="shared real recordings not here")
def test_shipped_classifier_on_held_out_real_speakers(engine, settings, language):
    """Test-part speakers (never trained on), up to 10 clips a word: most control words right, few false
    (measured on the test part: 71 % exact, 0.6 % false, speech/NOTES.md)."""
    from speech.training.real_corpus import kind_of, place, read_audio_file, read_manifest, split_of

    per_word: dict[str, list] = {}
    for r in read_manifest(REAL):
        if split_of(r.speaker) == "test" and kind_of(language, r.transcript) == "control":
            per_word.setdefault(r.transcript, []).append(r)
    recs = [r for rs in per_word.values() for r in rs[::max(1, len(rs) // 10)][:10]]
    assert len(recs) >= 30
    exact = false = 0
    for r in recs:
        x = place(read_audio_file(r.path, settings.audio), 16000)
        got = engine.recognize(x).canonical
        exact += got == language.parse(r.transcript).canonical
        false += got is not None and got != language.parse(r.transcript).canonical
    assert exact >= 0.5 * len(recs) and false <= 0.05 * len(recs), (exact, false, len(recs))


def test_offline_sweep_replays_the_engine(language, settings):
    """speech.training.embedding_sweep decides every record as the engine would (scalar and vectorised
    forms)."""
    from speech.training import embedding_sweep

    x = np.zeros(16000, np.float32)
    cases = [({"stop": 0.35}, "", "control", "stop"), ({"left": 0.8}, "", "control", "left"),
             ({"go": 0.3, "confirm": 0.3}, "", "control", "go"), ({embedding.NOISE: 0.9}, "", "noise", None),
             ({embedding.COORDINATE: 0.95}, "alpha bravo three", "coordinate", "alpha bravo three"),
             ({embedding.COORDINATE: 0.95}, "alpha charlie three", "coordinate", "alpha bravo three"),
             ({embedding.COORDINATE: 0.95}, "alpha bravo", "coordinate", "alpha bravo three"),
             ({"right": 0.6}, "right", "control", "right"), ({"right": 0.6}, "left", "control", "right"),
             ({"right": 0.45}, "right", "control", "right"), ({"go": 0.6}, "go", "control", "go")]
    # recorded as config/examples/embedding-sweep.toml records: every control word asks the decoder
    e = settings.recognizer.embedding.model_copy(update={
        "min_confidence_control": 1.0, "min_confidence_motion": 1.0, "min_confidence_stop": 1.0,
        "min_confidence_agreed": 0.0})
    recording = SimpleNamespace(recognizer=settings.recognizer.model_copy(update={"embedding": e}))
    records = []
    for probs, decoded, kind, truth in cases:
        r = _engine(language, recording, probs, decoded=decoded or "stop").recognize(x)
        rec = {"condition": "clean", "kind": kind, "heard": r.text,
               "truth": language.parse(truth).canonical if truth else None, **dict(r.evidence)}
        records.append(rec)
    t = {"stop": 0.3, "motion": 0.55, "control": 0.7, "target": 0.5, "word": 0.5, "agreed": 1.0}
    got = [embedding_sweep.decide(r, t, language) for r in records]
    assert got[:3] == [language.parse(w).canonical for w in ("stop", "left", "go")]
    assert got[3] is None and got[4] == language.parse("alpha bravo three").canonical and got[6] is None
    assert got[7:] == [language.parse("right").canonical, language.parse("right").canonical, None,
                       language.parse("go").canonical]
    slow = embedding_sweep.tally(records, t, language)
    fast = embedding_sweep.tally_fast(embedding_sweep._columns(records, language), t)
    assert slow == fast
    assert fast["clean"]["coordinate"] == [1, 1, 3] and fast["clean"]["control"] == [6, 0, 7]
    # motion above 0.6: the decoder's agreement lets the 0.6 "right" through (not the 0.62 "go" it heard
    # as stop), and 0.45 is below the agreement threshold
    t.update(motion=0.7, agreed=0.5)
    got = [embedding_sweep.decide(r, t, language) for r in records]
    assert got[7:] == [language.parse("right").canonical, None, None, None]  # go: never on agreement
    fast = embedding_sweep.tally_fast(embedding_sweep._columns(records, language), t)
    assert embedding_sweep.tally(records, t, language) == fast and fast["clean"]["control"] == [3, 0, 7]
    # go held to its own threshold (the sweep's --go): the 0.6 go and the 0.3 + 0.3 go / confirm drop out
    t = {"stop": 0.3, "motion": 0.55, "control": 0.7, "target": 0.5, "word": 0.5, "agreed": 1.0, "go": 0.9}
    got = [embedding_sweep.decide(r, t, language) for r in records]
    assert got[2] is None and got[10] is None and got[1] == language.parse("left").canonical
    fast = embedding_sweep.tally_fast(embedding_sweep._columns(records, language), t)
    assert embedding_sweep.tally(records, t, language) == fast and fast["clean"]["control"] == [4, 0, 7]


def test_classifier_fit_learns_and_is_deterministic():
    """The recipe's fit on stand-in embeddings (a class = a direction in the 96-d space, variable lengths):
    it separates held-back examples, and the same seed gives the same weights."""
    import torch

    from speech.training.embedding_train import fit, fit_words

    rng = np.random.default_rng(0)
    n_cls = len(embedding.classes())
    centres = rng.standard_normal((n_cls, embedding.EMBED_DIM)).astype(np.float32)
    labels = rng.integers(0, n_cls, 600)
    feats = [(centres[k] + 0.8 * rng.standard_normal((int(rng.integers(6, 20)), embedding.EMBED_DIM)))
             .astype(np.float32) for k in labels]
    quiet = lambda *_: None  # noqa: E731
    net, report = fit(feats[:500], labels[:500], seed=3, epochs=3, progress=quiet, batch=32)
    held = zip(feats[500:], labels[500:], strict=True)
    right = sum(int(np.argmax(embedding.posteriors(net, f))) == k for f, k in held)
    assert right >= 90, right  # of 100; chance is 6
    again, _ = fit(feats[:500], labels[:500], seed=3, epochs=3, progress=quiet, batch=32)
    for a, b in zip(net.state_dict().values(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    words = np.stack([embedding.word_window(f, 40.0) for f in feats]).astype(np.float32)
    wnet, wrep = fit_words(words[:500], labels[:500] % 5, 5, seed=3, epochs=4, progress=quiet)
    with torch.no_grad():
        pred = wnet(torch.from_numpy(words[500:])).argmax(1).numpy()
    assert (pred == labels[500:] % 5).mean() >= 0.8


def test_a_short_utterance_is_centred_in_its_own_background():
    rng = np.random.default_rng(4)
    background = 2e-3
    word = np.concatenate([rng.standard_normal(1600) * background,  # 100 ms pre-roll
                           0.3 * np.sin(2 * np.pi * 300 * np.arange(8000) / 16000),
                           rng.standard_normal(3200) * background]).astype(np.float32)
    out = embedding.centre_in_floor(word, 32000)
    assert out.size == 32000 and out.dtype == np.float32
    lead = (32000 - word.size) // 2
    assert np.array_equal(out[lead : lead + word.size], word)  # the utterance itself, unchanged, centred
    pad = np.concatenate([out[:lead], out[lead + word.size :]])
    assert np.sqrt(np.mean(pad.astype(np.float64) ** 2)) == pytest.approx(background, rel=0.15)
    long = rng.standard_normal(40000).astype(np.float32)
    assert embedding.centre_in_floor(long, 32000) is long  # long enough: as it came


def test_the_engine_decides_a_short_utterance_as_if_floor_surrounded_it(language, settings, monkeypatch):
    """The classifier sees the utterance padded to min_utterance_s; pocketsphinx and the word
    verifier see it as it came, with the word times moved onto the padding."""
    import torch

    seen: list[int] = []
    eng = _engine(language, settings, {embedding.COORDINATE: 0.99})
    eng.embed = lambda x: seen.append(x.size) or np.zeros((5, embedding.EMBED_DIM), np.float32)
    want = int(round(settings.recognizer.embedding.min_utterance_s * 16000))
    eng.recognize(np.full(8000, 1e-3, np.float32))  # 0.5 s, as the endpointer cuts a short word
    assert seen == [want]
    eng.recognize(np.full(want + 800, 1e-3, np.float32))
    assert seen[-1] == want + 800  # a longer utterance is not padded
    centres: list[float] = []
    monkeypatch.setattr(embedding, "word_window",
                        lambda emb, c: centres.append(c) or np.zeros(3 * embedding.EMBED_DIM, np.float32))
    eng.words = (lambda t: torch.zeros(len(t), 2), ["alpha", "<other>"])
    # a word at 10 ms frames 10-30 of the utterance, 25 frames of padding before it: centre 20 + 25
    assert eng.word_agreement(np.zeros((5, embedding.EMBED_DIM)), [("alpha", 10, 30)], 25.0) == 0.5
    assert centres == [45.0]


def test_training_fits_members_on_each_draw_of_the_examples(tmp_path):
    import json

    from speech.training.embedding_train import draw_cache, train_embedding

    rng = np.random.default_rng(3)
    n = len(embedding.classes())
    cache = tmp_path / "examples.npz"  # read, not built: no corpus, no synthesis
    for d in range(2):
        lengths = rng.integers(4, 9, 64)
        np.savez(draw_cache(str(cache), d), lengths=lengths, labels=rng.integers(0, n, 64),
                 features=rng.standard_normal((int(lengths.sum()), embedding.EMBED_DIM)).astype(np.float32),
                 report=json.dumps({"examples": 64, "draw": d}))
    assert draw_cache(str(cache), 1) == str(tmp_path / "examples_draw1.npz")
    nets, report = train_embedding(None, None, None, seed=11, cache=str(cache), members=2, draws=2,
                                   progress=lambda *_: None)
    assert len(nets) == 4 and [d["draw"] for d in report["draws"]] == [0, 1]
    assert [(m["examples_seed"], m["seed"]) for m in report["members"]] == [(11, 11), (11, 12), (12, 11),
                                                                          (12, 12)]
    emb = rng.standard_normal((6, embedding.EMBED_DIM)).astype(np.float32)
    each = np.stack([embedding.posteriors(net, emb) for net in nets])
    assert min(np.abs(each[i] - each[j]).max() for i in range(4) for j in range(i)) > 1e-4
    path = tmp_path / "embedding_classifier.pt"
    embedding.save_classifier(path, nets[0], embedding.classes(), {"width": report["width"]}, report,
                              members=nets[1:])
    np.testing.assert_allclose(embedding.posteriors(embedding.load_classifier(path)[0], emb), each.mean(0),
                               atol=1e-6)
