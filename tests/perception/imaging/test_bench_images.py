"""`rtctl bench images` runs end to end on a small phantom and writes its figures."""

from __future__ import annotations

import json

from rtctl.cli.__main__ import main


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


def test_bench_images_real_part_says_when_there_is_no_data(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = main(["bench", "images", "--real-only", "--real", str(tmp_path / "none"), "--json", str(out)])
    assert rc == 0
    assert "real MRI: no study" in capsys.readouterr().out
    assert json.loads(out.read_text())["real_mri"]["available"] is False


def test_bench_images_real_part_on_a_small_synthetic_study(tmp_path, capsys):
    """The real-MRI figures on a study laid out like PROSTATEx: two references, an ellipsoidal gland."""
    import numpy as np

    from perception.imaging.io import Volume, write_volume

    study = tmp_path / "studies" / "case-1"
    nz, ny, nx = 12, 64, 64
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    x, y, z = (i - 32) * 1.0, (j - 32) * 1.0, (k - 6) * 3.0
    gland = (x / 18) ** 2 + (y / 14) ** 2 + (z / 13) ** 2 <= 1
    other = ((x - 1) / 18) ** 2 + (y / 14) ** 2 + (z / 13) ** 2 <= 1
    img = np.where(gland, 400.0, 300.0).astype(np.float32)
    geom = ((1.0, 1.0, 3.0), (-32.0, -32.0, -18.0), np.eye(3))
    write_volume(Volume(img, *geom), study / "t2w_tra.nii.gz")
    write_volume(Volume(gland.astype(np.uint8), *geom), study / "label_whole_gland_A.nii.gz")
    write_volume(Volume(other.astype(np.uint8), *geom), study / "label_whole_gland_B.nii.gz")
    out = tmp_path / "bench.json"
    rc = main(["bench", "images", "--real-only", "--real", str(tmp_path / "studies"), "--box-draws", "3",
               "--json", str(out)])  # fmt: skip
    assert rc == 0
    st = json.loads(out.read_text())["real_mri"]["studies"][0]
    mutual = 2 * (gland & other).sum() / (gland.sum() + other.sum())
    assert abs(st["reference_mutual_dice"] - mutual) < 1e-9
    assert st["import"]["surface_distance_mm"]["max"] <= 3.0
    semi = st["semi_automatic"]
    assert semi["tight box, ellipsoid"]["dice"]["A"] > 0.9
    assert semi["tight box, edge"]["dice"]["A"] > 0.9
    for method in ("edge", "ellipsoid"):
        jittered = semi[f"box +-3 mm, {method}"]
        assert jittered["draws"] == 3
        q = jittered["dice_mean_of_refs"]
        assert q["min"] <= q["p5"] <= q["median"] <= 1.0
    assert "semi-automatic prostate on case-1" in capsys.readouterr().out
