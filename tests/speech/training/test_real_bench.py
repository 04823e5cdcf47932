"""Real-recording benchmark, corpus and fine-tuning on a manifest folder synthesised here (no shared data)."""

import argparse
import csv
import json

import numpy as np
import pytest

from speech.training import real_corpus

WORDS = ["stop", "go", "left", "yes", "no", "three", "seven", "alpha", "bravo", "mike", "zero"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory, settings, espeak):
    """A manifest folder: FLAC and WAV recordings of command words, digits, letters and distractors."""
    import soundfile

    from speech.audio import write_wav
    from speech.training.synthesis import Voice, synthesize

    root = tmp_path_factory.mktemp("real")
    (root / "flac").mkdir()
    rows = []
    people = (("spk-a", "en-us"), ("spk-b", "en-gb"), ("timkahn-phonetic", "en-us"))
    for k, (speaker, voice) in enumerate(people):
        for w in WORDS if speaker != "timkahn-phonetic" else ["alpha", "bravo", "mike"]:
            x = synthesize(w, Voice(voice, 150 + 20 * k, 40), settings.audio)
            x = np.concatenate([np.zeros(3000, np.float32), x, np.zeros(3000, np.float32)])
            name = f"flac/{speaker}_{w}.{'flac' if k != 1 else 'wav'}"
            if k != 1:
                soundfile.write(str(root / name), x, 16000, format="FLAC")
            else:
                write_wav(root / name, x, 16000)
            rows.append([name, w, speaker, "synthetic", "test"])
    with open(root / "manifest.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([["path", "transcript", "speaker", "source", "license"], *rows])
    return root


def test_split_is_by_speaker_and_deterministic():
    parts = {s: real_corpus.split_of(s) for s in (f"speaker-{k}" for k in range(200))}
    assert set(parts.values()) == set(real_corpus.PARTS)
    assert parts == {s: real_corpus.split_of(s) for s in parts}
    share = sum(p == "train" for p in parts.values()) / len(parts)
    assert 0.45 < share < 0.75  # about 60 % of speakers train


def test_manifest_problems_are_named(tmp_path):
    with pytest.raises(real_corpus.ManifestError, match="no manifest.csv"):
        real_corpus.read_manifest(tmp_path)
    (tmp_path / "manifest.csv").write_text("path,words\nx.flac,stop\n")
    with pytest.raises(real_corpus.ManifestError, match="missing column"):
        real_corpus.read_manifest(tmp_path)
    (tmp_path / "manifest.csv").write_text("path,transcript,speaker\nx.flac,stop,a\n")
    with pytest.raises(real_corpus.ManifestError, match="does not exist"):
        real_corpus.read_manifest(tmp_path)


def test_trials_cover_every_kind_and_splice_coordinates(folder, language, settings):
    recs = real_corpus.read_manifest(folder)
    rng = np.random.default_rng(0)
    trials = real_corpus.build_trials(recs, language, settings.audio, "all", rng, 3, 1, 2)
    kinds = {t.kind for t in trials}
    assert kinds == set(real_corpus.KINDS)
    coords = [t for t in trials if t.kind == "coordinate"]
    assert len(coords) == 3
    for t in coords:
        assert t.command.kind.value == "target" and len(t.paths) == 3
        # column and row come from letter recordings, the depth from a digit recording
        assert t.word.split()[0] in ("alpha", "bravo", "mike") and t.word.split()[2] in ("three", "seven")
    stop = next(t for t in trials if t.word == "stop")
    assert stop.command.canonical == "stop"
    assert all(t.command is None for t in trials if t.kind in ("out_of_grammar", "noise"))
    assert {t.word for t in trials if t.kind == "out_of_grammar"} >= {"yes", "no", "zero"}


def test_room_noise_is_the_quiet_part_of_the_recordings():
    rate = 16000
    rng = np.random.default_rng(1)
    hiss = 0.001 * rng.standard_normal(rate)
    word = hiss.copy()
    word[6000:10000] += 0.3 * np.sin(2 * np.pi * 300 * np.arange(4000) / rate)
    noise = real_corpus.room_noise([word.astype(np.float32)], rate, 0.5, rng)
    assert noise.size == rate // 2
    assert np.sqrt(np.mean(noise**2)) < 0.005  # the tone is left out, the hiss kept


def test_conditions_are_parsed_and_bad_ones_named():
    from rtctl.bench.voice_real import conditions

    assert conditions("clean,10,-5") == [None, 10.0, -5.0]
    with pytest.raises(ValueError, match="'loud'"):
        conditions("clean,loud")


def _args(folder, out, **kw):
    ns = argparse.Namespace(
        real=str(folder), part="all", coordinates=3, lone_digits=1, noise_trials=2, max_per_word=0,
        noise="room", snrs="clean,10", engines="neural", front_ends="raw", seed=3, config=None,
        json=str(out), commands=80, oog=40, full=False, tuning=False, validation=False,
    )
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


@pytest.mark.integration
def test_real_benchmark_reports_every_kind_with_intervals(folder, tmp_path, capsys):
    from rtctl.bench import voice as bench_voice

    out = tmp_path / "real.json"
    assert bench_voice.run(_args(folder, out)) == 0
    data = json.loads(out.read_text())
    assert data["conditions"] == ["clean", "10dB"]
    for cond in ("clean", "10dB"):
        entry = data["results"]["neural/raw"][cond]
        assert set(entry["kinds"]) == set(real_corpus.KINDS)
        for v in entry["kinds"].values():
            lo, hi = v["false_ci95_pct"]
            assert 0.0 <= lo <= v["false_pct"] <= hi <= 100.0
            assert v["false_pct"] + v["rejected_pct"] <= 100.0 + 1e-9
        assert "stop" in entry["per_word"] and "spk-a" in entry["per_speaker"]
    assert len(data["clips"]) == 2 * sum(data["trials"].values())
    assert "per word" in capsys.readouterr().out


@pytest.mark.integration
def test_real_benchmark_listen_path_endpoints_each_trial(folder, tmp_path, settings):
    from rtctl.bench import voice as bench_voice

    out = tmp_path / "listen.json"
    assert bench_voice.run(_args(folder, out, snrs="clean", listen=True)) == 0
    data = json.loads(out.read_text())
    assert data["path"] == "listen"
    clips = data["clips"]
    assert len(clips) == sum(data["trials"].values())
    hangover_ms = settings.endpoint.hangover_ms
    frame_ms = settings.endpoint.frame_ms
    accepted = [c for c in clips if c["command"] is not None]
    assert accepted, "the synthetic-voice engine heard none of its own synthesiser's words"
    for c in clips:
        assert c["utterances"] >= 1 or c["kind"] == "noise"  # every spoken trial made an utterance
        wrong = [p for p in c["published"] if p != c["truth"]]  # a false command outweighs a right one
        assert c["command"] == (wrong[0] if wrong else (c["truth"] if c["published"] else None))
        if c["command"] is not None:
            # the endpointer decides a hangover after the end of speech, so no command comes sooner
            assert c["e2e_ms"] >= hangover_ms - frame_ms
            # clean, with the default endpointer: it ends speech where the clean reference does (within
            # a 20 ms audio block), so the operator's latency is the e2e figure
            assert abs(c["e2e_reference_ms"] - c["e2e_ms"]) <= 20.0 + 1e-6, c
        # the trace: every decided piece in order, the published ones being the trial's commands
        assert len(c["trace"]) == c["utterances"]
        assert [t["command"] for t in c["trace"] if t["published"]] == c["published"]
        if c["command"] is not None:  # the trial's command is one of its pieces, with what that piece heard
            assert any(t["published"] and t["command"] == c["command"] and t["heard"] == c["heard"]
                       for t in c["trace"])
    stop = next(c for c in clips if c["word"] == "stop" and c["speaker"] == "spk-a")
    assert stop["published"] == ["stop"] and stop["command"] == "stop"
    # the synthetic-voice engine takes no grammar stream: nothing is decoded while a piece is spoken
    assert all(c["streamed_ms"] == 0.0 for c in clips)
    assert data["results"]["neural/raw"]["clean"]["streamed_ms"]["n"] == len(accepted)
    assert data["results"]["neural/raw"]["clean"]["e2e_reference_ms"]["n"] == len(accepted)
    # stops apart (the safety figure): every spoken stop heard as stop; this engine has no early stop
    stops = [c for c in accepted if c["truth"] == c["command"] == "stop"]
    assert data["results"]["neural/raw"]["clean"]["stop_e2e_reference_ms"]["n"] == len(stops) >= 1
    assert data["results"]["neural/raw"]["clean"]["early_stops"] == 0


def test_real_benchmark_bad_folder_is_a_sentence(tmp_path, capsys):
    from rtctl.bench import voice as bench_voice

    assert bench_voice.run(_args(tmp_path / "nowhere", tmp_path / "x.json")) == 2
    assert "no manifest.csv" in capsys.readouterr().out


def test_flac_is_read_like_wav(tmp_path, settings):
    import soundfile

    from speech.audio import AudioFormatError, read_audio, read_wav, write_wav

    x = (0.3 * np.sin(2 * np.pi * 440 * np.arange(8000) / 8000)).astype(np.float32)
    soundfile.write(str(tmp_path / "a.flac"), x, 8000, format="FLAC", subtype="PCM_16")
    write_wav(tmp_path / "a.wav", x, 8000)
    a, b = read_audio(tmp_path / "a.flac", settings.audio), read_wav(tmp_path / "a.wav", settings.audio)
    assert a.shape == b.shape == (16000,)
    assert np.max(np.abs(a - b)) < 2e-3  # both 16-bit: the same samples after resampling
    (tmp_path / "bad.flac").write_bytes(b"fLaC" + b"\x00" * 40)
    with pytest.raises(AudioFormatError, match="not a readable FLAC"):
        read_audio(tmp_path / "bad.flac", settings.audio)


def test_one_prolific_speaker_is_capped(folder, language, settings):
    recs = real_corpus.read_manifest(folder)
    many = recs + [r for r in recs if r.speaker == "spk-a" and r.transcript == "stop"] * 4
    trials = real_corpus.build_trials(
        many, language, settings.audio, "all", np.random.default_rng(0), 0, 0, 0, max_per_speaker_word=2
    )
    stops = [t for t in trials if t.word == "stop"]
    assert sorted(t.speaker for t in stops) == ["spk-a", "spk-a", "spk-b"]


@pytest.mark.integration
def test_fine_tuning_runs_on_a_manifest_folder_and_checkpoints(tmp_path, settings, language, espeak):
    import soundfile

    from speech.training import real_train
    from speech.training.synthesis import Voice, synthesize

    speaker = next(f"speaker-{k}" for k in range(100) if real_corpus.split_of(f"speaker-{k}") == "train")
    held = next(f"speaker-{k}" for k in range(100) if real_corpus.split_of(f"speaker-{k}") == "test")
    rows = []
    for who in (speaker, held):
        for w in ("stop", "three", "yes"):
            name = f"{who}_{w}.flac"
            x = synthesize(w, Voice("en-us", 160, 50), settings.audio)
            soundfile.write(str(tmp_path / name), x, 16000)
            rows.append([name, w, who, "synthetic", "test"])
    with open(tmp_path / "manifest.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([["path", "transcript", "speaker", "source", "license"], *rows])
    items, digits, sources = real_train.real_items(tmp_path, language, settings, progress=lambda _m: None)
    assert sorted(t for _, t, _ in items) == ["stop", "three", "yes"]  # the train speaker's only
    assert [t for _, t in digits] == ["three"] and sources == ["synthetic (test)"]
    tiny = settings.model_copy(deep=True)
    tiny.training.real = tiny.training.real.model_copy(
        update={"steps": 51, "synthetic_utterances": 4, "letter_takes": 1}
    )
    tiny.training.recognizer_batch = 2
    saved = []
    net, classes, hyper, report = real_train.fine_tune(
        tiny, language, tmp_path, 3, progress=lambda _m: None, checkpoint=lambda *a: saved.append(a[-1])
    )
    assert saved == [50] and report["steps"] == 51 and report["real_recordings"] == 3
    assert np.isfinite(report["final_loss"]) and classes[-1] == "<garbage>"
