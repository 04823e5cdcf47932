"""`rtctl bench stop` / `rtctl bench command` run end to end (real Zenoh, ur-rtde, simulator) and write
the JSON the issue asks for.  No timing is asserted: only that every latency was measured, is finite,
and that the segments of one stop are in causal order (per trial, so at every percentile)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


def _bench(kind: str, tmp_path: Path, trials: int = 5) -> dict:
    out = tmp_path / f"{kind}.json"
    proc = subprocess.run(
        [sys.executable, "-m", "rtctl.cli", "bench", kind, "--trials", str(trials), "--flood-s", "0",
         "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "p99 ms" in proc.stdout  # the table was printed
    return json.loads(out.read_text())


def _finite_positive(lat: dict) -> bool:
    return all(math.isfinite(lat[k]) and lat[k] > 0 for k in ("p50", "p99", "max"))


def test_bench_stop_measures_each_segment_in_causal_order(tmp_path):
    data = _bench("stop", tmp_path)
    assert data["trials"] == 5 and len(data["samples_ms"]) == 5
    assert data["other"]["trial_failures"] == 0
    assert data["target_p99_ms"] == 4.0
    seen, latched, issued = data["latency_ms"], data["latched_latency_ms"], data["issued_latency_ms"]
    assert _finite_positive(seen) and _finite_positive(latched) and _finite_positive(issued)
    for k in ("p50", "max"):  # latched -> issued -> applied by the simulator, trial by trial
        assert latched[k] <= issued[k] <= seen[k], (k, latched, issued, seen)
    assert data["other"]["stops"] == {"stop_command": 5}  # every stop was the officer's, audited
    assert math.isfinite(data["console_encode_ms"]["p50"])


def test_bench_command_measures_go_to_the_first_servol_the_simulator_saw(tmp_path):
    data = _bench("command", tmp_path)
    assert data["trials"] == 5
    assert data["target_p99_ms"] == 10.0
    assert _finite_positive(data["latency_ms"])
    returned = sorted(data["other"]["go_ms"])  # the servoL call returned in the loop
    assert len(returned) == 5 and all(v > 0 for v in returned)


def test_a_run_that_meets_a_stop_ends_with_a_sentence_and_exit_1(monkeypatch, capsys):
    import argparse

    from rtctl.bench import command, stop

    def stopped(*_a, **_k):
        raise RuntimeError("the service never armed (safety token not seen?); refusals {}")

    monkeypatch.setattr(stop, "measure", stopped)
    args = argparse.Namespace(trials=1, config=None, flood_s=0.0, in_process=False, json=None)
    assert stop.run(args) == 1 and command.run(args) == 1
    out = capsys.readouterr().out
    assert "rtctl bench stop: stopped, no figures: the service never armed" in out
    assert "rtctl bench command: stopped, no figures:" in out
