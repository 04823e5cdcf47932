"""`rtctl bench tracking`: live registration from recorded stereo frames, measured end to end.

Per frame rate (default 30 and 60 fps) a sequence of printed ArUco markers on
a breathing, swaying phantom is rendered through the simulator's rig
([perception.stereo], markers ~0.5 m away) and written as a recording, with
two out-of-sync pairs (right image 20 ms late) and 0.6 s of a lost right
camera.  It is played back in real time through the same path as a rig:
StereoStream (pairing, drops, staleness) -> MarkerTracker (detection,
triangulation, registration) -> seed/registration/live on a Zenoh peer ->
a second peer, in its own process as the service is, running the service's
breathing filter and ramp at 500 Hz (:class:`rtctl.bench.loop_probe.ProbeProcess`).

Per pair: detection time, triangulation error against truth, registration
FRE and translation error, identity errors; end to end: capture timestamp ->
first loop cycle using the sample; dropped, skipped and stale counts; the
breathing residual of the loop's correction as a fraction of the uncorrected
motion.  Two pipelines play the same exposures in the same command, interleaved
(``--repeats``): ``baseline`` (JPEG frames decoded by the readers, detection at
full resolution, OpenCV's thread pool) and ``tuned`` (raw grey frames, detection
at ``detection_scale``, ``opencv_threads``); the load average is printed with each
play, and the per-pair stages are timed offline, pipelines interleaved pair by pair.
With the real OpenCV data
(``--real``, default /work/shared/data/realimaging when present): the
calibration of the 13 real pairs against OpenCV's figures, the held-out
epipolar check, and the real grid board's marker identities.
"""

from __future__ import annotations

import argparse
import math
import shutil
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
    parser.add_argument(
        "--repeats", type=int, default=2, help="plays of each pipeline per rate, interleaved (default 2)"
    )
    parser.add_argument(
        "--tracking-priority",
        type=int,
        default=40,
        help="SCHED_FIFO of the tuned pipeline's tracking threads, as on a tracking machine (0: normal)",
    )
    parser.add_argument(
        "--pipelines",
        nargs="+",
        choices=PIPELINES,
        default=list(PIPELINES),
        help="baseline: full-resolution detection, OpenCV's default threads; tuned: the configuration's",
    )
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")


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


PIPELINES = ("baseline", "tuned")


def _pipeline_settings(tr, pipeline: str, tracking_priority: int = 40):
    """(tracking settings, OpenCV threads, recorded image format) of a pipeline.

    ``baseline``: the path before these settings existed: frames as JPEG 95 (an MJPEG camera, decoded
    in the reader threads), detection at full resolution, OpenCV's default thread pool, normal
    scheduling.  ``tuned``: raw grey frames (a Y8 camera: nothing to decode), the configuration's
    detection scale and threads, and ``tracking_priority`` (a tracking machine of its own).
    """
    if pipeline == "baseline":
        return tr.model_copy(update={"detection_scale": 1.0, "realtime_priority": 0}), 0, "jpg"
    return tr.model_copy(update={"realtime_priority": tracking_priority}), tr.opencv_threads, "pgm"


def _jpeg_copy(src: Path, dst: Path, quality: int = 95) -> None:
    """The recording ``src`` (raw frames) as JPEG: the same exposures, as an MJPEG camera delivers them."""
    import csv

    import cv2

    from perception.cameras import TIMESTAMPS_FILE

    for cam in ("left", "right"):
        (dst / cam).mkdir(parents=True)
        with (src / cam / TIMESTAMPS_FILE).open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        with (dst / cam / TIMESTAMPS_FILE).open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["file", "capture_time_s", "index"])
            for row in rows:
                name = Path(row["file"]).with_suffix(".jpg").name
                img = cv2.imread(str(src / cam / row["file"]), cv2.IMREAD_UNCHANGED)
                cv2.imwrite(str(dst / cam / name), img, [cv2.IMWRITE_JPEG_QUALITY, quality])
                w.writerow([name, row["capture_time_s"], row["index"]])
    for f in ("calibration.json", "truth.json"):
        shutil.copy(src / f, dst / f)


