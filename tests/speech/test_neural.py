"""The neural recognizer (speech/neural.py): shipped weights on espeak-ng speech, grammar, config, errors."""

import numpy as np
import pytest

from rtctl.config import ConfigError, load_config
from rtctl.protocol.language import CONTROL_WORDS, CommandError, CommandLanguage
from speech import neural
from speech.settings import SpeechSettings


@pytest.fixture(scope="module")
def engine(language, settings):
    from speech.neural import NeuralRecognizer

    return NeuralRecognizer(language, settings.recognizer, settings.audio.sample_rate_hz)


def test_phrases_are_enumerated_from_the_language():
    lang = CommandLanguage(3, 2, 4)
    ph = neural.phrases(lang)
    assert len(ph) == 3 * 2 * 4 + len(CONTROL_WORDS)
    assert ("charlie bravo four", lang.parse("CB4")) in ph
    assert ("confirm", lang.parse("go")) in ph and ("show path", lang.parse("show path")) in ph
    assert neural.classes_for(lang)[0] == neural.BLANK and neural.classes_for(lang)[-1] == neural.GARBAGE


@pytest.mark.integration
@pytest.mark.parametrize(
    "text, command",
    [
        ("alpha bravo three", "AB3"),
        ("mike lima nine", "ML9"),
        ("echo delta one", "ED1"),
        ("stop", "stop"),
        ("confirm", "go"),
        ("show path", "show path"),
        ("left", "left"),
        ("disarm", "disarm"),
    ],
)
def test_clean_commands_are_recognised(engine, say, text, command):
    r = engine.recognize(say(text))
    assert r.canonical == command, (r.text, r.reason, r.confidence)
    assert r.reason == "accepted" and 0.0 < r.confidence <= 1.0


@pytest.mark.integration
@pytest.mark.parametrize("text", ["the weather is nice today", "hello doctor", "india alpha", "charlie"])
def test_out_of_grammar_speech_is_rejected(engine, say, text):
    r = engine.recognize(say(text))
    assert r.command is None, (text, r.text, r.confidence)


def test_noise_only_is_rejected(engine, settings):
    from speech.training.robot_noise import robot_noise

    for seed in range(3):
        x = 0.05 * robot_noise(32000, 16000, np.random.default_rng(seed))
        r = engine.recognize(x.astype(np.float32))
        assert r.command is None, (seed, r.text, r.confidence)


def test_too_short_audio_is_rejected_not_an_error(engine):
    r = engine.recognize(np.zeros(800, np.float32))
    assert r.command is None and r.reason == "too_short"


def test_config_validation_names_the_key(tmp_path):
    for body, key in (
        ('[speech.recognizer]\nengine = "kaldi"\n', "engine"),
        ("[speech.recognizer.neural]\nmin_confidence = 1.5\n", "min_confidence"),
        ("[speech.recognizer.neural]\nthreshold = 0.5\n", "threshold"),
        ("[speech.training]\nrecognizer_steps = 0\n", "recognizer_steps"),
        ("[speech.training]\nrecognizer_snr_min_db = 30.0\n", "recognizer_snr_min_db"),  # above the max
        ("[speech.training.wide_recognizer]\nsnr_max_db = -20.0\n", "snr_max_db"),
        ("[speech.recognizer.neural]\nframe_phases = 0\n", "frame_phases"),
        ("[speech.recognizer.neural]\ndecode_threads = 0\n", "decode_threads"),
        ("[speech.recognizer.neural]\nmax_twin_ratio = 0.0\n", "max_twin_ratio"),
        ('[speech.recognizer.neural]\nconfusable_twins = [["five"]]\n', "confusable_twins"),
        ("[speech.recognizer.neural]\nmin_confidence_control = 2.0\n", "min_confidence_control"),
        ("[speech.training]\nrecognizer_emphasis_fraction = 1.5\n", "recognizer_emphasis_fraction"),
        ("[speech.training.wide_recognizer]\nemphasis_fraction = -0.1\n", "emphasis_fraction"),
    ):
        path = tmp_path / "bad.toml"
        path.write_text(body)
        with pytest.raises(ConfigError, match=key):
            load_config(path)
    assert SpeechSettings().recognizer.engine in ("embedding", "neural", "pocketsphinx", "both")


