"""`rtctl calibrate`: stereo calibration from checkerboard or ChArUco pairs, and the check of a live rig.

Left and right images are paired by sorted file name.  Writes the calibration
(JSON, loadable by tracking) and the per-pair error bar chart (the paper's
Figure 9) as PNG.  Fewer than [perception.stereo] min_pairs usable pairs is a
warning with the count; fewer than 3 a refusal.  ``--board charuco`` uses a
ChArUco board ([perception.stereo] charuco_*): partial views count, with the
corners both cameras saw.

``--check CALIB`` reads pairs from a rig (devices, video files or folders, as
``rtctl track``) and reports the epipolar error of the board corners and of
the printed markers ([perception.tracking]) against the saved calibration:
a rig that was knocked or refocused shows it here before tracking goes wrong.

  rtctl calibrate --left cams/left --right cams/right --out calib.json --histogram fig9.png
  rtctl calibrate --board charuco --left cams/left --right cams/right --out calib.json
  rtctl calibrate --synthetic 20 --write-pairs pairs/ --out calib.json  # rig of [perception.stereo]
  rtctl calibrate --check calib.json --left 0 --right 1 --frames 30
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--left", metavar="DIR", help="left-camera images (with --check: any camera source)")
    parser.add_argument(
        "--right", metavar="DIR", help="right-camera images, same count and order (with --check: a source)"
    )
    parser.add_argument(
        "--synthetic", type=int, metavar="N", help="render N pairs from the simulated rig instead"
    )
    parser.add_argument(
        "--write-pairs", metavar="DIR", help="with --synthetic: save the rendered pairs as PNG"
    )
    parser.add_argument("--out", metavar="FILE", default="calibration.json", help="calibration JSON to write")
    parser.add_argument(
        "--histogram", metavar="PNG", help="per-pair reprojection error chart (default: next to --out)"
    )
    parser.add_argument(
        "--board", choices=("chessboard", "charuco"), help="override [perception.stereo] board"
    )
    parser.add_argument("--check", metavar="CALIB", help="report a live rig's epipolar error against CALIB")
    parser.add_argument("--frames", type=int, default=30, help="with --check: pairs to examine (default 30)")
    parser.add_argument("--json", metavar="FILE", help="with --check: write the measured figures as JSON")
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")


def _images(folder: str):
    from pathlib import Path

    import cv2

    p = Path(folder)
    if not p.is_dir():
        raise ValueError(f"{folder}: not a folder of images")
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{f}: not a readable image")
        out.append((f.name, img))
    return out


def board_views(pairs, st, board_kind: str):
    """Detections of the calibration board in each (name, left, right) pair.

    Returns
    -------
    left corners, right corners, object points (per used pair), used names, skipped [(name, why)]
    """
    from perception.stereo import Board, detect_corners

    lc, rc, obj, used, skipped = [], [], [], [], []
    if board_kind == "charuco":
        from perception.fiducials import charuco_board, detect_charuco

        cb = charuco_board(
            st.charuco_squares_x,
            st.charuco_squares_y,
            st.square_mm,
            st.charuco_marker_mm,
            st.charuco_dictionary,
        )
        corners3d = cb.getChessboardCorners()
        for name, lft, rgt in pairs:
            li, lp = detect_charuco(lft, cb)
            ri, rp = detect_charuco(rgt, cb)
            common, a, b = np.intersect1d(li, ri, return_indices=True)
            if len(common) < st.charuco_min_corners:
                why = f"{len(common)} ChArUco corners seen by both cameras ({st.charuco_min_corners} needed)"
                skipped.append((name, why))
                continue
            lc.append(lp[a].reshape(-1, 1, 2).astype(np.float32))
            rc.append(rp[b].reshape(-1, 1, 2).astype(np.float32))
            obj.append(corners3d[common].astype(np.float32))
            used.append(name)
        return lc, rc, obj, used, skipped
    board = Board(st.board_columns, st.board_rows, st.square_mm)
    for name, lft, rgt in pairs:
        a = detect_corners(lft, board, st.subpixel_window_px)
        b = detect_corners(rgt, board, st.subpixel_window_px)
        if a is None or b is None:
            skipped.append((name, f"board not found in the {'left' if a is None else 'right'} image"))
            continue
        lc.append(a)
        rc.append(b)
        obj.append(board.object_points())
        used.append(name)
    return lc, rc, obj, used, skipped


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import cv2

    from perception.fiducials import FiducialError
    from perception.stereo import (
        Board,
        CalibrationError,
        calibrate_stereo,
        error_histogram_png,
        save_calibration,
    )
    from perception.synthetic.board import synthetic_pairs
    from perception.synthetic.rig import synthetic_rig
    from rtctl.bench.report import print_table
    from rtctl.config import ConfigError, load_config

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        sys.stderr.write(f"{exc}\n")
        return 2
    st = cfg.perception.stereo
    board_kind = args.board or st.board
    if args.check:
        from rtctl.cli.calibrate_check import run_check

        return run_check(args, cfg, board_kind)
    board = Board(st.board_columns, st.board_rows, st.square_mm)
    truth = None
    try:
        if args.synthetic:
            if board_kind != "chessboard":
                raise CalibrationError("--synthetic renders the chessboard only")
            truth = synthetic_rig(st)
            rendered = synthetic_pairs(truth, board, args.synthetic, seed=0)
            pairs = [(f"pair{k:02d}", lft, rgt) for k, (lft, rgt, _r, _t) in enumerate(rendered)]
            if args.write_pairs:
                d = Path(args.write_pairs)
                (d / "left").mkdir(parents=True, exist_ok=True)
                (d / "right").mkdir(parents=True, exist_ok=True)
                for name, lft, rgt in pairs:
                    cv2.imwrite(str(d / "left" / f"{name}.png"), lft)
                    cv2.imwrite(str(d / "right" / f"{name}.png"), rgt)
        elif args.left and args.right:
            left, right = _images(args.left), _images(args.right)
            if len(left) != len(right):
                raise CalibrationError(f"{len(left)} left images but {len(right)} right images")
            pairs = [(a[0], a[1], b[1]) for a, b in zip(left, right, strict=True)]
        else:
            sys.stderr.write("rtctl calibrate: give --left DIR --right DIR, or --synthetic N\n")
            return 2
        if not pairs:
            raise CalibrationError("no images found")
        size = (pairs[0][1].shape[1], pairs[0][1].shape[0])
        for name, lft, rgt in pairs:
            if (lft.shape[1], lft.shape[0]) != size or (rgt.shape[1], rgt.shape[0]) != size:
                raise CalibrationError(f"{name}: image size differs from the first pair's {size}")
        lc, rc, obj, used, skipped = board_views(pairs, st, board_kind)
        for name, why in skipped:
            sys.stdout.write(f"  {name}: {why}, pair skipped\n")
        calib = calibrate_stereo(lc, rc, board, size, st.min_pairs, st.max_rms_px, object_points=obj)
    except (CalibrationError, FiducialError, ValueError, OSError) as exc:
        sys.stderr.write(f"rtctl calibrate: {exc}\n")
        return 1

    for w in calib.warnings:
        sys.stdout.write(f"warning: {w}\n")
    out = save_calibration(calib, args.out)
    hist = error_histogram_png(calib, args.histogram or Path(args.out).with_suffix(".errors.png"))
    rows = [
        ["board", board_kind, ""],
        ["pairs used", f"{len(used)} of {len(pairs)}", ""],
        ["stereo RMS px", calib.rms_px, ""],
        ["left RMS px (mono)", calib.left_rms_px, ""],
        ["right RMS px (mono)", calib.right_rms_px, ""],
        ["left mean error px", float(np.mean(calib.left_errors_px)), ""],
        ["right mean error px", float(np.mean(calib.right_errors_px)), ""],
        ["baseline mm", calib.baseline_mm, float(np.linalg.norm(truth.translation_mm)) if truth else "-"],
        ["baseline squares", calib.baseline_mm / st.square_mm, ""],
        [
            "left fx, fy px",
            f"{calib.left.matrix[0, 0]:.2f}, {calib.left.matrix[1, 1]:.2f}",
            f"{truth.left.matrix[0, 0]:.2f}, {truth.left.matrix[1, 1]:.2f}" if truth else "-",
        ],
        [
            "left cx, cy px",
            f"{calib.left.matrix[0, 2]:.2f}, {calib.left.matrix[1, 2]:.2f}",
            f"{truth.left.matrix[0, 2]:.2f}, {truth.left.matrix[1, 2]:.2f}" if truth else "-",
        ],
        [
            "right fx, fy px",
            f"{calib.right.matrix[0, 0]:.2f}, {calib.right.matrix[1, 1]:.2f}",
            f"{truth.right.matrix[0, 0]:.2f}, {truth.right.matrix[1, 1]:.2f}" if truth else "-",
        ],
    ]
    print_table(f"rtctl calibrate -> {out} (error chart {hist})", ["quantity", "calibrated", "truth"], rows)
    return 0