def _record(cfg, calib, fps: float, args, folder: Path):
    from perception.synthetic.sequence import SequenceSpec, write_sequence

    n = int(round(args.seconds * fps))
    gap0 = int(0.7 * n)
    spec = SequenceSpec(
        fps=fps,
        seconds=args.seconds,
        seed=args.seed,
        out_of_sync=[int(0.25 * n), int(0.55 * n)],
        gap=(gap0, gap0 + int(round(0.6 * fps))),
        image_suffix=".pgm",
        skew_ms=min(20.0, 700.0 / fps),  # beyond the pair tolerance, within one frame period
    )
    t0 = time.perf_counter()
    truth = write_sequence(folder, calib, cfg.perception.tracking, spec)
    return spec, truth, time.perf_counter() - t0


def _play(cfg, calib, spec, truth, folders: dict, pipeline: str, tracking_priority: int = 40) -> dict:
    """Play the recording in real time through the tracking path into the loop probe; the figures."""
    import os

    import zenoh

    from perception.cameras import StaleCamera, StereoStream, open_recording
    from perception.synthetic.patient import SimulatedMarkers
    from perception.tracking import MarkerTracker, rigid, run_stereo, set_opencv_threads
    from rtctl.bench.loop_probe import ProbeProcess, latencies_s, residuals
    from rtctl.protocol.bus import Keys, zenoh_config

    tr, threads, fmt = _pipeline_settings(cfg.perception.tracking, pipeline, tracking_priority)
    folder = folders[fmt]
    set_opencv_threads(threads)
    n = len(truth["pairs"])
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
        "published_at": {},  # capture time -> wall clock after the put
        "started_at": {},  # capture time -> wall clock when tracking the pair began
    }

    def on_sample(sample, pair):
        done = time.time()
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
        per_pair["published_at"][sample.time_s] = done
        per_pair["started_at"][sample.time_s] = done - sample.process_s

    stop = threading.Event()
    left, right = open_recording(folder, cfg.perception.cameras, realtime=True, stop=stop)
    clock = left.clock
    cams = cfg.perception.cameras
    stream = StereoStream(left, right, cams.pair_tolerance_ms / 1000.0, cams.stale_after_s, stop=stop)
    events = []
    ep = f"tcp/127.0.0.1:{_free_port()}"
    key = Keys(cfg.bus.key_prefix).registration_live
    load_before = os.getloadavg()[0]
    # the loop's side in its own process, as the service is: no interpreter lock shared with the tracker
    probe = ProbeProcess(
        cfg.bus,
        ep,
        key,
        (rest[:3, :3], rest[:3, 3]),
        cfg.perception.breathing,
        priority=cfg.loop.realtime_priority,
    )
    try:
        with zenoh.open(zenoh_config(cfg.bus, connect=[ep])) as track_s:
            probe.wait_linked(lambda payload: track_s.put(key, payload))  # not the link's set-up time
            try:
                stats = run_stereo(
                    track_s,
                    key,
                    tracker,
                    stream.events(),
                    stop,
                    on_sample=on_sample,
                    on_event=events.append,
                    realtime_priority=tr.realtime_priority,
                )
            finally:
                stop.set()
                stream.close()
            arrived, rec = probe.finish(stats.published)
    finally:
        probe.close()
    load_after = os.getloadavg()[0]

    def true_disp(wall_s):
        return phantom.true_plan_to_base(clock.recorded_time(wall_s) - spec.start_time_s)[:3, 3] - rest[:3, 3]

    unc, cor = residuals(rec, true_disp, cfg.perception.breathing.latency_s)
    lat = latencies_s(rec) * 1000
    # where the latency goes, per sample: capture -> tracking starts (pairing, queueing), tracking,
    # publication -> arrival at the loop's subscriber (Zenoh), arrival -> first loop cycle using it
    waits, transports, pickups = [], [], []
    for cap, arr, used in zip(rec.sample_capture_s, rec.sample_arrival_s, rec.sample_used_s, strict=True):
        if cap in per_pair["started_at"]:
            waits.append((per_pair["started_at"][cap] - cap) * 1000)
            transports.append((arr - per_pair["published_at"][cap]) * 1000)
        pickups.append((used - arr) * 1000)
    ticks = np.diff(np.asarray(rec.tick_s)) * 1000
    t_ticks = np.asarray(rec.tick_s)
    after = t_ticks >= (t_ticks[0] + 1.0 if len(t_ticks) else 0)
    status = np.asarray(rec.status)[after] if len(t_ticks) else np.zeros(0)
    st = stream.stats
    return {
        "pipeline": pipeline,
        "fps": spec.fps,
        "opencv_threads": threads,
        "detection_scale": tr.detection_scale,
        "image_format": fmt,
        "realtime_priority": tr.realtime_priority,
        "load_average_1min": [load_before, load_after],
        "pairs_recorded": n,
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
        "process_ms_p50": _pct(per_pair["process_ms"], 50),
        "process_ms_p99": _pct(per_pair["process_ms"], 99),
        "wait_ms_p50": _pct(waits, 50),
        "wait_ms_p95": _pct(waits, 95),
        "transport_ms_p50": _pct(transports, 50),
        "transport_ms_p95": _pct(transports, 95),
        "pickup_ms_p50": _pct(pickups, 50),
        "pickup_ms_p95": _pct(pickups, 95),
        "loop_cycle_ms_p50": _pct(ticks, 50),
        "loop_cycle_ms_p99": _pct(ticks, 99),
        "fresh_cycle_fraction": float(np.mean(status == "ok")) if len(status) else math.nan,
        "marker_3d_error_rms_mm": _rms(per_pair["marker_err_mm"]),
        "marker_3d_error_p99_mm": _pct(per_pair["marker_err_mm"], 99),
        "fre_p50_mm": _pct(per_pair["fre_mm"], 50),
        "registration_translation_error_rms_mm": _rms(per_pair["reg_err_mm"]),
        "latency_capture_to_loop_ms_p50": _pct(lat, 50),
        "latency_capture_to_loop_ms_p95": _pct(lat, 95),
        "latency_capture_to_loop_ms_p99": _pct(lat, 99),
        "latency_capture_to_loop_ms": lat.tolist(),
        "breathing_uncorrected_rms_mm": _rms(unc),
        "breathing_residual_rms_mm": _rms(cor),
        "residual_fraction": _rms(cor) / _rms(unc) if len(unc) else math.nan,
        "fresh_loop_cycles": int(len(cor)),
    }


