"""Stereo calibration on rendered checkerboard pairs from a known rig."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from perception.settings import StereoSettings
from perception.stereo import (
    Board,
    CalibrationError,
    calibrate_stereo,
    detect_corners,
    error_histogram_png,
    load_calibration,
    rectify_maps,
    save_calibration,
)
from perception.synthetic.board import synthetic_pairs
from perception.synthetic.rig import synthetic_rig

FOCAL_RTOL = 0.005  # 0.5 % of the focal length
PRINCIPAL_ATOL_PX = 5.0
DISTORTION_K1_ATOL = 0.02  # first radial distortion coefficient (dimensionless)
BASELINE_ATOL_MM = 0.5
ROTATION_ATOL_DEG = 0.1
RMS_MAX_PX = 0.3  # target on the synthetic set
N_PAIRS = 20  # the paper's count


@pytest.fixture(scope="module")
def rig_and_views():
    st = StereoSettings()
    board = Board(st.board_columns, st.board_rows, st.square_mm)
    rig = synthetic_rig(st)
    pairs = synthetic_pairs(rig, board, N_PAIRS, seed=7)
    left = [detect_corners(p[0], board) for p in pairs]
    right = [detect_corners(p[1], board) for p in pairs]
    return st, board, rig, pairs, left, right


@pytest.fixture(scope="module")
def calib(rig_and_views):
    st, board, rig, pairs, left, right = rig_and_views
    return calibrate_stereo(left, right, board, rig.left.size, st.min_pairs)


def test_corners_are_found_at_their_true_projections(rig_and_views):
    st, board, rig, pairs, left, _ = rig_and_views
    assert all(c is not None for c in left)
    for (_img, _r, rvec, tvec), corners in zip(pairs[:5], left[:5], strict=True):
        truth, _ = cv2.projectPoints(board.object_points(), rvec, tvec, rig.left.matrix, rig.left.distortion)
        err = np.linalg.norm(corners.reshape(-1, 2) - truth.reshape(-1, 2), axis=1)
        assert err.max() < 0.5  # px


def test_recovers_intrinsics_and_baseline(calib, rig_and_views):
    _st, _b, rig, *_ = rig_and_views
    assert calib.rms_px <= RMS_MAX_PX
    for got, truth in ((calib.left, rig.left), (calib.right, rig.right)):
        np.testing.assert_allclose(np.diag(got.matrix)[:2], np.diag(truth.matrix)[:2], rtol=FOCAL_RTOL)
        np.testing.assert_allclose(got.matrix[:2, 2], truth.matrix[:2, 2], atol=PRINCIPAL_ATOL_PX)
        assert got.distortion[0] == pytest.approx(truth.distortion[0], abs=DISTORTION_K1_ATOL)
    assert calib.baseline_mm == pytest.approx(np.linalg.norm(rig.translation_mm), abs=BASELINE_ATOL_MM)
    d_rot = cv2.Rodrigues(calib.rotation @ rig.rotation.T)[0]
    assert np.degrees(np.linalg.norm(d_rot)) < ROTATION_ATOL_DEG


def test_per_image_errors_and_figure9_png(calib, tmp_path):
    assert len(calib.left_errors_px) == N_PAIRS and len(calib.right_errors_px) == N_PAIRS
    assert np.all(calib.left_errors_px < 0.5) and np.all(calib.right_errors_px < 0.5)
    png = cv2.imread(str(error_histogram_png(calib, tmp_path / "fig9.png")))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 400


def test_rectification_puts_corresponding_corners_on_one_row(calib, rig_and_views):
    _st, board, _rig, pairs, *_ = rig_and_views
    (m1x, m1y), (m2x, m2y) = rectify_maps(calib)
    left = cv2.remap(pairs[0][0], m1x, m1y, cv2.INTER_LINEAR)
    right = cv2.remap(pairs[0][1], m2x, m2y, cv2.INTER_LINEAR)
    cl, cr = detect_corners(left, board), detect_corners(right, board)
    assert cl is not None and cr is not None
    dy = np.abs(cl.reshape(-1, 2)[:, 1] - cr.reshape(-1, 2)[:, 1])
    assert dy.max() < 0.5  # px


def test_save_load_round_trip_and_corrupt_files(calib, tmp_path):
    path = save_calibration(calib, tmp_path / "c.json")
    back = load_calibration(path)
    np.testing.assert_allclose(back.left.matrix, calib.left.matrix)
    np.testing.assert_allclose(back.translation_mm, calib.translation_mm)
    assert set(back.rectification) == {"R1", "R2", "P1", "P2", "Q"}
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not a JSON"):
        load_calibration(tmp_path / "junk.json")
    with pytest.raises(CalibrationError, match="no such"):
        load_calibration(tmp_path / "absent.json")
    d = json.loads(path.read_text())
    d["rotation"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    (tmp_path / "mirror.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="rotation"):
        load_calibration(tmp_path / "mirror.json")
    d = json.loads(path.read_text())
    d["left"]["matrix"][0][0] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(d).replace("NaN", "NaN"))
    with pytest.raises(CalibrationError, match="NaN"):
        load_calibration(tmp_path / "nan.json")
    d = json.loads(path.read_text())
    del d["right"]["distortion"]
    (tmp_path / "missing.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="distortion"):
        load_calibration(tmp_path / "missing.json")


def test_few_pairs_warn_down_to_the_floor_and_blank_images_are_refused(rig_and_views):
    st, board, rig, _p, left, right = rig_and_views
    few = calibrate_stereo(left[:5], right[:5], board, rig.left.size, 20)
    assert len(few.warnings) == 1 and "5 usable pairs, fewer than min_pairs = 20" in few.warnings[0]
    assert few.left_rms_px < 0.5 and few.right_rms_px < 0.5  # px: calibrated anyway, per camera reported
    assert calibrate_stereo(left, right, board, rig.left.size, 20).warnings == []
    with pytest.raises(CalibrationError, match="at least 3 are needed"):
        calibrate_stereo(left[:2], right[:2], board, rig.left.size, 20)
    with pytest.raises(CalibrationError, match="left views"):
        calibrate_stereo(left, right[:-1], board, rig.left.size, 20)
    assert detect_corners(np.full((480, 640), 128, np.uint8), board) is None


def test_calibrate_command_on_image_folders(rig_and_views, tmp_path):
    _st, _b, _rig, pairs, *_ = rig_and_views
    for side, k in (("left", 0), ("right", 1)):
        (tmp_path / side).mkdir()
        for i, p in enumerate(pairs):
            cv2.imwrite(str(tmp_path / side / f"{i:02d}.png"), p[k])
    out = tmp_path / "calib.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtctl.cli",
            "calibrate",
            "--left",
            str(tmp_path / "left"),
            "--right",
            str(tmp_path / "right"),
            "--out",
            str(out),
            "--histogram",
            str(tmp_path / "fig9.png"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "stereo RMS px" in r.stdout
    assert load_calibration(out).rms_px <= RMS_MAX_PX
    assert (tmp_path / "fig9.png").stat().st_size > 0
    (tmp_path / "right" / "00.png").unlink()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtctl.cli",
            "calibrate",
            "--left",
            str(tmp_path / "left"),
            "--right",
            str(tmp_path / "right"),
            "--out",
            str(tmp_path / "c2.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1 and "20 left images but 19 right" in r.stderr