def test_corrupt_or_missing_weights_are_clear_errors(tmp_path, language):
    bad = tmp_path / "recognizer.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="cannot load neural recognizer"):
        neural.NeuralDecoder.load(bad, language)
    with pytest.raises(ValueError, match="train-denoiser --only recognizer"):
        neural.NeuralDecoder.load(tmp_path / "missing.pt", language)


def test_engine_choice(settings, language):
    from speech.engines import AgreementRecognizer, build_recognizer

    with pytest.raises(ValueError, match="unknown recognition engine"):
        build_recognizer("kaldi", language, settings)
    shared: dict = {}
    both = build_recognizer("both", language, settings, shared)
    assert isinstance(both, AgreementRecognizer)
    assert build_recognizer("neural", language, settings, shared) is both.neural


@pytest.mark.integration
def test_tiny_training_is_deterministic(settings, language, espeak):
    import torch

    from speech.training.neural_train import train_recognizer

    s = settings.model_copy(deep=True)
    s.training.recognizer_utterances = 6
    s.training.recognizer_steps = 2
    s.training.recognizer_batch = 4
    s.training.recognizer_hidden = 8
    s.training.recognizer_channels = 8
    s.training.recognizer_synthesisers = ["espeak-ng"]  # CI has espeak-ng only
    torch.use_deterministic_algorithms(True)
    nets = [train_recognizer(s, language, seed, progress=lambda _: None)[0] for seed in (3, 3, 4)]
    a, b, c = (n.state_dict() for n in nets)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)
    x = neural.features(np.zeros(16000, np.float32) + 1e-3)
    assert nets[0](x).shape[-1] == len(neural.classes_for(language))


def test_training_mix_snr_follows_the_configured_range(monkeypatch):
    from speech.training import neural_train
    from speech.training.train import wide_settings

    drawn = []

    def spy(clean, noise, snr_db, rate):
        drawn.append(snr_db)
        return clean + noise

    monkeypatch.setattr(neural_train, "mix_at_snr", spy)  # the name make_batch calls
    items = [(np.full(1600, 1000, np.int16), "stop", [1])] * 64
    noises = [np.zeros(32000, np.float32)]
    for snr_range in ((-8.0, 25.0), (-10.0, 15.0)):
        drawn.clear()
        neural_train.make_batch(
            items, list(range(64)), noises, np.random.default_rng(3), 16000, 1e-4, snr_range
        )
        assert drawn and min(drawn) >= snr_range[0] and max(drawn) <= snr_range[1]
        assert max(drawn) - min(drawn) > 0.6 * (snr_range[1] - snr_range[0])  # spread over the range
    # the default range takes the same draws as before the setting existed: the shipped batches
    a = neural_train.make_batch(items, list(range(8)), noises, np.random.default_rng(4), 16000, 1e-4)
    b = neural_train.make_batch(
        items, list(range(8)), noises, np.random.default_rng(4), 16000, 1e-4, (-8.0, 25.0)
    )
    assert np.array_equal(a[0], b[0])
    wide = wide_settings(
        SpeechSettings.model_validate({"training": {"wide_recognizer": {"snr_min_db": -10}}})
    )
    assert (wide.training.recognizer_snr_min_db, wide.training.recognizer_snr_max_db) == (-10.0, 25.0)


def _planned_texts(monkeypatch, language, training: dict, n: int = 2000) -> list[str]:
    """The texts synthesize_items draws (synthesis replaced by silence: only the draws matter)."""
    from speech.training import neural_train, synthesis

    monkeypatch.setattr(neural_train, "missing_synthesisers", lambda engines: [])  # where it is called
    s = SpeechSettings.model_validate({"training": training})
    pool = set(synthesis.voices_of(s.training.recognizer_synthesisers, s.training.recognizer_espeak_variants))

    def silent(plan, audio):
        assert all(v.name in pool for _, v in plan)  # a training voice for every text
        return [np.zeros(160) for _ in plan]

    monkeypatch.setattr(neural_train, "synthesize_many", silent)
    items = neural_train.synthesize_items(s, language, n, np.random.default_rng(11), set())
    return [text for _, text, _ in items]


