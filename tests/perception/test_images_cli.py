"""`rtctl images` takes the import, semi-automatic or automatic path and says which."""

from __future__ import annotations

import json

import numpy as np
import pytest
import SimpleITK as sitk

from perception.imaging.io import read_volume
from rtctl.cli.__main__ import main

SMALL = (
    "[perception.imaging]\nphantom_rows = 96\nphantom_columns = 96\nphantom_slices = 24\n"
    "phantom_pixel_mm = 3.3\nphantom_slice_mm = 3.75\nmax_faces_per_structure = 3000\n"
)


@pytest.fixture(scope="module")
def phantom_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("ph")
    cfg = d / "small.toml"
    cfg.write_text(SMALL)
    assert main(["images", "--write-phantom", str(d / "t2.nii.gz"), "--write-phantom-truth",
                 str(d / "truth.nii.gz"), "--config", str(cfg)]) == 0  # fmt: skip
    return d, cfg


def _run(args, capsys):
    rc = main(["images", *args, "--no-progress"])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_automatic_path_is_named(phantom_files, tmp_path, capsys):
    d, cfg = phantom_files
    rc, out, err = _run([str(d / "t2.nii.gz"), "--out", str(tmp_path / "o"), "--config", str(cfg)], capsys)
    assert rc == 0, err
    assert "automatic path (thresholds au:" in out
    assert json.loads((tmp_path / "o" / "manifest.json").read_text())["path"] == "automatic"


def test_import_path_meshes_the_imported_labels(phantom_files, tmp_path, capsys):
    d, cfg = phantom_files
    args = [
        str(d / "t2.nii.gz"),
        "--segmentation",
        str(d / "truth.nii.gz"),
        "--truth",
        str(d / "truth.nii.gz"),
    ]
    rc, out, err = _run([*args, "--out", str(tmp_path / "o"), "--config", str(cfg)], capsys)
    assert rc == 0, err
    assert "import path (label map: prostate -> prostate" in out
    m = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert m["path"] == "import" and m["source_format"] == "label map"
    assert set(m["structures"]) == {"prostate", "bladder", "rectum", "femur", "pubic_bone"}
    assert all(s["dice"] == 1.0 for s in m["structures"].values())


def test_semiautomatic_path_from_a_box(phantom_files, tmp_path, capsys):
    d, cfg = phantom_files
    # the phantom's prostate: ellipsoid at (0, 0, -10) mm with semi-axes (22, 17, 18) mm
    box = "prostate:box=-22,-17,-28,22,17,8"
    args = [str(d / "t2.nii.gz"), "--prompt", box, "--truth", str(d / "truth.nii.gz")]
    rc, out, err = _run([*args, "--out", str(tmp_path / "o"), "--config", str(cfg)], capsys)
    assert rc == 0, err
    assert "semi-automatic path (prostate by box-edge)" in out
    m = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert m["path"] == "semi-automatic" and set(m["structures"]) == {"prostate"}
    assert m["structures"]["prostate"]["dice"] > 0.85  # 3.3 mm voxels


def test_import_geometry_mismatch_is_an_error_and_writes_nothing(phantom_files, tmp_path, capsys):
    d, cfg = phantom_files
    truth = read_volume(d / "truth.nii.gz")
    img = sitk.GetImageFromArray(truth.array)
    img.SetSpacing((3.3, 3.3, 3.0))
    img.SetOrigin(truth.origin_mm)
    sitk.WriteImage(img, str(tmp_path / "bad.nii.gz"))
    args = [
        str(d / "t2.nii.gz"),
        "--segmentation",
        str(tmp_path / "bad.nii.gz"),
        "--out",
        str(tmp_path / "o"),
    ]
    rc, _out, err = _run([*args, "--config", str(cfg)], capsys)
    assert rc == 1 and "spacing [3.3, 3.3, 3.0] mm differs from the image's [3.3, 3.3, 3.75] mm" in err
    assert not (tmp_path / "o").exists()
    rc, _out, err = _run([str(d / "t2.nii.gz"), "--segmentation", "x.nii.gz", "--prompt", "p", "--out",
                          str(tmp_path / "o")], capsys)  # fmt: skip
    assert rc == 2 and "not both" in err


def test_automatic_refusal_points_to_the_other_paths(tmp_path, capsys):
    rng = np.random.default_rng(0)
    arr = rng.normal(300.0, 5.0, (12, 40, 40)).astype(np.float32)  # one tissue: no five peaks
    arr[:, :5] = 0.0
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(tmp_path / "flat.nii.gz"))
    rc, _out, err = _run([str(tmp_path / "flat.nii.gz"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 1 and "--segmentation" in err and "--prompt" in err
