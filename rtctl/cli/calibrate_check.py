"""`rtctl calibrate --check CALIB`: the epipolar error of a live rig against a saved calibration.

Pairs come from the same sources as ``rtctl track`` (devices, video files,
image folders), paired by capture time.  In each pair the calibration board
(chessboard or ChArUco, [perception.stereo]) and the printed markers
([perception.tracking]) are detected; every corner seen in both images is a
correspondence whose symmetric epipolar distance (px, undistorted) is
reported.  With a sound calibration and simultaneous frames it stays at the
corner noise (tenths of a pixel); a camera that moved, zoomed or refocused
since calibration shows pixels.  Exit status 0 when the RMS is within
``check_max_epipolar_px``, 1 when not, 2 when nothing could be measured.
"""

from __future__ import annotations

import sys
import threading

import numpy as np


def pair_correspondences(
    calib, left, right, st, board_kind: str, marker_detector
) -> tuple[np.ndarray, np.ndarray]:
    """Corresponding distorted points (n, 2), (n, 2) of the board and the markers in one pair."""
    from perception.stereo import Board, detect_corners

    ls, rs = [], []
    if board_kind == "charuco":
        from perception.fiducials import charuco_board, detect_charuco

        cb = charuco_board(
            st.charuco_squares_x,
            st.charuco_squares_y,
            st.square_mm,
            st.charuco_marker_mm,
            st.charuco_dictionary,
        )
        li, lp = detect_charuco(left, cb)
        ri, rp = detect_charuco(right, cb)
        _c, a, b = np.intersect1d(li, ri, return_indices=True)
        ls.append(lp[a])
        rs.append(rp[b])
    else:
        board = Board(st.board_columns, st.board_rows, st.square_mm)
        a = detect_corners(left, board, st.subpixel_window_px)
        b = detect_corners(right, board, st.subpixel_window_px)
        if a is not None and b is not None:
            ls.append(a.reshape(-1, 2).astype(float))
            rs.append(b.reshape(-1, 2).astype(float))
    if marker_detector is not None:
        dl, dr = marker_detector.detect(left), marker_detector.detect(right)
        lb, rb = dl.by_id(), dr.by_id()
        for i in sorted(lb.keys() & rb.keys()):
            ls.append(lb[i])
            rs.append(rb[i])
    if not ls:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(ls), np.concatenate(rs)


def run_check(args, cfg, board_kind: str) -> int:
    from perception.cameras import CameraError, PlaybackClock, StereoPair, StereoStream, open_source
    from perception.fiducials import ArucoMarkerDetector, FiducialError, epipolar_errors_px
    from perception.stereo import CalibrationError, load_calibration
    from rtctl.bench.report import print_table, write_json

    if not (args.left and args.right):
        sys.stderr.write("rtctl calibrate --check: give --left SRC --right SRC (devices, files or folders)\n")
        return 2
    st, cams, tr = cfg.perception.stereo, cfg.perception.cameras, cfg.perception.tracking
    stop = threading.Event()
    stream = None
    try:
        calib = load_calibration(args.check)
        clock = PlaybackClock(realtime=False, stop=stop)
        left, right = (
            open_source(args.left, "left", cams, clock),
            open_source(args.right, "right", cams, clock),
        )
        detector = ArucoMarkerDetector(tr.aruco_dictionary, tr.corner_refinement_window_px)
        stream = StereoStream(left, right, cams.pair_tolerance_ms / 1000.0, cams.stale_after_s, stop=stop)
        errors, per_pair, examined, stale = [], [], 0, []
        for ev in stream.events():
            if not isinstance(ev, StereoPair):
                stale.append(ev.message)
                sys.stdout.write(f"check: {ev.message}\n")
                if len(stale) >= 3:
                    break
                continue
            size = (ev.left.image.shape[1], ev.left.image.shape[0])
            if size != tuple(calib.left.size):
                raise CalibrationError(
                    f"camera images are {size} px but the calibration is for {calib.left.size}"
                )
            examined += 1
            lp, rp = pair_correspondences(calib, ev.left.image, ev.right.image, st, board_kind, detector)
            if len(lp):
                e = epipolar_errors_px(calib, lp, rp)
                errors.append(e)
                per_pair.append((ev.left.index, len(e), float(np.sqrt(np.mean(e**2)))))
            if examined >= args.frames:
                break
    except (CalibrationError, CameraError, FiducialError, ValueError, OSError) as exc:
        sys.stderr.write(f"rtctl calibrate --check: {exc}\n")
        return 2
    finally:
        stop.set()
        if stream is not None:
            stream.close()
    if not errors:
        sys.stderr.write(
            f"rtctl calibrate --check: {examined} pairs examined, no board ({board_kind}) or marker seen "
            "by both "
            "cameras: nothing to measure\n"
        )
        return 2
    e = np.concatenate(errors)
    rms = float(np.sqrt(np.mean(e**2)))
    ok = rms <= st.check_max_epipolar_px
    rows = [
        ["pairs examined", examined],
        ["pairs with correspondences", len(per_pair)],
        ["dropped out of sync", stream.stats.dropped_pairs],
        ["points", len(e)],
        ["epipolar RMS px", rms],
        ["epipolar median px", float(np.median(e))],
        ["epipolar p95 px", float(np.percentile(e, 95))],
        ["epipolar max px", float(e.max())],
        ["worst pair (index, points, RMS px)", str(max(per_pair, key=lambda r: r[2]))],
        ["verdict", f"{'PASS' if ok else 'FAIL'} (limit {st.check_max_epipolar_px} px RMS)"],
    ]
    print_table(f"rtctl calibrate --check {args.check}", ["quantity", "value"], rows)
    if getattr(args, "json", None):
        write_json(
            args.json,
            {
                "calibration": args.check,
                "pairs_examined": examined,
                "points": int(len(e)),
                "epipolar_rms_px": rms,
                "epipolar_p95_px": float(np.percentile(e, 95)),
                "epipolar_max_px": float(e.max()),
                "pass": ok,
                "per_pair": [{"index": i, "points": n, "rms_px": r} for i, n, r in per_pair],
            },
        )
    return 0 if ok else 1
