"""`rtctl bench tracking`: live registration from recorded stereo frames, measured end to end.

Per frame rate (default 30 and 60 fps) a sequence of printed ArUco markers on
a breathing, swaying phantom is rendered through the simulator's rig
([perception.stereo], markers ~0.5 m away) and written as a recording, with
two out-of-sync pairs (right image 20 ms late) and 0.6 s of a lost right
camera.  It is played back in real time through the same path as a rig:
StereoStream (pairing, drops, staleness) -> MarkerTracker (detection,
triangulation, registration) -> seed/registration/live on a Zenoh peer ->
a second peer running the service's breathing filter and ramp at 500 Hz
(:class:`perception.loop_probe.LoopProbe`).

Per pair: detection time, triangulation error against truth, registration
FRE and translation error, identity errors; end to end: capture timestamp ->
first loop cycle using the sample; dropped, skipped and stale counts; the
breathing residual of the loop's correction as a fraction of the uncorrected
motion.  Baseline in the same process: full-image detection on the same
frames (what the ROI search saves).  With the real OpenCV data
(``--real``, default /work/shared/data/realimaging when present): the
calibration of the 13 real pairs against OpenCV's figures, the held-out
epipolar check, and the real grid board's marker identities.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

DEFAULT_REAL = Path("/work/shared/data/realimaging")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fps", type=float, nargs="+", default=[30.0, 60.0], help="frame rates to run")
    parser.add_argument("--seconds", type=float, default=6.0, help="length of each recorded sequence (s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--real", metavar="DIR", help="realimaging data folder (default: /work/shared/... if present)"
    )
    parser.add_argument("--no-real", action="store_true", help="skip the real OpenCV data section")
    parser.add_argument(
        "--image-scale",
        type=float,
        default=1.0,
        help="scale the simulated rig's image size and focal length (0.5: 640 x 480, f 750 px)",
    )
    parser.add_argument("--keep", metavar="DIR", help="keep the rendered recordings in DIR")
    parser.add_argument("--config", metavar="FILE", help="TOML override of config/default.toml")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _pct(x, p) -> float:
    x = np.asarray(x, float)
    return float(np.percentile(x, p)) if x.size else math.nan


def _run_rate(cfg, calib, fps: float, args, folder: Path) -> dict:
    import zenoh

    from perception.cameras import StaleCamera, StereoStream, open_recording
    from perception.fiducials import ArucoMarkerDetector
    from perception.loop_probe import LoopProbe
    from perception.phantom_sequence import SequenceSpec, write_sequence
    from perception.tracking import MarkerTracker, SimulatedMarkers, rigid, run_stereo
    from rtctl.bus import Keys, zenoh_config

    tr = cfg.perception.tracking
    n = int(round(args.seconds * fps))
    gap0 = int(0.7 * n)
    spec = SequenceSpec(
        fps=fps,
        seconds=args.seconds,
        seed=args.seed,
        out_of_sync=[int(0.25 * n), int(0.55 * n)],
        gap=(gap0, gap0 + int(round(0.6 * fps))),
        image_suffix=".jpg",
        skew_ms=min(20.0, 700.0 / fps),  # beyond the pair tolerance, within one frame period
    )
    t0 = time.perf_counter()
    truth = write_sequence(folder, calib, tr, spec)
    render_s = time.perf_counter() - t0
    bad = set(spec.out_of_sync) | set(range(*spec.gap))
    rest = np.asarray(truth["plan_to_base_rest"])
    tracker = MarkerTracker(
        calib,
        tr.markers_plan_mm,
        rigid(tr.camera_to_base_rotvec_rad, tr.camera_to_base_translation_mm),
        tr,
        cfg.perception.registration,
    )
    phantom = SimulatedMarkers(calib, tr, seed=spec.seed, sway_deg=spec.sway_deg)
    per_pair = {
        "detect_ms": [],
        "process_ms": [],
        "marker_err_mm": [],
        "fre_mm": [],
        "reg_err_mm": [],
        "misidentified": 0,
        "faulty_registered": 0,
        "indices": [],
    }

    def on_sample(sample, pair):
        k = pair.left.index
        tp = truth["pairs"][k]
        true_cam = np.asarray(tp["markers_camera_mm"])
        d = np.linalg.norm(sample.points_camera_mm[:, None] - true_cam[None], axis=2)
        per_pair["misidentified"] += int((np.argmin(d, axis=1) != sample.plan_index).sum())
        per_pair["faulty_registered"] += int(k in bad)
        per_pair["detect_ms"].append(sample.detect_s * 1000)
        per_pair["process_ms"].append(sample.process_s * 1000)
        per_pair["marker_err_mm"].extend(
            np.linalg.norm(sample.points_camera_mm - true_cam[sample.plan_index], axis=1)
        )
        per_pair["fre_mm"].append(sample.registration.fre_mm)
        per_pair["reg_err_mm"].append(
            float(np.linalg.norm(sample.registration.translation_mm - np.asarray(tp["plan_to_base"])[:3, 3]))
        )
        per_pair["indices"].append(k)

    stop = threading.Event()
    left, right = open_recording(folder, cfg.perception.cameras, realtime=True, stop=stop)
    clock = left.clock
    cams = cfg.perception.cameras
    stream = StereoStream(left, right, cams.pair_tolerance_ms / 1000.0, cams.stale_after_s, stop=stop)
    events = []
    ep = f"tcp/127.0.0.1:{_free_port()}"
    key = Keys(cfg.bus.key_prefix).registration_live
    with (
        zenoh.open(zenoh_config(cfg.bus, listen=[ep])) as loop_s,
        zenoh.open(zenoh_config(cfg.bus, connect=[ep])) as track_s,
    ):
        probe = LoopProbe(loop_s, key, (rest[:3, :3], rest[:3, 3]), cfg.perception.breathing)
        try:
            stats = run_stereo(
                track_s, key, tracker, stream.events(), stop, on_sample=on_sample, on_event=events.append
            )
            arrived = probe.wait_samples(stats.published, 10.0)
        finally:
            stop.set()
            stream.close()
            probe.close()

    def true_disp(wall_s):
        return phantom.true_plan_to_base(clock.recorded_time(wall_s) - spec.start_time_s)[:3, 3] - rest[:3, 3]

    unc, cor = probe.residuals(true_disp, cfg.perception.breathing.latency_s)
    lat = probe.latencies_s() * 1000
    # baseline, same process, same frames, interleaved pair by pair: whole-image detection against the
    # tracker's search around the previous frame's markers (offline, so both see the same load)
    import cv2

    det = ArucoMarkerDetector(tr.aruco_dictionary, tr.corner_refinement_window_px)
    offline = MarkerTracker(
        calib, tr.markers_plan_mm, tracker.camera_to_base, tr, cfg.perception.registration
    )
    full_ms, roi_ms = [], []
    for k in sorted(set(range(min(n, 60))) - bad):
        a = cv2.imread(str(folder / "left" / f"{k:06d}.jpg"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(folder / "right" / f"{k:06d}.jpg"), cv2.IMREAD_GRAYSCALE)
        roi_ms.append(offline.process(a, b, 0.0).detect_s * 1000)
        t = time.perf_counter()
        det.detect(a)
        det.detect(b)
        full_ms.append((time.perf_counter() - t) * 1000)
    st = stream.stats
    return {
        "fps": fps,
        "pairs_recorded": n,
        "render_s": render_s,
        "pairs_paired": st.pairs,
        "dropped_pairs": st.dropped_pairs,
        "faults_injected": {
            "out_of_sync": len(spec.out_of_sync),
            "lost_right_frames": spec.gap[1] - spec.gap[0],
        },
        "skipped_behind": st.skipped_pairs,
        "reader_skipped_late": left.skipped_late + right.skipped_late,
        "stale_events": dict(st.stale_events),
        "stale_named": [e.message for e in events if isinstance(e, StaleCamera)],
        "published": stats.published,
        "no_registration": stats.rejected,
        "all_reached_loop": arrived,
        "faulty_pairs_registered": per_pair["faulty_registered"],
        "misidentified_markers": per_pair["misidentified"],
        "markers_located": len(per_pair["marker_err_mm"]),
        "detect_ms_p50": _pct(per_pair["detect_ms"], 50),
        "detect_ms_p99": _pct(per_pair["detect_ms"], 99),
        "detect_full_image_ms_p50": _pct(full_ms, 50),
        "detect_roi_offline_ms_p50": _pct(roi_ms, 50),
        "detect_roi_vs_full": _pct(roi_ms, 50) / _pct(full_ms, 50) if full_ms else math.nan,
        "process_ms_p50": _pct(per_pair["process_ms"], 50),
        "process_ms_p99": _pct(per_pair["process_ms"], 99),
        "marker_3d_error_rms_mm": _rms(per_pair["marker_err_mm"]),
        "marker_3d_error_p99_mm": _pct(per_pair["marker_err_mm"], 99),
        "fre_p50_mm": _pct(per_pair["fre_mm"], 50),
        "registration_translation_error_rms_mm": _rms(per_pair["reg_err_mm"]),
        "latency_capture_to_loop_ms_p50": _pct(lat, 50),
        "latency_capture_to_loop_ms_p95": _pct(lat, 95),
        "latency_capture_to_loop_ms_p99": _pct(lat, 99),
        "breathing_uncorrected_rms_mm": _rms(unc),
        "breathing_residual_rms_mm": _rms(cor),
        "residual_fraction": _rms(cor) / _rms(unc) if len(unc) else math.nan,
        "fresh_loop_cycles": int(len(cor)),
    }


def _real_rows(real: Path) -> dict:
    """The real OpenCV rig and grid board."""
    import cv2

    from perception.calibrate_check import pair_correspondences
    from perception.calibrate_cli import board_views
    from perception.fiducials import ArucoMarkerDetector, epipolar_errors_px, read_detector_parameters
    from perception.settings import PerceptionSettings
    from perception.stereo import Board, calibrate_stereo

    out: dict = {}
    rig = real / "opencv_stereo_checkerboard"
    names = ["01", "02", "03", "04", "05", "06", "07", "08", "09", "11", "12", "13", "14"]
    pairs = [
        (n, cv2.imread(str(rig / f"left{n}.jpg"), 0), cv2.imread(str(rig / f"right{n}.jpg"), 0))
        for n in names
    ]
    st = PerceptionSettings().stereo.model_copy(update={"square_mm": 1.0})
    board = Board(st.board_columns, st.board_rows, 1.0)
    for label, window in (("project window 5 px", 5), ("OpenCV sample window 11 px", 11)):
        s = st.model_copy(update={"subpixel_window_px": window})
        lc, rc, obj, used, _sk = board_views(pairs, s, "chessboard")
        c = calibrate_stereo(lc, rc, board, (640, 480), s.min_pairs, s.max_rms_px, object_points=obj)
        out[label] = {
            "pairs": len(used),
            "left_rms_px": c.left_rms_px,
            "right_rms_px": c.right_rms_px,
            "stereo_rms_px": c.rms_px,
            "baseline_squares": c.baseline_mm,
            "left_fx_px": c.left.matrix[0, 0],
            "warning": c.warnings[0] if c.warnings else "",
        }
    lc, rc, obj, _u, _s = board_views(pairs[:9], st, "chessboard")
    train = calibrate_stereo(lc, rc, board, (640, 480), st.min_pairs, st.max_rms_px, object_points=obj)
    e = np.concatenate(
        [
            epipolar_errors_px(train, *pair_correspondences(train, lft, rgt, st, "chessboard", None))
            for _n, lft, rgt in pairs[9:]
        ]
    )
    out["held_out_check"] = {
        "calibrated_on": "01-09",
        "checked_on": "11-14",
        "points": int(len(e)),
        "epipolar_rms_px": _rms(e),
        "epipolar_p95_px": _pct(e, 95),
    }
    fid = real / "fiducial_aruco_opencv"
    det = ArucoMarkerDetector(
        str(fid / "tutorial_dict.yml"), parameters=read_detector_parameters(fid / "detector_params.yml")
    )
    img = cv2.imread(str(fid / "gboriginal.png"))
    ts = []
    for _ in range(10):
        t = time.perf_counter()
        found = det.detect(img)
        ts.append((time.perf_counter() - t) * 1000)
    gb = cv2.aruco.GridBoard((5, 7), 100.0, 10.0, det.dictionary)
    objp = np.concatenate([gb.getObjPoints()[i][:, :2] for i in found.ids])
    hom, _ = cv2.findHomography(objp, found.corners_px.reshape(-1, 2), 0)
    proj = cv2.perspectiveTransform(objp.reshape(-1, 1, 2), hom).reshape(-1, 4, 2)
    per = np.linalg.norm(proj - found.corners_px, axis=2).max(axis=1)
    side = float(np.linalg.norm(found.corners_px[:, 0] - found.corners_px[:, 1], axis=1).min())
    out["grid_board"] = {
        "markers_found": int(len(found.ids)),
        "markers_on_board": 35,
        "ids_correct": sorted(found.ids.tolist()) == list(range(35)),
        "misplaced_markers": int((per > 0.25 * side).sum()),
        "worst_fit_px": float(per.max()),
        "detect_ms_p50": _pct(ts, 50),
    }
    return out


def run(args: argparse.Namespace) -> int:
    from perception.stereo import StereoCalibration, synthetic_rig
    from rtctl.config import load_config
    from rtctl.report import print_table, write_json

    cfg = load_config(args.config)
    st = cfg.perception.stereo
    if not 0.1 <= args.image_scale <= 4.0:
        print(f"rtctl bench tracking: --image-scale must be within 0.1..4, got {args.image_scale}")  # noqa: T201
        return 2
    if args.image_scale != 1.0:
        st = st.model_copy(
            update={
                "image_width_px": int(round(st.image_width_px * args.image_scale)),
                "image_height_px": int(round(st.image_height_px * args.image_scale)),
                "focal_px": st.focal_px * args.image_scale,
            }
        )
    rig = synthetic_rig(st)
    calib = StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))
    results, failures = [], []
    with tempfile.TemporaryDirectory(prefix="bench-tracking-") as tmp:
        base = Path(args.keep) if args.keep else Path(tmp)
        for fps in args.fps:
            try:
                results.append(_run_rate(cfg, calib, fps, args, base / f"fps{fps:g}"))
            except Exception as exc:  # a failure is reported, the other rates still run
                failures.append(f"{fps:g} fps: {type(exc).__name__}: {exc}")
    rows = [
        ("pairs recorded / paired", "pairs_recorded", "pairs_paired"),
        ("dropped out of sync or lost", "dropped_pairs", None),
        ("skipped behind (tracking slower than camera)", "skipped_behind", None),
        ("frames overdue at the reader (decoding slower)", "reader_skipped_late", None),
        ("published / no registration", "published", "no_registration"),
        ("faulty pairs registered (must be 0)", "faulty_pairs_registered", None),
        ("misidentified markers (must be 0)", "misidentified_markers", "markers_located"),
        ("detection ms p50 / p99 (pair, ROI)", "detect_ms_p50", "detect_ms_p99"),
        (
            "offline: full-image / ROI detection ms p50",
            "detect_full_image_ms_p50",
            "detect_roi_offline_ms_p50",
        ),
        ("offline: ROI / full-image detection time", "detect_roi_vs_full", None),
        ("pair processing ms p50 / p99", "process_ms_p50", "process_ms_p99"),
        ("marker 3-D error RMS / p99 mm", "marker_3d_error_rms_mm", "marker_3d_error_p99_mm"),
        ("FRE p50 mm", "fre_p50_mm", None),
        ("registration translation error RMS mm", "registration_translation_error_rms_mm", None),
        ("capture -> loop ms p50 / p95", "latency_capture_to_loop_ms_p50", "latency_capture_to_loop_ms_p95"),
        ("capture -> loop ms p99", "latency_capture_to_loop_ms_p99", None),
        (
            "breathing uncorrected / residual RMS mm",
            "breathing_uncorrected_rms_mm",
            "breathing_residual_rms_mm",
        ),
        ("residual / uncorrected", "residual_fraction", None),
    ]
    table = []
    for label, a, b in rows:
        cells = [label]
        for r in results:
            cells.append(r[a] if b is None else f"{_fmt(r[a])} / {_fmt(r[b])}")
        table.append(cells)
    import os

    load = os.getloadavg()
    print_table(
        f"A. Recorded phantom sequences ({args.seconds:g} s each) played back in real time on this machine "
        f"(rig {rig.left.size[0]} x {rig.left.size[1]} px, f {rig.left.matrix[0, 0]:.0f} px; "
        f"load average {load[0]:.1f} on {os.cpu_count()} CPUs)",
        ["quantity"] + [f"{r['fps']:g} fps" for r in results],
        table,
    )
    for r in results:
        for msg in r["stale_named"]:
            print(f"  {r['fps']:g} fps: {msg}")  # noqa: T201
    real_dir = Path(args.real) if args.real else (DEFAULT_REAL if DEFAULT_REAL.is_dir() else None)
    if args.no_real:
        real_dir = None
    real = None
    if real_dir is not None:
        try:
            real = _real_rows(real_dir)
        except Exception as exc:
            failures.append(f"real OpenCV data: {type(exc).__name__}: {exc}")
    if real:
        print_table(
            "B. Real OpenCV stereo pairs (13, 9 x 6 chessboard; OpenCV: 0.41 / 0.46 / 0.45 px, 3.34 squares)",
            [
                "corner window",
                "pairs",
                "left RMS px",
                "right RMS px",
                "stereo RMS px",
                "baseline sq",
                "left fx px",
            ],
            [
                [
                    k,
                    v["pairs"],
                    v["left_rms_px"],
                    v["right_rms_px"],
                    v["stereo_rms_px"],
                    v["baseline_squares"],
                    v["left_fx_px"],
                ]
                for k, v in real.items()
                if "pairs" in v
            ],
        )
        h, g = real["held_out_check"], real["grid_board"]
        print_table(
            "C. Real data: held-out epipolar check and the OpenCV grid board photo",
            ["quantity", "value"],
            [
                ["check: calibrated on / checked on", f"{h['calibrated_on']} / {h['checked_on']}"],
                [
                    "check: points, epipolar RMS / p95 px",
                    f"{h['points']}, {_fmt(h['epipolar_rms_px'])} / {_fmt(h['epipolar_p95_px'])}",
                ],
                ["grid board: markers found / on board", f"{g['markers_found']} / {g['markers_on_board']}"],
                ["grid board: IDs correct, misplaced", f"{g['ids_correct']}, {g['misplaced_markers']}"],
                ["grid board: detection ms p50 (640 x 480)", g["detect_ms_p50"]],
            ],
        )
    for f in failures:
        print(f"FAILED {f}")  # noqa: T201
    write_json(args.json, {"rates": results, "real": real, "failures": failures, "load_average": load})
    return 1 if failures else 0


def _fmt(v) -> str:
    from rtctl.report import _fmt as fmt

    return fmt(v)
