"""`rtctl bench speech` (alias `voice`) runs end to end at a tiny size and reports per system and SNR."""

import argparse
import json

import pytest

pytestmark = pytest.mark.integration


def test_speech_is_the_benchmark_name_and_voice_its_alias():
    from rtctl.bench import BENCHMARKS

    assert BENCHMARKS["speech"][0] == BENCHMARKS["voice"][0] == "speech.bench_voice"


def test_tiny_held_out_run_writes_every_measure(tmp_path, espeak, capsys):
    from speech import bench_voice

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
    assert data["timing"]["neural/spectral"]["rtf"]["n"] == 4
    assert set(data["snr_after_db"]) == {"raw", "spectral"}
    assert "neural/raw" in capsys.readouterr().out