def test_confusable_word_emphasis_draws_more_of_those_commands(monkeypatch, language):
    from speech.training import neural_train
    from speech.training.train import wide_settings

    plain = _planned_texts(monkeypatch, language, {})
    # words without a fraction take exactly the default draws (the shipped networks' data)
    assert _planned_texts(monkeypatch, language, {"recognizer_emphasis_words": ["five"]}) == plain
    stressed = _planned_texts(
        monkeypatch,
        language,
        {"recognizer_emphasis_words": ["five", "nine", "up"], "recognizer_emphasis_fraction": 0.3},
    )

    def share(texts, targets: bool) -> float:
        cmds = [
            t for t in texts if t in set(p for p, c in neural.phrases(language) if bool(c.column) == targets)
        ]
        hit = [t for t in cmds if {"five", "nine", "up"} & set(t.split())]
        return len(hit) / len(cmds)

    # depth five or nine: 2 in 9 targets by default, 0.3 + 0.7 * 2 / 9 = 0.46 with emphasis
    assert share(plain, True) < 0.3 and share(stressed, True) > 0.38
    assert share(plain, False) < 0.13 and share(stressed, False) > 0.25  # "up": 1 in 14 control phrases
    with pytest.raises(ValueError, match="'fivee'"):
        neural_train.emphasis_pools(language, ["fivee", "nine"], neural.phrases(language))
    wide = wide_settings(
        SpeechSettings.model_validate(
            {"training": {"wide_recognizer": {"emphasis_words": ["up"], "emphasis_fraction": 0.3}}}
        )
    )
    assert (
        wide.training.recognizer_emphasis_words == ["up"]
        and wide.training.recognizer_emphasis_fraction == 0.3
    )


def test_training_negatives_and_masking(language):
    import torch

    from speech.training import neural_train

    rng = np.random.default_rng(0)
    vocab = set(language.vocabulary())
    strings = [neural_train._vocabulary_string(language, rng) for _ in range(200)]
    assert all(1 <= len(s.split()) <= 3 and set(s.split()) <= vocab for s in strings)
    assert any(len(s.split()) == 1 for s in strings)  # lone words are negatives too
    mel = torch.ones(3, 100, neural.N_MELS)
    neural_train.spec_augment(mel, np.random.default_rng(1), max_band=6, max_frames=5)
    masked = (mel == 0).float()
    assert 0 < masked.mean() < 0.4  # some bands / frames masked, most kept
    assert masked.sum(dim=(1, 2)).min() > 0  # every example


def test_near_misses_are_garbage_and_never_a_benchmark_item(language):
    from speech import neural
    from speech.training import corpus, neural_train

    vocab = set(language.vocabulary())
    assert not set(neural_train.NEAR_MISS_WORDS) & vocab  # look-alikes, never a command word
    assert set(neural_train.NEAR_MISSES) <= vocab  # each list is the neighbours of a real word
    assert {"shop", "top", "step", "spot"} <= set(neural_train.NEAR_MISSES["stop"].split())
    # the benchmark's out-of-grammar items stay unseen: none of their words is a near miss
    bench_words = {w for p in corpus.PARTIAL_COMMANDS + corpus.OUT_OF_GRAMMAR for w in p.split()}
    assert not bench_words & set(neural_train.NEAR_MISS_WORDS)  # "show", "path", "done" ...
    rng = np.random.default_rng(0)
    classes = neural.classes_for(language)
    index = {w: i for i, w in enumerate(classes)}
    draws = [neural_train._near_miss(language, rng) for _ in range(300)]
    lone = [d for d in draws if " " not in d]
    assert 150 < len(lone) < 270  # mostly alone, sometimes beside a vocabulary word
    for d in draws:
        lab = neural_train.label(d, index, index[neural.GARBAGE])
        assert lab.count(index[neural.GARBAGE]) == 1 and len(lab) == len(d.split())


def test_tract_perturbation():
    from speech.training import neural_train

    rng = np.random.default_rng(0)
    ds = [neural_train.tract_factor(rng) for _ in range(400)]
    assert set(ds) <= set(range(18, 23)) and 0.3 < ds.count(20) / 400 < 0.5  # 1/4 + 3/4 x 1/5
    x = np.random.default_rng(1).standard_normal(2000).astype(np.float32)
    assert neural_train.perturb_tract(x, 20) is x
    assert abs(neural_train.perturb_tract(x, 22).size - 2000 * 20 / 22) < 1  # 0.91x: a longer vocal tract


