"""ChArUco stereo calibration: partial views count; `rtctl calibrate --board charuco` on image folders."""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest

from perception.fiducials import charuco_board
from perception.settings import StereoSettings
from perception.synthetic.markers import PrintedMarkerRenderer
from perception.synthetic.rig import synthetic_rig
from rtctl.cli.calibrate import board_views

ST = StereoSettings(
    board="charuco",
    charuco_squares_x=7,
    charuco_squares_y=5,
    square_mm=40.0,
    charuco_marker_mm=30.0,
    min_pairs=12,
)
FX_RTOL = 0.01
BASELINE_ATOL_MM = 1.0


def _board_plane(st):
    board = charuco_board(
        st.charuco_squares_x, st.charuco_squares_y, st.square_mm, st.charuco_marker_mm, st.charuco_dictionary
    )
    ppm = 4.0  # texture px per mm
    w, h = int(st.charuco_squares_x * st.square_mm * ppm), int(st.charuco_squares_y * st.square_mm * ppm)
    margin = 40
    tex = board.generateImage((w, h), marginSize=0)
    tex = cv2.copyMakeBorder(tex, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    levels = (30.0 + tex.astype(np.float32) * (200.0 / 255.0)).astype(np.float32)
    return levels, np.array([[ppm, 0, margin - 0.5], [0, ppm, margin - 0.5], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def pairs():
    rig = synthetic_rig(ST)
    levels, tex_from_plane = _board_plane(ST)
    rl, rr = (
        PrintedMarkerRenderer(rig.left, "DICT_4X4_50", 20.0),
        PrintedMarkerRenderer(rig.right, "DICT_4X4_50", 20.0),
    )
    rng = np.random.default_rng(3)
    centre = np.array([ST.charuco_squares_x, ST.charuco_squares_y, 0.0]) * ST.square_mm / 2
    out = []
    for k in range(14):
        rot = cv2.Rodrigues(np.radians(rng.uniform(-30, 30, 3) * [1, 1, 0.4]))[0]
        # every third view pushed half out of the left image: a partial view
        shift_x = -260.0 if k % 3 == 0 else rng.uniform(-60, 60)
        pos = np.array([shift_x - rig.translation_mm[0] / 2, rng.uniform(-50, 50), rng.uniform(650, 950)])
        t = pos - rot @ centre
        left = rl.render_planes([(levels, tex_from_plane, rot, t)], 150.0, 1.0, rng)
        rr_rot, rr_t = rig.rotation @ rot, rig.rotation @ t + rig.translation_mm
        right = rr.render_planes([(levels, tex_from_plane, rr_rot, rr_t)], 150.0, 1.0, rng)
        out.append((f"view{k:02d}", left, right))
    return rig, out


def test_charuco_views_calibrate_the_rig_with_partial_views(pairs):
    from perception.stereo import Board, calibrate_stereo

    rig, views = pairs
    lc, rc, obj, used, skipped = board_views(views, ST, "charuco")
    n_corners = (ST.charuco_squares_x - 1) * (ST.charuco_squares_y - 1)
    assert len(used) >= 12 and any(len(o) < n_corners for o in obj)  # partial views are used
    calib = calibrate_stereo(lc, rc, Board(), rig.left.size, ST.min_pairs, ST.max_rms_px, object_points=obj)
    assert calib.rms_px < 0.3  # px
    assert calib.left.matrix[0, 0] == pytest.approx(rig.left.matrix[0, 0], rel=FX_RTOL)
    assert calib.right.matrix[0, 0] == pytest.approx(rig.right.matrix[0, 0], rel=FX_RTOL)
    assert calib.baseline_mm == pytest.approx(np.linalg.norm(rig.translation_mm), abs=BASELINE_ATOL_MM)


def test_calibrate_command_with_a_charuco_board(pairs, tmp_path, capsys):
    from rtctl.cli.calibrate import run
    from rtctl.config_file import write_toml

    _rig, views = pairs
    for side, k in (("left", 1), ("right", 2)):
        (tmp_path / side).mkdir()
        for v in views:
            cv2.imwrite(str(tmp_path / side / f"{v[0]}.png"), v[k])
    cfg = write_toml(
        tmp_path / "charuco.toml",
        {
            "perception.stereo": {
                k: getattr(ST, k)
                for k in ("board", "charuco_squares_x", "charuco_squares_y", "square_mm", "charuco_marker_mm")
            }
        },
    )
    args = argparse.Namespace(
        left=str(tmp_path / "left"),
        right=str(tmp_path / "right"),
        synthetic=None,
        write_pairs=None,
        out=str(tmp_path / "calib.json"),
        histogram=None,
        board=None,
        check=None,
        frames=30,
        json=None,
        config=str(cfg),
    )
    assert run(args) == 0
    out = capsys.readouterr().out
    assert "charuco" in out and "warning: " in out  # 14 views < the default min_pairs of 20
    assert (tmp_path / "calib.json").is_file() and (tmp_path / "calib.errors.png").is_file()


def test_check_command_with_charuco_views(pairs, tmp_path):
    from perception.stereo import StereoCalibration, save_calibration
    from rtctl.cli.calibrate import run
    from rtctl.config_file import write_toml

    rig, views = pairs
    for side, k in (("left", 1), ("right", 2)):
        (tmp_path / side).mkdir()
        for v in views[:5]:
            cv2.imwrite(str(tmp_path / side / f"{v[0]}.png"), v[k])
    truth = save_calibration(
        StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan")),
        tmp_path / "t.json",
    )
    keys = ("board", "charuco_squares_x", "charuco_squares_y", "square_mm", "charuco_marker_mm")
    cfg = write_toml(tmp_path / "charuco.toml", {"perception.stereo": {k: getattr(ST, k) for k in keys}})
    args = argparse.Namespace(
        check=str(truth),
        left=str(tmp_path / "left"),
        right=str(tmp_path / "right"),
        frames=30,
        config=str(cfg),
        board=None,
        json=str(tmp_path / "check.json"),
    )
    assert run(args) == 0
    import json

    got = json.loads((tmp_path / "check.json").read_text())
    assert got["pairs_examined"] == 5 and got["epipolar_rms_px"] < 0.2  # px, the true rig
