"""`rtctl bench loop` runs end to end (ur-rtde against the simulator, both phases) and writes its JSON.
No rate or latency target is asserted (benchmarks report, tests check): only that both phases were
measured, with figures that are possible."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


def test_bench_loop_measures_an_idle_and_a_loaded_phase(tmp_path):
    out = tmp_path / "loop.json"
    proc = subprocess.run(
        [sys.executable, "-m", "rtctl.cli", "bench", "loop", "--seconds", "2", "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    data = json.loads(out.read_text())
    for phase in (data, data["loaded"]):
        assert phase["seconds"] >= 2.0
        # the loop paces at 500 Hz: cycles / time is the rate it reports, and no more than 500 Hz (+1 %)
        assert phase["cycles"] == pytest.approx(phase["rate_hz"] * phase["seconds"], rel=0.01)
        assert 0 < phase["rate_hz"] <= 505.0
        assert 0.0 <= phase["deadline_miss_pct"] <= 100.0
        c = phase["cycle_compute_us"]
        assert 0 < c["p50"] <= c["p99"] <= c["max"] and math.isfinite(c["max"])
    assert data["moves"] >= 1  # the idle phase streamed real motion, not a parked arm
    assert math.isfinite(data["loaded_vs_idle_compute_p99_ratio"])