@pytest.mark.integration
def test_near_misses_switch_changes_only_the_mix(settings, language, espeak):
    from speech.training import neural_train

    s = settings.model_copy(deep=True)
    s.training.recognizer_synthesisers = ["espeak-ng"]  # CI has espeak-ng only
    texts = {}
    for near in (True, False):
        s.training.recognizer_near_misses = near
        items = neural_train.synthesize_items(s, language, 40, np.random.default_rng(2), set())
        texts[near] = [t for _, t, _ in items]
    near_words = set(neural_train.NEAR_MISS_WORDS)
    # slot 15 of every 20 is a near miss (alone or beside a vocabulary word) when on; off, no near miss
    assert all(set(texts[True][k].split()) & near_words for k in (15, 35))
    assert texts[True][:12] == texts[False][:12]  # commands drawn alike before the first difference


class _FixedNet:
    """A stand-in network: the same (frames, classes) log-probabilities for any input of the batch."""

    def __init__(self, lp):
        import torch

        self.lp = torch.as_tensor(lp, dtype=torch.float32)

    def eval(self):
        return self

    def __call__(self, mel):
        return self.lp.unsqueeze(0).expand(mel.shape[0], *self.lp.shape)


def _frames(classes, spikes, n_frames=20):
    """Log-probs with blank everywhere except ``spikes`` {frame: {word: probability}} (rest blank)."""
    p = np.full((n_frames, len(classes)), 1e-6)
    p[:, 0] = 1.0
    for t, words in spikes.items():
        p[t, 0] = 1.0 - sum(words.values())
        for w, q in words.items():
            p[t, classes.index(w)] = q
    return np.log(p / p.sum(axis=1, keepdims=True))


def test_partial_phrases_are_no_commands_and_cover_prefixes_and_lone_words():
    lang = CommandLanguage()
    partials = neural.partial_phrases(lang)
    assert {"show", "hide", "path", "three", "alpha", "alpha bravo", "india alpha"} <= set(partials)
    commands = {p for p, _ in neural.phrases(lang)}
    assert not commands & set(partials) and "stop" not in partials and len(set(partials)) == len(partials)
    for p in partials:
        with pytest.raises(CommandError):
            lang.parse(p)


def test_a_lone_word_that_is_no_command_takes_its_share_from_the_command_it_resembles(language):
    """'show' heard as 0.45 stop / 0.40 show: without the partial alternatives stop gets ~all of it."""
    classes = neural.classes_for(language)
    lp = _frames(classes, {8: {"stop": 0.45, "show": 0.40}})
    audio = np.zeros(16000, np.float32)
    plain = neural.NeuralDecoder(_FixedNet(lp), classes, language).score(audio)
    with_partials = neural.NeuralDecoder(_FixedNet(lp), classes, language, partials=True).score(audio)
    assert plain.command is not None and plain.command.canonical == "stop"
    # "show" now competes as a non-command alternative: stop's posterior drops by about show's share
    assert with_partials.confidence < plain.confidence - 0.3, (plain.confidence, with_partials.confidence)


def test_an_ensemble_of_equal_networks_changes_nothing(language):
    classes = neural.classes_for(language)
    lp = _frames(classes, {5: {"alpha": 0.9}, 10: {"bravo": 0.8}, 15: {"three": 0.7}})
    one = neural.NeuralDecoder(_FixedNet(lp), classes, language)
    two = neural.NeuralDecoder(_FixedNet(lp), classes, language, extra_networks=(_FixedNet(lp),))
    audio = np.zeros(16000, np.float32)
    a, b = one.score(audio), two.score(audio)
    assert a.command == b.command and a.command.canonical == "AB3"
    assert a.confidence == pytest.approx(b.confidence, abs=1e-5)


