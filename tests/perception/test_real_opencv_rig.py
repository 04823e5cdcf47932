"""The real OpenCV stereo sample rig (13 pairs, 9 x 6 chessboard): calibration, check, a recorded sequence.

Runs only where /work/shared/data exists.  Truth is what OpenCV reports:
its own calibration figures (README of the data folder) and, per pair, the
board pose solvePnP finds from the left image.  Held out: the sequence and
the check use pairs 11-14, the calibration under test pairs 01-09.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.settings import CameraSettings, PerceptionSettings
from perception.stereo import Board, calibrate_stereo, save_calibration
from rtctl.cli.calibrate import board_views

DATA = Path("/work/shared/data/realimaging/opencv_stereo_checkerboard")
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="real OpenCV stereo pairs not available")

# OpenCV's figures for these pairs (data README, OpenCV 5.1): mono RMS 0.41 / 0.46 px, stereo with
# intrinsics fixed 0.45 px, baseline 3.34 squares
OPENCV_LEFT_RMS_PX, OPENCV_RIGHT_RMS_PX, OPENCV_STEREO_RMS_PX, OPENCV_BASELINE_SQ = 0.41, 0.46, 0.45, 3.34
RMS_TOL_PX = 0.02
BASELINE_TOL_SQ = 0.034  # 1 %


def _pairs(names):
    out = []
    for n in names:
        lft = cv2.imread(str(DATA / f"left{n}.jpg"), cv2.IMREAD_GRAYSCALE)
        rgt = cv2.imread(str(DATA / f"right{n}.jpg"), cv2.IMREAD_GRAYSCALE)
        out.append((n, lft, rgt))
    return out


ALL = ["01", "02", "03", "04", "05", "06", "07", "08", "09", "11", "12", "13", "14"]
TRAIN, HELD_OUT = ALL[:9], ALL[9:]


def _calibrate(names, window_px=None):
    st = PerceptionSettings().stereo.model_copy(update={"square_mm": 1.0})  # unit: squares
    if window_px is not None:
        st = st.model_copy(update={"subpixel_window_px": window_px})
    lc, rc, obj, used, skipped = board_views(_pairs(names), st, "chessboard")
    assert not skipped and len(used) == len(names)
    board = Board(st.board_columns, st.board_rows, st.square_mm)
    return calibrate_stereo(lc, rc, board, (640, 480), st.min_pairs, st.max_rms_px, object_points=obj)


def test_calibration_of_the_13_real_pairs_is_within_opencvs_figures():
    calib = _calibrate(ALL)
    assert calib.warnings and "13 usable pairs, fewer than min_pairs = 20" in calib.warnings[0]
    # the project's 5 px corner window: lower RMS than OpenCV's sample (11 px), same rig
    assert calib.left_rms_px <= OPENCV_LEFT_RMS_PX + RMS_TOL_PX
    assert calib.right_rms_px <= OPENCV_RIGHT_RMS_PX + RMS_TOL_PX
    assert calib.rms_px <= OPENCV_STEREO_RMS_PX + RMS_TOL_PX
    assert calib.baseline_mm == pytest.approx(OPENCV_BASELINE_SQ, abs=BASELINE_TOL_SQ)
    # with OpenCV's sample window the figures themselves come back: the same method
    same = _calibrate(ALL, window_px=11)
    assert same.left_rms_px == pytest.approx(OPENCV_LEFT_RMS_PX, abs=RMS_TOL_PX)
    assert same.right_rms_px == pytest.approx(OPENCV_RIGHT_RMS_PX, abs=RMS_TOL_PX)
    assert same.rms_px == pytest.approx(OPENCV_STEREO_RMS_PX, abs=RMS_TOL_PX)
    assert same.baseline_mm == pytest.approx(OPENCV_BASELINE_SQ, abs=BASELINE_TOL_SQ)


def _recording(tmp_path, names, fps=15.0):
    """The real pairs as a recording (what `rtctl track --record` writes), 1/fps apart."""
    for cam in ("left", "right"):
        d = tmp_path / "rec" / cam
        d.mkdir(parents=True)
        lines = ["file,capture_time_s,index"]
        for k, n in enumerate(names):
            os.symlink(DATA / f"{cam}{n}.jpg", d / f"{k:06d}.jpg")
            lines.append(f"{k:06d}.jpg,{100.0 + k / fps:.6f},{k}")
        (d / "timestamps.csv").write_text("\n".join(lines) + "\n")
    return tmp_path / "rec"


def test_check_command_on_held_out_real_pairs(tmp_path, capsys):
    from rtctl.cli.calibrate import run
    from rtctl.config import load_config  # noqa: F401  (the command loads the default config)

    calib = _calibrate(TRAIN)
    path = save_calibration(calib, tmp_path / "calib.json")
    rec = _recording(tmp_path, HELD_OUT)
    override = tmp_path / "squares.toml"
    override.write_text("[perception.stereo]\nsquare_mm = 1.0\n")
    args = argparse.Namespace(
        check=str(path),
        left=str(rec / "left"),
        right=str(rec / "right"),
        frames=30,
        config=str(override),
        board=None,
        json=str(tmp_path / "check.json"),
    )
    assert run(args) == 0
    import json

    got = json.loads((tmp_path / "check.json").read_text())
    assert got["pairs_examined"] == len(HELD_OUT) and got["points"] == 54 * len(HELD_OUT)
    assert got["epipolar_rms_px"] < 0.5  # px, held-out pairs
    # a rig knocked after calibration (right camera tilted 0.3 deg about x: ~2.8 px vertical) fails the check
    knocked = _calibrate(TRAIN)
    knocked.rotation = cv2.Rodrigues(np.array([np.radians(0.3), 0.0, 0.0]))[0] @ knocked.rotation
    args.check = str(save_calibration(knocked, tmp_path / "knocked.json"))
    assert run(args) == 1


def test_real_sequence_replayed_triangulated_and_registered_against_opencv_board_poses(tmp_path):
    """Frames -> identified chessboard corners -> triangulation -> registration, on held-out real pairs.

    The truth per pair is the board pose OpenCV's solvePnP gives from the left image alone.
    """
    from perception.cameras import StereoStream, open_recording
    from perception.fiducials import epipolar_errors_px, triangulate_px
    from perception.registration import register
    from perception.stereo import detect_corners

    calib = _calibrate(TRAIN)
    board = Board(9, 6, 1.0)
    left, right = open_recording(_recording(tmp_path, HELD_OUT), CameraSettings(), realtime=False)
    stream = StereoStream(left, right, 0.005, 1.0)
    tri_err, fre, epi, spacing = [], [], [], []
    for pair in stream.events():
        lp = detect_corners(pair.left.image, board, 5)
        rp = detect_corners(pair.right.image, board, 5)
        assert lp is not None and rp is not None
        lp, rp = lp.reshape(-1, 2).astype(float), rp.reshape(-1, 2).astype(float)
        pts = triangulate_px(calib, lp, rp)  # identity: corner k is board corner k
        epi.append(epipolar_errors_px(calib, lp, rp))
        ok, rvec, tvec = cv2.solvePnP(board.object_points(), lp, calib.left.matrix, calib.left.distortion)
        assert ok
        opencv = board.object_points() @ cv2.Rodrigues(rvec)[0].T + tvec.ravel()
        tri_err.append(np.linalg.norm(pts - opencv, axis=1))
        reg = register(board.object_points().astype(float), pts, method="kabsch")
        fre.append(reg.fre_mm)  # in squares here
        grid = pts.reshape(6, 9, 3)
        spacing.append(np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel())
    assert stream.stats.pairs == len(HELD_OUT) and stream.stats.dropped_pairs == 0
    e = np.concatenate(tri_err)
    # depth from one camera (solvePnP) against two (triangulation): 0.019 squares RMS at 11-14 squares
    assert float(np.sqrt(np.mean(e**2))) < 0.05  # squares
    assert max(fre) < 0.03  # squares (0.014 measured): the triangulated corners form the flat, square board
    assert float(np.mean(np.concatenate(spacing))) == pytest.approx(1.0, abs=0.01)  # squares
    assert float(np.sqrt(np.mean(np.concatenate(epi) ** 2))) < 0.5  # px
