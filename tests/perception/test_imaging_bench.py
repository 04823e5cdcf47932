"""`rtctl bench images` runs end to end on a small phantom and writes its figures."""

from __future__ import annotations

import json

from rtctl.cli import main


def test_bench_images_writes_measured_figures(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(
        "[perception.imaging]\nphantom_rows = 96\nphantom_columns = 96\nphantom_slices = 24\n"
        "phantom_pixel_mm = 3.3\nphantom_slice_mm = 3.75\n"
    )
    out = tmp_path / "bench.json"
    rc = main(["bench", "images", "--runs", "1", "--points", "200", "--config", str(cfg), "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["pipeline"]["shape_xyz"] == [96, 96, 24]
    assert data["pipeline"]["slice"]["end_to_end_s"]["n"] == 1
    assert set(data["pipeline"]["slice"]["dice"]) == {"prostate", "bladder", "rectum", "femur", "pubic_bone"}
    assert data["stereo"]["pairs_used"] == 20 and data["stereo"]["stereo_rms_px"] < 0.3
    assert data["triangulation"]["truth rig, 0.2 px"]["n"] >= 200
    assert "triangulation error" in capsys.readouterr().out