def test_an_ensemble_fuses_phrase_scores_between_its_members(language):
    """Members' CTC log-likelihoods are averaged per phrase: the fused confidence lies between theirs."""
    classes = neural.classes_for(language)
    audio = np.zeros(16000, np.float32)
    sure, unsure = (
        _FixedNet(_frames(classes, {8: {"stop": 0.9}})),
        _FixedNet(_frames(classes, {8: {"stop": 0.3}})),
    )
    alone = [neural.NeuralDecoder(net, classes, language).score(audio).confidence for net in (sure, unsure)]
    fused = neural.NeuralDecoder(sure, classes, language, extra_networks=(unsure,)).score(audio)
    assert fused.command.canonical == "stop" and alone[1] < fused.confidence < alone[0], (
        alone,
        fused.confidence,
    )


def test_every_members_greedy_path_is_an_alternative(language):
    """A member that hears "show" (not a command) adds that path, which takes probability from stop."""
    classes = neural.classes_for(language)
    audio = np.zeros(16000, np.float32)
    stop, show = (
        _FixedNet(_frames(classes, {8: {"stop": 0.6}})),
        _FixedNet(_frames(classes, {8: {"show": 0.6}})),
    )
    alone = neural.NeuralDecoder(stop, classes, language).score(audio)
    both = neural.NeuralDecoder(stop, classes, language, extra_networks=(show,)).score(audio)
    assert alone.command.canonical == "stop" and both.command is None and both.free_text == "stop"


class _ShiftSeeingNet(_FixedNet):
    """Hears "stop" clearly only in the framing that starts one 10-ms frame late (row 1 of a batch of
    framings), else unsure of it; records the (batch, frames) shapes it was given."""

    def __init__(self, lp_unsure, lp_sure):
        super().__init__(lp_unsure)
        self.sure, self.seen = _FixedNet(lp_sure), []

    def __call__(self, mel):
        import torch

        self.seen.append(tuple(mel.shape[:2]))
        rows = [(self.sure.lp if k == 1 else self.lp) for k in range(mel.shape[0])]
        return torch.stack(rows)


def test_frame_phases_score_every_shifted_framing_and_average_them(language):
    classes = neural.classes_for(language)
    audio = np.zeros(16000, np.float32)
    frames = neural.features(audio).shape[1]
    sure, unsure = _frames(classes, {8: {"stop": 0.9}}), _frames(classes, {8: {"stop": 0.3}})
    net = _ShiftSeeingNet(unsure, sure)
    one = neural.NeuralDecoder(net, classes, language).score(audio)
    three = neural.NeuralDecoder(net, classes, language, frame_phases=3)
    net.seen.clear()
    fused = three.score(audio)
    assert net.seen == [(3, frames - 2)]  # shifts 0, 1, 2 of the same features, in one batch
    alone = neural.NeuralDecoder(_FixedNet(sure), classes, language).score(audio)
    # one framing in three hears stop clearly: the fused confidence lies between the framings'
    assert fused.command.canonical == "stop" and one.confidence < fused.confidence < alone.confidence
    with pytest.raises(ValueError, match="frame_phases must be 1..3"):
        neural.NeuralDecoder(net, classes, language, frame_phases=4)


def test_ensemble_members_must_share_the_classes(tmp_path, language):
    classes = neural.classes_for(language)
    for name, member_classes in (("a.pt", classes), ("b.pt", classes + ["extra"])):
        net = neural.build_network(len(member_classes), hidden=8, channels=8)
        neural.save_state(tmp_path / name, net, member_classes, {"hidden": 8, "channels": 8})
    with pytest.raises(ValueError, match="ensemble member .*b.pt has other classes"):
        neural.NeuralDecoder.load(tmp_path / "a.pt", language, extra_paths=(tmp_path / "b.pt",))
    assert (
        len(neural.NeuralDecoder.load(tmp_path / "a.pt", language, extra_paths=(tmp_path / "a.pt",)).networks)
        == 2
    )


def test_the_shipped_engine_is_the_six_network_ensemble(engine):
    # recognizer.pt + recognizer_wide.pt + recognizer_wide_s6 / _s7 / _s8 / _s9.pt
    assert len(engine.decoder.networks) == 6
    with pytest.raises(ValueError, match="missing"):
        neural.NeuralDecoder.load(
            neural.DEFAULT_WEIGHTS, CommandLanguage(), extra_paths=("/nonexistent/w.pt",)
        )


