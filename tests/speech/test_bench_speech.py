"""`rtctl bench speech` (alias `voice`) runs end to end at a tiny size and reports per system and SNR."""

import argparse
import json

import pytest

pytestmark = pytest.mark.integration


def test_speech_is_the_benchmark_name_and_voice_its_alias():
    from rtctl.bench import BENCHMARKS

    assert BENCHMARKS["speech"][0] == BENCHMARKS["voice"][0] == "rtctl.bench.voice"


def test_tiny_held_out_run_writes_every_measure(tmp_path, espeak, capsys):
    from rtctl.bench import voice as bench_voice

    out = tmp_path / "speech.json"
    args = argparse.Namespace(
        commands=2, oog=2, full=False, snrs="20", front_ends="raw,spectral", engines="neural",
        tuning=False, seed=7, config=None, json=str(out),
    )
    assert bench_voice.run(args) == 0
    data = json.loads(out.read_text())
    assert data["held_out"] and set(data["results"]) == {"neural/raw", "neural/spectral"}
    entry = data["results"]["neural/raw"]["20"]
    for key in ("accuracy_pct", "false_command_pct", "rejection_pct", "oog_false_accept_pct", "e2e_p95_ms"):
        assert key in entry
    lo, hi = entry["accuracy_ci95_pct"]  # a 95 % interval around the measured rate, inside [0, 100]
    assert 0.0 <= lo <= entry["accuracy_pct"] <= hi <= 100.0
    lo, hi = entry["false_command_ci95_pct"]
    assert 0.0 <= lo <= entry["false_command_pct"] <= hi <= 100.0
    assert 0.0 <= entry["false_stop_pct"] <= entry["false_command_pct"]
    assert data["timing"]["neural/spectral"]["rtf"]["n"] == 4
    assert set(data["snr_after_db"]) == {"raw", "spectral"}
    assert "neural/raw" in capsys.readouterr().out


def test_validation_voices_are_neither_tuning_nor_held_out(tmp_path, espeak):
    from rtctl.bench import voice as bench_voice
    from speech.training.synthesis import HELD_OUT_VOICES, VALIDATION_VOICES

    out = tmp_path / "val.json"
    args = argparse.Namespace(
        commands=2, oog=1, full=False, snrs="10", front_ends="raw", engines="neural",
        tuning=False, validation=True, seed=7, config=None, json=str(out),
    )
    assert bench_voice.run(args) == 0
    data = json.loads(out.read_text())
    assert data["voice_set"] == "validation" and not data["held_out"]
    assert data["voices"] == VALIDATION_VOICES
    assert {c["voice"] for c in data["clips"]} <= set(VALIDATION_VOICES) - set(HELD_OUT_VOICES)


def test_decode_benchmark_compares_the_trie_with_ctc_loss(tmp_path, capsys):
    from rtctl.bench import decode as bench_decode

    out = tmp_path / "decode.json"
    assert bench_decode.run(argparse.Namespace(repeats=1, config=None, json=str(out))) == 0
    data = json.loads(out.read_text())
    assert {r["seconds"] for r in data["phrase_scoring"]} == {1.0, 2.0, 3.0, 4.0}
    assert len(data["phrase_scoring"]) == 4 * data["networks"]
    for r in data["phrase_scoring"]:
        assert r["max_abs_diff_nats"] < 1e-3  # the same scores as ctc_loss (float32) to 0.001 nat
        assert r["ctc_loss_ms"]["n"] == r["trie_ms"]["n"] == 1 and r["ratio_p50"] > 0
    assert "ratio p50" in capsys.readouterr().out
    assert bench_decode.run(argparse.Namespace(repeats=0, config=None, json=None)) == 2


def test_bench_refuses_a_bad_config_or_missing_weights_with_a_sentence(tmp_path, capsys):
    from rtctl.cli.__main__ import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[speech.recognizer.neural]\nmin_member_agreement = 1.5\n")
    assert main(["bench", "decode", "--config", str(bad)]) == 2
    assert "min_member_agreement = 1.5" in capsys.readouterr().out
    assert main(["bench", "decode", "--config", str(tmp_path / "none.toml")]) == 2
    assert "config file not found" in capsys.readouterr().out
    missing = tmp_path / "missing.toml"
    missing.write_text('[speech.recognizer.neural]\nensemble_weights = ["nope.pt"]\n')
    assert main(["bench", "decode", "--config", str(missing)]) == 2
    assert "nope.pt missing" in capsys.readouterr().out
