"""`rtctl bench tracking` runs end to end and reports what it measured (a smoke test, no timing asserted)."""

from __future__ import annotations

import argparse
import json

import pytest

from perception import bench_tracking


@pytest.mark.integration
def test_bench_tracking_reports_its_figures(tmp_path, capsys):
    p = argparse.ArgumentParser()
    p.add_argument("--json")
    bench_tracking.add_arguments(p)
    out = tmp_path / "trk.json"
    args = p.parse_args(
        ["--fps", "30", "--seconds", "1.5", "--image-scale", "0.5", "--no-real", "--json", str(out)]
    )
    assert bench_tracking.run(args) == 0
    text = capsys.readouterr().out
    assert "capture -> loop ms p50 / p95" in text and "640 x 480" in text
    got = json.loads(out.read_text())
    assert not got["failures"]
    (rate,) = got["rates"]
    assert rate["fps"] == 30.0 and rate["pairs_recorded"] == 45
    assert rate["faulty_pairs_registered"] == 0 and rate["misidentified_markers"] == 0
    assert rate["dropped_pairs"] >= rate["faults_injected"]["out_of_sync"]  # the injected faults are counted
    assert rate["published"] > 0 and rate["marker_3d_error_rms_mm"] > 0