def test_frame_phases_on_audio_too_short_to_shift(language):
    classes = neural.classes_for(language)
    net = _FixedNet(_frames(classes, {}))
    decoder = neural.NeuralDecoder(net, classes, language, frame_phases=3)
    assert len(decoder.member_log_probs(np.zeros(400, np.float32))) == 1  # 3 log-mel frames: one framing
    assert len(decoder.member_log_probs(np.zeros(16000, np.float32))) == 3


def test_member_agreement_is_the_least_sure_networks_own_posterior(language, settings):
    classes = neural.classes_for(language)
    audio = np.zeros(16000, np.float32)
    target = {5: {"alpha": 0.9}, 10: {"bravo": 0.9}, 15: {"three": 0.9}}
    sure = _FixedNet(_frames(classes, target))
    doubtful = _FixedNet(
        _frames(classes, {5: {"alpha": 0.9}, 10: {"bravo": 0.9}, 15: {"three": 0.45, "four": 0.45}})
    )
    one = neural.NeuralDecoder(sure, classes, language).score(audio)
    alone = neural.NeuralDecoder(doubtful, classes, language).score(audio)
    fused = neural.NeuralDecoder(sure, classes, language, extra_networks=(doubtful,)).score(audio)
    assert one.member_agreement == 1.0  # one network: nothing to disagree with
    assert fused.command.canonical == "AB3" and fused.member_agreement == pytest.approx(
        alone.confidence, abs=0.02
    )
    assert fused.member_agreement < 0.6 < fused.confidence
    # the recognizer's rule: a command the doubtful network alone gives < min_member_agreement is rejected
    recognizer = neural.NeuralRecognizer(
        language,
        settings.recognizer.model_copy(deep=True),
        decoder=neural.NeuralDecoder(sure, classes, language, extra_networks=(doubtful,)),
    )
    recognizer.settings.neural.min_confidence = 0.5
    assert recognizer.recognize(audio).reason == "accepted"  # off by default
    recognizer.settings.neural.min_member_agreement = 0.6
    r = recognizer.recognize(audio)
    assert r.command is None and r.reason == "networks_disagree" and r.member_agreement < 0.6
    # stop is never held back by disagreement
    stop_sure, stop_doubtful = (
        _FixedNet(_frames(classes, {8: {"stop": 0.9}})),
        _FixedNet(_frames(classes, {8: {"stop": 0.3}})),
    )
    recognizer.decoder = neural.NeuralDecoder(stop_sure, classes, language, extra_networks=(stop_doubtful,))
    recognizer.settings.neural.min_confidence_stop = 0.1
    r = recognizer.recognize(audio)
    assert r.command is not None and r.command.canonical == "stop" and r.member_agreement < 0.6


def test_confusable_twins_map_a_heard_word_to_the_command_it_may_have_been(language):
    twins = neural.confusable_twins(language, [("five", "nine")])
    assert twins["AB5"] == ("AB9",) and twins["MM5"] == ("MM9",)
    assert "AB9" not in twins and "stop" not in twins  # one direction only; no five, no twin
    assert len(twins) == 13 * 13  # every column x row at depth five (NATO columns and rows A-M)
    assert neural.confusable_twins(language, []) == {}
    with pytest.raises(ValueError, match="'niner'"):
        neural.confusable_twins(language, [("five", "niner")])


def _five_or_nine(classes, p_nine: float):
    return _FixedNet(
        _frames(classes, {5: {"alpha": 0.9}, 10: {"bravo": 0.9}, 15: {"five": 0.95 - p_nine, "nine": p_nine}})
    )


