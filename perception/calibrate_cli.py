"""`rtctl calibrate`: stereo calibration from checkerboard image pairs.

Left and right images are paired by sorted file name.  Writes the calibration
(JSON, loadable by tracking) and the per-pair error bar chart (the paper's
Figure 9) as PNG.

  rtctl calibrate --left cams/left --right cams/right --out calib.json --histogram fig9.png
  rtctl calibrate --synthetic 20 --write-pairs pairs/ --out calib.json  # rig of [perception.stereo]
"""

from __future__ import annotations

import argparse
import sys

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--left", metavar="DIR", help="directory of left-camera checkerboard images")
    parser.add_argument(
        "--right", metavar="DIR", help="directory of right-camera images (same count and order)"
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
    parser.add_argument("--config", metavar="FILE", help="TOML override of config/default.toml")


def _images(folder: str):
    from pathlib import Path

    import cv2

    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    out = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{p}: not a readable image")
        out.append((p.name, img))
    return out


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import cv2
    import numpy as np

    from perception.stereo import (
        Board,
        CalibrationError,
        calibrate_stereo,
        detect_corners,
        error_histogram_png,
        save_calibration,
        synthetic_pairs,
        synthetic_rig,
    )
    from rtctl.config import ConfigError, load_config
    from rtctl.report import print_table

    try:
        st = load_config(args.config).perception.stereo
    except ConfigError as exc:
        sys.stderr.write(f"{exc}\n")
        return 2
    board = Board(st.board_columns, st.board_rows, st.square_mm)
    truth = None
    try:
        if args.synthetic:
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
        lc, rc, used = [], [], []
        for name, lft, rgt in pairs:
            if (lft.shape[1], lft.shape[0]) != size or (rgt.shape[1], rgt.shape[0]) != size:
                raise CalibrationError(f"{name}: image size differs from the first pair's {size}")
            a, b = (
                detect_corners(lft, board, st.subpixel_window_px),
                detect_corners(rgt, board, st.subpixel_window_px),
            )
            if a is None or b is None:
                side = "left" if a is None else "right"
                sys.stdout.write(f"  {name}: board not found in the {side} image, pair skipped\n")
                continue
            lc.append(a)
            rc.append(b)
            used.append(name)
        calib = calibrate_stereo(lc, rc, board, size, st.min_pairs, st.max_rms_px)
    except (CalibrationError, ValueError, OSError) as exc:
        sys.stderr.write(f"rtctl calibrate: {exc}\n")
        return 1

    out = save_calibration(calib, args.out)
    hist = error_histogram_png(calib, args.histogram or Path(args.out).with_suffix(".errors.png"))
    rows = [
        ["pairs used", f"{len(used)} of {len(pairs)}", ""],
        ["stereo RMS px", calib.rms_px, ""],
        ["left mean error px", float(np.mean(calib.left_errors_px)), ""],
        ["right mean error px", float(np.mean(calib.right_errors_px)), ""],
        ["baseline mm", calib.baseline_mm, float(np.linalg.norm(truth.translation_mm)) if truth else "-"],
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