def _offline_stages(cfg, calib, folders: dict, spec, n_pairs: int = 40) -> dict:
    """Per-stage time of the per-pair path, offline on the same recorded pairs, the pipelines interleaved
    pair by pair (both see the same load): image read (decoding), detection (search window around the
    previous markers), the rest of the pair (pairing by ID, epipolar check, triangulation,
    registration); and whole-image detection at full resolution for reference."""
    import cv2

    from perception.fiducials import ArucoMarkerDetector
    from perception.tracking import MarkerTracker, rigid, set_opencv_threads

    tr0 = cfg.perception.tracking
    trackers, threads, fmts = {}, {}, {}
    for p in PIPELINES:
        tr, threads[p], fmts[p] = _pipeline_settings(tr0, p)
        trackers[p] = MarkerTracker(
            calib,
            tr.markers_plan_mm,
            rigid(tr.camera_to_base_rotvec_rad, tr.camera_to_base_translation_mm),
            tr,
            cfg.perception.registration,
        )
    full = ArucoMarkerDetector(tr0.aruco_dictionary, tr0.corner_refinement_window_px)
    out = {p: {"read_ms": [], "detect_ms": [], "rest_ms": []} for p in PIPELINES}
    full_ms = []
    bad = set(spec.out_of_sync) | set(range(*spec.gap))
    n = int(round(spec.seconds * spec.fps))
    for k in [k for k in range(n) if k not in bad][:n_pairs]:
        for p in PIPELINES:
            set_opencv_threads(threads[p])
            folder, suffix = folders[fmts[p]], f".{fmts[p]}"
            t = time.perf_counter()
            a = cv2.imread(str(folder / "left" / f"{k:06d}{suffix}"), cv2.IMREAD_UNCHANGED)
            b = cv2.imread(str(folder / "right" / f"{k:06d}{suffix}"), cv2.IMREAD_UNCHANGED)
            out[p]["read_ms"].append((time.perf_counter() - t) * 1000)
            s = trackers[p].process(a, b, 0.0)
            out[p]["detect_ms"].append(s.detect_s * 1000)
            out[p]["rest_ms"].append((s.process_s - s.detect_s) * 1000)
        set_opencv_threads(threads["baseline"])
        t = time.perf_counter()
        full.detect(a)
        full.detect(b)
        full_ms.append((time.perf_counter() - t) * 1000)
    res = {
        p: {f"{k}_p50": _pct(v, 50) for k, v in d.items()} | {f"{k}_p95": _pct(v, 95) for k, v in d.items()}
        for p, d in out.items()
    }
    res["full_image_detect_ms_p50"] = _pct(full_ms, 50)
    res["pairs"] = len(full_ms)
    return res


