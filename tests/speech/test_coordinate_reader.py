"""The coordinate reader (speech/coordinate_reader.py): grammar posteriors from CTC outputs, its file,
its decision inside the embedding engine, its recipe and its threshold sweep."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.protocol.language import CommandLanguage
from speech import coordinate_reader, embedding
from speech.embedding import coordinate_words


def _words(language):
    return coordinate_words(language)[:-1]


class _Spikes:
    """Stands in for a reader network: CTC log-probabilities that spell ``spoken`` (one frame a word,
    blanks between and around), ``sure`` of each spike."""

    def __init__(self, words, spoken, sure=0.98, steps=12):
        self.words, self.spoken, self.sure, self.steps = words, spoken.split(), sure, steps

    def __call__(self, x):
        import torch

        c = len(self.words) + 1
        p = np.full((self.steps, c), (1 - self.sure) / (c - 1))
        p[:, 0] = self.sure
        for k, w in enumerate(self.spoken):
            t = 2 + 3 * k
            p[t] = (1 - self.sure) / (c - 1)
            p[t, self.words.index(w) + 1] = self.sure
        return torch.log(torch.tensor(p, dtype=torch.float32))[None]


def _reader(tmp_path, language, nets=None):
    words = _words(language)
    path = tmp_path / "reader.pt"
    coordinate_reader.save_reader(path, [coordinate_reader.build_reader(len(words))], words, {}, {})
    r = coordinate_reader.CoordinateReader(path, language)
    if nets is not None:
        r.nets = nets
    return r


def test_every_coordinate_of_the_template_and_only_those(tmp_path, language):
    r = _reader(tmp_path, language)
    assert len(r.canonicals) == len(language.columns) * len(language.rows) * language.n_depths
    small = CommandLanguage(n_columns=4, n_rows=3, n_depths=2)
    r2 = coordinate_reader.CoordinateReader(tmp_path / "reader.pt", small)
    assert len(r2.canonicals) == 4 * 3 * 2 and "DC2" in r2.canonicals and "EA1" not in r2.canonicals


def test_reads_the_spelled_coordinate_with_a_posterior_over_the_grammar(tmp_path, language):
    words = _words(language)
    emb = np.zeros((12, 96), np.float32)
    for spoken, canonical in (("alpha bravo three", "AB3"), ("kilo kilo nine", "KK9")):
        r = _reader(tmp_path, language, [_Spikes(words, spoken)])
        got = r.read(emb)
        assert got.canonical == canonical and got.posterior > 0.9 and got.second < 0.1
        assert got.posterior_of(canonical) == got.posterior and got.posterior_of("AA1") == 0.0
    # two members: their posteriors are averaged
    r = _reader(tmp_path, language, [_Spikes(words, "alpha bravo three"), _Spikes(words, "alpha bravo four")])
    got = r.read(emb)
    assert got.canonical in ("AB3", "AB4") and 0.4 < got.posterior < 0.6 and 0.4 < got.second < 0.6


def test_too_short_an_input_is_read_as_nothing_sure(tmp_path, language):
    r = _reader(tmp_path, language, [_Spikes(_words(language), "alpha bravo three", steps=5)])
    assert r.read(np.zeros((5, 96), np.float32)).posterior == 0.0
    assert not r.posteriors(np.zeros((5, 96), np.float32)).any()


def test_a_file_that_is_no_reader_or_lacks_a_word_is_named(tmp_path, language):
    import torch

    bad = tmp_path / "bad.pt"
    torch.save({"kind": "something"}, bad)
    with pytest.raises(ValueError, match="not a coordinate reader"):
        coordinate_reader.CoordinateReader(bad, language)
    with pytest.raises(ValueError, match="no such coordinate reader file"):
        coordinate_reader.CoordinateReader(tmp_path / "missing.pt", language)
    cut = tmp_path / "cut.pt"
    _reader(tmp_path, language)
    cut.write_bytes((tmp_path / "reader.pt").read_bytes()[:1000])
    with pytest.raises(ValueError, match="cut.pt: not a readable coordinate reader file"):
        coordinate_reader.CoordinateReader(cut, language)
    with pytest.raises(ValueError, match="no class for .*ten"):
        coordinate_reader.CoordinateReader(tmp_path / "reader.pt", CommandLanguage(n_depths=12))


class _Decoder:
    def __init__(self, text):
        self.text = text

    def decode(self, samples):
        return self.text, [(w, 0, 10) for w in self.text.split()], 100


class _Coordinate:
    """Stands in for the utterance classifier: P(coordinate) 0.9."""

    def __call__(self, emb, mask):
        import torch

        p = np.full(len(embedding.classes()), 0.1 / (len(embedding.classes()) - 1))
        p[embedding.classes().index(embedding.COORDINATE)] = 0.9
        return torch.log(torch.tensor(p, dtype=torch.float32))[None]


def _engine(tmp_path, language, settings, spoken, decoded, sure=0.98, **thresholds):
    e = settings.recognizer.embedding.model_copy(update=thresholds)
    eng = object.__new__(embedding.EmbeddingRecognizer)
    eng.language = language
    eng.settings = settings.recognizer.model_copy(update={"embedding": e})
    eng.net, eng.classes, eng.words = _Coordinate(), embedding.classes(), None
    eng.embed = lambda x: np.zeros((12, embedding.EMBED_DIM), np.float32)
    eng._coordinates, eng._rate = _Decoder(decoded), 16000
    eng.reader = _reader(tmp_path, language, [_Spikes(_words(language), spoken, sure)])
    return eng


def test_engine_takes_the_readers_coordinate_when_pocketsphinx_agrees_or_it_is_sure(
    tmp_path, language, settings
):
    x = np.zeros(16000, np.float32)
    # agreement: accepted at the agreed threshold
    r = _engine(
        tmp_path,
        language,
        settings,
        "alpha bravo three",
        "alpha bravo three",
        min_confidence_reader_agreed=0.5,
        min_confidence_reader=1.0,
    ).recognize(x)
    assert r.canonical == "AB3" and r.reason == "accepted"
    ev = dict(r.evidence)
    assert ev["reader_agrees"] == 1.0 and ev["reader_coordinate"] == "AB3" and ev["reader_posterior"] > 0.9
    # pocketsphinx heard another coordinate: never on the reader alone at 1.0, accepted when sure enough
    r = _engine(
        tmp_path,
        language,
        settings,
        "alpha bravo three",
        "alpha charlie three",
        min_confidence_reader_agreed=0.5,
        min_confidence_reader=1.0,
    ).recognize(x)
    assert r.command is None and r.reason == "readers_disagree"
    r = _engine(
        tmp_path,
        language,
        settings,
        "alpha bravo three",
        "alpha charlie three",
        min_confidence_reader_agreed=0.5,
        min_confidence_reader=0.9,
    ).recognize(x)
    assert r.canonical == "AB3" and r.text == "alpha bravo three" and r.segments == ()
    # pocketsphinx heard no complete coordinate: the reader alone decides
    r = _engine(
        tmp_path,
        language,
        settings,
        "alpha bravo three",
        "alpha bravo",
        min_confidence_reader_agreed=0.5,
        min_confidence_reader=0.9,
    ).recognize(x)
    assert r.canonical == "AB3"
    # an unsure reader: rejected even when pocketsphinx agrees
    r = _engine(
        tmp_path,
        language,
        settings,
        "alpha bravo three",
        "alpha bravo three",
        sure=0.3,
        min_confidence_reader_agreed=0.999,
        min_confidence_reader=1.0,
    ).recognize(x)
    assert r.command is None and r.reason == "reader_unsure"
    # a control word heard by pocketsphinx is still no coordinate
    r = _engine(tmp_path, language, settings, "alpha bravo three", "stop").recognize(x)
    assert r.command is None and r.reason == "not_a_target"


def test_sweep_replays_the_engine(tmp_path, language, settings):
    from speech.training import reader_sweep

    x = np.zeros(16000, np.float32)
    records = []
    cases = [
        ("alpha bravo three", "alpha bravo three", "AB3"),
        ("alpha bravo three", "alpha charlie three", "AB3"),
        ("alpha bravo four", "alpha bravo four", "AB3"),
        ("alpha bravo three", "alpha bravo", "AB3"),
    ]
    for spoken, decoded, truth in cases:
        r = _engine(
            tmp_path,
            language,
            settings,
            spoken,
            decoded,
            sure=0.9,
            min_confidence_reader_agreed=0.0,
            min_confidence_reader=0.0,
        ).recognize(x)
        records.append(
            {
                "condition": "clean",
                "kind": "coordinate",
                "truth": truth,
                "command": r.canonical,
                **dict(r.evidence),
            }
        )
    for agreed, alone in ((0.5, 1.0), (0.5, 0.5), (1.0, 1.0)):
        want = []
        for (spoken, decoded, _), rec in zip(cases, records, strict=True):
            live = _engine(
                tmp_path,
                language,
                settings,
                spoken,
                decoded,
                sure=0.9,
                min_confidence_reader_agreed=agreed,
                min_confidence_reader=alone,
            ).recognize(x)
            want.append(live.canonical)
            assert reader_sweep.decide(rec, agreed, alone) == live.canonical, (spoken, decoded, agreed, alone)
        per = reader_sweep.tally(records, agreed, alone)["clean"]["coordinate"]
        assert per == [sum(w == "AB3" for w in want), sum(w not in (None, "AB3") for w in want), 4]


def test_recipe_fit_learns_to_read_stand_in_sequences():
    """fit_reader on stand-in embeddings (a word = a direction in the 96-d space, held for 2-4 steps)
    learns to spell them (160 steps): the reader reads unseen sequences of the same kind."""
    from speech.training.reader_train import fit_reader

    rng = np.random.default_rng(0)
    n_words = 6
    dirs = rng.standard_normal((n_words, 96)).astype(np.float32)

    def make(n):
        x = np.zeros((n, 18, 96), np.float32)
        lengths, labels = np.zeros(n, int), np.zeros((n, 3), int)
        for i in range(n):
            t = int(rng.integers(1, 3))
            lab = [int(rng.integers(0, 3)), int(rng.integers(0, 3)), int(rng.integers(3, 6))]
            for w in lab:
                d = int(rng.integers(2, 4))
                x[i, t : t + d] = dirs[w] + 0.3 * rng.standard_normal((d, 96))
                t += d + int(rng.integers(1, 3))
            lengths[i], labels[i] = min(18, t + 1), lab
        return x + 0.1 * rng.standard_normal(x.shape).astype(np.float32), lengths, labels

    x, lengths, labels = make(256)
    net, report = fit_reader(x, lengths, labels, n_words, seed=1, epochs=40, progress=lambda m: None)
    assert report["reader_steps"] == 40 * (256 // 64)
    import torch

    xt, lt, yt = make(50)
    right = 0
    with torch.no_grad():
        for i in range(50):
            lp = net(torch.from_numpy(xt[i : i + 1, : lt[i]]))[0].argmax(-1).tolist()
            spelled = [k - 1 for j, k in enumerate(lp) if k != 0 and (j == 0 or lp[j - 1] != k)]
            right += spelled == yt[i].tolist()
    assert right >= 40, right


def test_recipe_examples_are_spoken_coordinates_as_embedding_sequences(monkeypatch, settings, language):
    """reader_examples with stand-ins for the corpus and the synthesiser: every example is letter,
    letter, depth, with its embedding sequence (96 a step, 80 ms apart: 16 steps over the 2 s padding)."""
    from speech.training import reader_train

    rng = np.random.default_rng(4)
    tone = lambda n: np.round(3000 * np.sin(np.arange(n) * 0.05) * rng.uniform(0.5, 1)).astype(np.int16)  # noqa: E731
    monkeypatch.setattr(
        reader_train,
        "real_items",
        lambda *a, **k: ([(tone(8000), "three", 0), (tone(9000), "yes", 0)], [], []),
    )
    monkeypatch.setattr(
        reader_train,
        "synthesize_many",
        lambda plan, audio: [tone(6000).astype(np.float32) / 32767 for _ in plan],
    )
    x, lengths, labels, words, report = reader_train.reader_examples(
        settings, language, None, seed=3, n_sequences=8, progress=lambda m: None
    )
    assert x.shape[0] == 8 and x.shape[2] == 96 and lengths.min() >= 16 and x.shape[1] == lengths.max()
    assert words == _words(language) and report["reader_phrases"] == 2
    from rtctl.protocol.language import NATO, NUMBER_WORDS

    for lab in labels:
        assert words[lab[0]] in NATO and words[lab[1]] in NATO and words[lab[2]] in NUMBER_WORDS


def test_recipe_fits_members_from_a_cache_and_the_file_averages_them(tmp_path, language):
    import json

    from speech.training.reader_train import train_reader

    rng = np.random.default_rng(5)
    words = _words(language)
    cache = tmp_path / "reader.npz"  # read, not built: no corpus, no synthesis
    np.savez(
        cache,
        x=rng.standard_normal((64, 12, 96)).astype(np.float32),
        lengths=np.full(64, 12),
        labels=rng.integers(0, len(words), (64, 3)),
        words=np.array(words),
        report=json.dumps({"n": 64}),
    )
    nets, got_words, report = train_reader(
        None,
        None,
        None,
        seed=7,
        n_sequences=64,
        members=2,
        epochs=1,
        progress=lambda m: None,
        cache=str(cache),
    )
    assert len(nets) == 2 and got_words == words and report["reader_members"] == 2 and report["n"] == 64
    path = tmp_path / "coordinate_reader.pt"
    coordinate_reader.save_reader(path, nets, words, {"width": 128, "hidden": 96}, report)
    both = coordinate_reader.CoordinateReader(path, language)
    emb = rng.standard_normal((12, 96)).astype(np.float32)
    singles = []
    for net in nets:
        one = coordinate_reader.CoordinateReader(path, language)
        one.nets = [net]
        singles.append(one.posteriors(emb))
    assert np.abs(singles[0] - singles[1]).max() > 1e-6  # seeds 7 and 8
    np.testing.assert_allclose(both.posteriors(emb), (singles[0] + singles[1]) / 2, atol=1e-9)
    assert abs(both.posteriors(emb).sum() - 1.0) < 1e-9


def test_shipped_reader_reads_espeak_coordinates(say, language):
    """The shipped reader (speech/weights/coordinate_reader.pt) on espeak-ng's default voice, clean:
    each phrase's coordinate is its best, at a posterior above 0.5."""
    from speech.embedding import DEFAULT_WEIGHTS, SpeechEmbedding, centre_in_floor

    reader = coordinate_reader.CoordinateReader(DEFAULT_WEIGHTS.parent / "coordinate_reader.pt", language)
    embed = SpeechEmbedding()
    for spoken in ("alpha bravo three", "kilo lima seven", "charlie charlie one", "mike echo nine"):
        got = reader.read(embed(centre_in_floor(say(spoken), 32000)))
        assert got.canonical == language.parse(spoken).canonical and got.posterior > 0.5, (spoken, got)