def test_a_five_that_may_be_a_nine_is_rejected_not_misheard(language, settings):
    classes = neural.classes_for(language)
    audio = np.zeros(16000, np.float32)
    s = settings.recognizer.model_copy(deep=True)
    s.neural.min_confidence = 0.5
    assert s.neural.confusable_twins == [("five", "nine")] and s.neural.max_twin_ratio == 0.1  # the defaults
    doubtful = neural.NeuralRecognizer(
        language, s, decoder=neural.NeuralDecoder(_five_or_nine(classes, 0.2), classes, language)
    )
    r = doubtful.recognize(audio)
    # AB5 wins with about 0.75 / 0.95 of the posterior (over 0.5) but AB9 holds about a third of that
    assert r.command is None and r.reason == "confusable_twin" and r.confidence > 0.5
    assert r.twin_ratio == pytest.approx(0.2 / 0.75, rel=0.05)
    clear = neural.NeuralRecognizer(
        language, s, decoder=neural.NeuralDecoder(_five_or_nine(classes, 0.01), classes, language)
    )
    r = clear.recognize(audio)
    assert r.canonical == "AB5" and r.reason == "accepted" and r.twin_ratio < 0.1
    # a nine is never held back by the five (one direction), and [] switches the rule off
    nine = _FixedNet(
        _frames(classes, {5: {"alpha": 0.9}, 10: {"bravo": 0.9}, 15: {"nine": 0.75, "five": 0.2}})
    )
    assert (
        neural.NeuralRecognizer(language, s, decoder=neural.NeuralDecoder(nine, classes, language))
        .recognize(audio)
        .canonical
        == "AB9"
    )
    # a stop is never held back by a twin, even one configured against it
    s.neural.confusable_twins, s.neural.min_confidence_stop = [("stop", "up")], 0.3
    heard_stop = _FixedNet(_frames(classes, {8: {"stop": 0.6, "up": 0.35}}))
    r = neural.NeuralRecognizer(
        language, s, decoder=neural.NeuralDecoder(heard_stop, classes, language)
    ).recognize(audio)
    assert r.canonical == "stop" and r.twin_ratio > 0.1
    s.neural.confusable_twins = []
    off = neural.NeuralRecognizer(
        language, s, decoder=neural.NeuralDecoder(_five_or_nine(classes, 0.2), classes, language)
    )
    assert off.recognize(audio).canonical == "AB5"


def test_control_words_take_their_own_threshold_when_set(language, settings):
    s = settings.recognizer.model_copy(deep=True)
    classes = neural.classes_for(language)
    rec = neural.NeuralRecognizer(
        language, s, decoder=neural.NeuralDecoder(_FixedNet(_frames(classes, {})), classes, language)
    )
    arm, target = language.parse("arm"), language.parse("alpha bravo three")
    s.neural.min_confidence, s.neural.min_confidence_control = 0.7, None
    assert rec.threshold(arm) == rec.threshold(target) == 0.7  # unset: min_confidence, as before
    s.neural.min_confidence_control = 0.6
    assert (rec.threshold(arm), rec.threshold(target)) == (0.6, 0.7)
    assert rec.threshold(language.parse("stop")) == s.neural.min_confidence_stop
    assert rec.threshold(language.parse("go")) == s.neural.min_confidence_motion


def test_decode_threads_give_the_same_scores_as_one_after_another(engine, language):
    """The shipped ensemble on two threads: every network's log-probabilities and the decision are
    exactly those of the sequential run, in ensemble order."""
    import torch

    rng = np.random.default_rng(3)  # 1.5 s of a tone in noise: any audio, the same for both
    t = np.arange(24000) / 16000.0
    audio = (0.1 * np.sin(2 * np.pi * 220 * t) + 0.03 * rng.standard_normal(t.size)).astype(np.float32)
    others = tuple(engine.decoder.networks[1:])
    serial = neural.NeuralDecoder(
        engine.decoder.network, engine.decoder.classes, language, extra_networks=others
    )
    threaded = neural.NeuralDecoder(
        engine.decoder.network,
        engine.decoder.classes,
        language,
        extra_networks=others,
        decode_threads=2,
    )
    a, b = serial.member_log_probs(audio), threaded.member_log_probs(audio)
    assert len(a) == len(b) == len(engine.decoder.networks)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not any(lp.requires_grad for lp in b)  # no autograd graph kept on the worker threads
    s, t = serial.score(audio), threaded.score(audio)
    assert (s.command, s.confidence, s.member_agreement) == (t.command, t.confidence, t.member_agreement)
    with pytest.raises(ValueError, match="decode_threads must be 1..8"):
        neural.NeuralDecoder(engine.decoder.network, engine.decoder.classes, language, decode_threads=0)