def _pooled(plays: list[dict]) -> dict:
    """The plays of one pipeline at one rate pooled: latency percentiles over all their samples."""
    lat = np.concatenate([np.asarray(p["latency_capture_to_loop_ms"]) for p in plays]) if plays else []
    return {
        "plays": len(plays),
        "latency_ms_p50": _pct(lat, 50),
        "latency_ms_p95": _pct(lat, 95),
        "latency_ms_p99": _pct(lat, 99),
        "residual_fraction_median": float(np.median([p["residual_fraction"] for p in plays])),
        "residual_fraction_worst": float(np.max([p["residual_fraction"] for p in plays])),
        "load_average_1min": [
            min(min(p["load_average_1min"]) for p in plays),
            max(max(p["load_average_1min"]) for p in plays),
        ],
    }


def _real_rows(real: Path) -> dict:
    """The real OpenCV rig and grid board."""
    import cv2

    from perception.fiducials import ArucoMarkerDetector, epipolar_errors_px, read_detector_parameters
    from perception.settings import PerceptionSettings
    from perception.stereo import Board, calibrate_stereo
    from rtctl.cli.calibrate import board_views
    from rtctl.cli.calibrate_check import pair_correspondences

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
    from perception.stereo import StereoCalibration
    from perception.synthetic.rig import synthetic_rig
    from rtctl.bench.report import print_table, write_json
    from rtctl.config import load_config

    cfg = load_config(args.config)
    st = cfg.perception.stereo
    if not 0.1 <= args.image_scale <= 4.0:
        print(f"rtctl bench tracking: --image-scale must be within 0.1..4, got {args.image_scale}")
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
    if args.repeats < 1:
        print(f"rtctl bench tracking: --repeats must be at least 1, got {args.repeats}")
        return 2
    results, failures, stages, pooled = [], [], {}, {}
    with tempfile.TemporaryDirectory(prefix="bench-tracking-") as tmp:
        base = Path(args.keep) if args.keep else Path(tmp)
        for fps in args.fps:
            folder = base / f"fps{fps:g}"
            folders = {"pgm": folder, "jpg": base / f"fps{fps:g}-jpg"}
            try:
                spec, truth, render_s = _record(cfg, calib, fps, args, folder)
                if "baseline" in args.pipelines:
                    _jpeg_copy(folder, folders["jpg"])
                if len(args.pipelines) == len(PIPELINES):
                    stages[f"{fps:g}"] = _offline_stages(cfg, calib, folders, spec)
            except Exception as exc:  # a failure is reported, the other rates still run
                failures.append(f"{fps:g} fps recording: {type(exc).__name__}: {exc}")
                continue
            plays: dict[str, list] = {p: [] for p in args.pipelines}
            for rep in range(args.repeats):
                order = list(args.pipelines) if rep % 2 == 0 else list(reversed(args.pipelines))
                for pipeline in order:  # alternated, so that neither always plays first
                    try:
                        r = _play(cfg, calib, spec, truth, folders, pipeline, args.tracking_priority)
                        r["render_s"] = render_s
                        r["repeat"] = rep
                        results.append(r)
                        plays[pipeline].append(r)
                    except Exception as exc:
                        failures.append(f"{fps:g} fps {pipeline}: {type(exc).__name__}: {exc}")
            pooled[f"{fps:g}"] = {p: _pooled(v) for p, v in plays.items() if v}
            if not args.keep:
                for f in folders.values():
                    shutil.rmtree(f, ignore_errors=True)  # raw frames: ~1.2 MB each
    rows = [
        ("load average (1 min) before / after", "load_average_1min", None),
        ("pairs recorded / paired", "pairs_recorded", "pairs_paired"),
        ("dropped out of sync or lost", "dropped_pairs", None),
        ("skipped behind (newest pair wins)", "skipped_behind", None),
        ("frames overdue at the reader (skipped)", "reader_skipped_late", None),
        ("published / no registration", "published", "no_registration"),
        ("faulty pairs registered (must be 0)", "faulty_pairs_registered", None),
        ("misidentified markers (must be 0)", "misidentified_markers", "markers_located"),
        ("detection ms p50 / p99 (pair)", "detect_ms_p50", "detect_ms_p99"),
        ("pair processing ms p50 / p99", "process_ms_p50", "process_ms_p99"),
        ("capture -> tracking starts ms p50 / p95", "wait_ms_p50", "wait_ms_p95"),
        ("published -> loop subscriber ms p50 / p95", "transport_ms_p50", "transport_ms_p95"),
        ("subscriber -> loop cycle ms p50 / p95", "pickup_ms_p50", "pickup_ms_p95"),
        ("loop cycle period ms p50 / p99", "loop_cycle_ms_p50", "loop_cycle_ms_p99"),
        ("marker 3-D error RMS / p99 mm", "marker_3d_error_rms_mm", "marker_3d_error_p99_mm"),
        ("FRE p50 mm", "fre_p50_mm", None),
        ("registration translation error RMS mm", "registration_translation_error_rms_mm", None),
        ("capture -> loop ms p50 / p95", "latency_capture_to_loop_ms_p50", "latency_capture_to_loop_ms_p95"),
        ("capture -> loop ms p99", "latency_capture_to_loop_ms_p99", None),
        ("loop cycles with a fresh correction", "fresh_cycle_fraction", None),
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
            if isinstance(r[a], list):
                cells.append(" / ".join(_fmt(v) for v in r[a]))
            else:
                cells.append(r[a] if b is None else f"{_fmt(r[a])} / {_fmt(r[b])}")
        table.append(cells)
    import os

    load = os.getloadavg()
    print_table(
        f"A. Recorded phantom sequences ({args.seconds:g} s each) played back in real "
        f"time on this machine (rig {rig.left.size[0]} x {rig.left.size[1]} px, "
        f"f {rig.left.matrix[0, 0]:.0f} px; {os.cpu_count()} CPUs; baseline = full-resolution detection, "
        f"OpenCV's default threads, JPEG frames, normal priority; tuned = raw frames, detection at "
        f"{cfg.perception.tracking.detection_scale:g} scale, "
        f"{cfg.perception.tracking.opencv_threads} OpenCV thread(s), SCHED_FIFO "
        f"{args.tracking_priority}; the loop probe at SCHED_FIFO "
        f"{cfg.loop.realtime_priority})",
        ["quantity"]
        + [f"{r['fps']:g} fps {r['pipeline']} ({r['image_format']}) #{r['repeat'] + 1}" for r in results],
        table,
    )
    stage_rows = []
    for fps, st_ in stages.items():
        for p in PIPELINES:
            d = st_[p]
            stage_rows.append(
                [
                    f"{fps} fps {p} ({_pipeline_settings(cfg.perception.tracking, p)[2]})",
                    f"{_fmt(d['read_ms_p50'])} / {_fmt(d['read_ms_p95'])}",
                    f"{_fmt(d['detect_ms_p50'])} / {_fmt(d['detect_ms_p95'])}",
                    f"{_fmt(d['rest_ms_p50'])} / {_fmt(d['rest_ms_p95'])}",
                    st_["full_image_detect_ms_p50"],
                ]
            )
    if stage_rows:
        print_table(
            "A2. Per-pair stages offline, pipelines interleaved pair by pair (ms p50 / p95, both images)",
            [
                "rate, pipeline",
                "read (decode)",
                "detection (window)",
                "pair ID, epipolar, triangulation, registration",
                "whole image full-res detection p50",
            ],
            stage_rows,
        )
    sum_rows = []
    for fps, by in pooled.items():
        for p, d in by.items():
            b = by.get("baseline")
            ratio = d["latency_ms_p95"] / b["latency_ms_p95"] if b and p != "baseline" else math.nan
            sum_rows.append(
                [
                    f"{fps} fps {p}",
                    d["plays"],
                    " - ".join(_fmt(v) for v in d["load_average_1min"]),
                    " / ".join(_fmt(d[f"latency_ms_p{q}"]) for q in (50, 95, 99)),
                    ratio,
                    f"{_fmt(d['residual_fraction_median'])} / {_fmt(d['residual_fraction_worst'])}",
                ]
            )
    if sum_rows:
        print_table(
            "A3. Capture -> correction in the loop, plays pooled per pipeline (same recordings and command)",
            [
                "rate, pipeline",
                "plays",
                "load average",
                "latency ms p50 / p95 / p99",
                "p95 / baseline p95",
                "residual / uncorrected median / worst",
            ],
            sum_rows,
        )
    for r in results:
        for msg in r["stale_named"]:
            print(f"  {r['fps']:g} fps: {msg}")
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
        print(f"FAILED {f}")
    write_json(
        args.json,
        {
            "plays": results,
            "stages": stages,
            "pooled": pooled,
            "real": real,
            "failures": failures,
            "load_average": load,
        },
    )
    return 1 if failures else 0


def _fmt(v) -> str:
    from rtctl.bench.report import _fmt as fmt

    return fmt(v)
