"""`rtctl bench tracking` runs end to end and reports what it measured (a smoke test, no timing asserted)."""

from __future__ import annotations

import argparse
import json

import pytest

from rtctl.bench import tracking as bench_tracking


@pytest.mark.integration
def test_bench_tracking_reports_its_figures(tmp_path, capsys):
    p = argparse.ArgumentParser()
    p.add_argument("--json")
    bench_tracking.add_arguments(p)
    out = tmp_path / "trk.json"
    args = p.parse_args(
        ["--fps", "30", "--seconds", "1.5", "--image-scale", "0.5", "--no-real", "--repeats", "1"]
        + ["--json", str(out)]
    )
    assert bench_tracking.run(args) == 0
    text = capsys.readouterr().out
    assert "capture -> loop ms p50 / p95" in text and "640 x 480" in text
    assert "p95 / baseline p95" in text and "load average" in text
    got = json.loads(out.read_text())
    assert not got["failures"]
    assert [p["pipeline"] for p in got["plays"]] == ["baseline", "tuned"]
    assert [p["image_format"] for p in got["plays"]] == ["jpg", "pgm"]
    for rate in got["plays"]:  # both pipelines played the same exposures
        assert rate["fps"] == 30.0 and rate["pairs_recorded"] == 45
        assert rate["faulty_pairs_registered"] == 0 and rate["misidentified_markers"] == 0
        # the injected faults are counted: dropped at pairing, or skipped unread by a reader behind time
        assert rate["dropped_pairs"] + rate["reader_skipped_late"] >= rate["faults_injected"]["out_of_sync"]
        assert rate["published"] > 0 and rate["marker_3d_error_rms_mm"] > 0
        assert len(rate["load_average_1min"]) == 2
    stages = got["stages"]["30"]
    assert stages["baseline"]["detect_ms_p50"] > 0 and stages["tuned"]["read_ms_p50"] > 0
    assert set(got["pooled"]["30"]) == {"baseline", "tuned"}
