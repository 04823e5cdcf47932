"""`rtctl bench ar` runs end to end (Zenoh peers, bridge, headless Chromium) and writes its figures."""

from __future__ import annotations

import json

import pytest

from rtctl.cli.__main__ import main

pytestmark = pytest.mark.integration


def test_bench_ar_measures_every_selection(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(
        "[perception.imaging]\nphantom_rows = 96\nphantom_columns = 96\nphantom_slices = 24\n"
        "phantom_pixel_mm = 3.3\nphantom_slice_mm = 3.75\n"
    )
    out = tmp_path / "bench.json"
    rc = main(
        [
            "bench",
            "ar",
            "--selections",
            "5",
            "--warmup",
            "2",
            "--rate-hz",
            "20",
            "--config",
            str(cfg),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["zenoh_ms"]["n"] == 5 and data["zenoh_websocket_ms"]["n"] == 5
    assert data["browser_shown_ms"]["n"] + data["lost_acks"] == 5
    assert data["browser_shown_ms"]["p50"] > data["zenoh_ms"]["p50"] > 0  # the browser path includes Zenoh's


def test_bench_ar_xr_measures_selection_to_xr_frame(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(
        "[perception.imaging]\nphantom_rows = 96\nphantom_columns = 96\nphantom_slices = 24\n"
        "phantom_pixel_mm = 3.3\nphantom_slice_mm = 3.75\n"
    )
    out = tmp_path / "bench.json"
    args = ["bench", "ar", "--xr", "--selections", "5", "--warmup", "2", "--rate-hz", "20"]
    assert main([*args, "--config", str(cfg), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["xr"] is True and data["xr_frames_per_s"] > 0
    assert data["browser_shown_ms"]["n"] + data["lost_acks"] == 5
    assert data["browser_shown_ms"]["p50"] > data["zenoh_ms"]["p50"] > 0
    assert data["xr_last_frame"]["selection"] is not None  # the last XR frame drew a selection
