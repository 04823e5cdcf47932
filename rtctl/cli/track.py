"""`rtctl track`: stereo marker tracking -> live registration on seed/registration/live."""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = (
        "Stereo marker tracking -> live registration on seed/registration/live.\n\n"
        "  rtctl track --simulated                                   # rendered phantom (default)\n"
        "  rtctl track --left 0 --right 1 --calibration calib.json   # two V4L2 cameras\n"
        "  rtctl track --left l.mp4 --right r.mp4 --calibration calib.json\n"
        "  rtctl track --simulated --record rec/ --frames 300         # save timestamped pairs\n"
        "  rtctl track --replay rec/                                  # play back (rec/calibration.json)\n"
    )
    parser.add_argument(
        "--calibration", metavar="FILE", help="stereo calibration JSON (default: the simulated rig)"
    )
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="Zenoh connect endpoint (repeatable)"
    )
    parser.add_argument("--frames", type=int, help="stop after this many published frames")
    parser.add_argument(
        "--credentials", metavar="FILE", help="role credentials (default [bus.access] credentials_file)"
    )
    parser.add_argument("--simulated", action="store_true", help="the rendered phantom camera (the default)")
    parser.add_argument(
        "--left", metavar="SRC", help="left camera: device index, /dev/videoN, video file or folder"
    )
    parser.add_argument("--right", metavar="SRC", help="right camera, as --left")
    parser.add_argument("--replay", metavar="DIR", help="play back a folder written by --record")
    parser.add_argument("--record", metavar="DIR", help="save the timestamped pairs (raw PGM + CSV)")
    parser.add_argument(
        "--fast", action="store_true", help="play folders and files as fast as tracked, not in real time"
    )


def marker_summary(sample) -> str:
    """ "markers ID:epipolar px ..." as published (printed markers), or the plan indices of disc markers."""
    from perception.tracking import live_message

    msg = live_message(sample)
    if msg.markers:
        return "markers (ID: epipolar px) " + " ".join(
            f"{m.id}:{m.epipolar_error_px:.2f}" for m in msg.markers
        )
    return f"disc markers (plan index) {sample.plan_index.tolist()}"


def _status_printer(every_s: float = 2.0):
    """on_sample callback: a line every ``every_s`` with the markers, their epipolar errors and the FRE."""
    last = [-math.inf]

    def show(sample, pair) -> None:
        now = time.monotonic()
        if now - last[0] < every_s:
            return
        last[0] = now
        sys.stdout.write(
            f"tracking: pair {pair.left.index}: {marker_summary(sample)}, "
            f"FRE {sample.registration.fre_mm:.2f} mm, processed in {sample.process_s * 1000:.0f} ms, "
            f"skew {pair.skew_s * 1000:.1f} ms\n"
        )

    return show


def _calibration(args, cfg):
    from pathlib import Path

    from perception.stereo import StereoCalibration, load_calibration
    from perception.synthetic.rig import synthetic_rig

    path = args.calibration
    if path is None and args.replay and (Path(args.replay) / "calibration.json").is_file():
        path = str(Path(args.replay) / "calibration.json")
    if path:
        return load_calibration(path)
    if args.left or args.right or args.replay:
        raise ValueError("real cameras need --calibration FILE (from `rtctl calibrate`)")
    rig = synthetic_rig(cfg.perception.stereo)
    return StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))


def run(args: argparse.Namespace) -> int:
    import signal

    from perception.cameras import CameraError, StereoRecorder, StereoStream, open_recording, open_source
    from perception.fiducials import FiducialError
    from perception.stereo import CalibrationError, save_calibration
    from perception.synthetic.patient import SimulatedMarkers, simulated_pairs
    from perception.tracking import MarkerTracker, rigid, run_stereo, set_opencv_threads
    from rtctl.config import ConfigError, load_config
    from rtctl.protocol.bus import AccessError, Keys, Role, open_session
    from safety.access import credentials_for

    real = bool(args.left or args.right or args.replay)
    if args.simulated and real:
        sys.stderr.write("rtctl track: --simulated cannot be combined with --left/--right/--replay\n")
        return 2
    if (args.left is None) != (args.right is None):
        sys.stderr.write("rtctl track: give both --left SRC and --right SRC\n")
        return 2
    if args.replay and args.left:
        sys.stderr.write("rtctl track: --replay DIR replaces --left/--right\n")
        return 2
    stop = threading.Event()
    stream = recorder = None
    try:
        cfg = load_config(args.config)
        calib = _calibration(args, cfg)
        tr, cams = cfg.perception.tracking, cfg.perception.cameras
        camera_to_base = rigid(tr.camera_to_base_rotvec_rad, tr.camera_to_base_translation_mm)
        tracker = MarkerTracker(calib, tr.markers_plan_mm, camera_to_base, tr, cfg.perception.registration)
        set_opencv_threads(tr.opencv_threads)
        if real:
            if args.replay:
                left, right = open_recording(args.replay, cams, realtime=not args.fast, stop=stop)
            else:
                from perception.cameras import PlaybackClock

                clock = PlaybackClock(realtime=not args.fast, stop=stop)
                left = open_source(args.left, "left", cams, clock)
                right = open_source(args.right, "right", cams, clock)
            for src in (left, right):
                sys.stdout.write(f"tracking: {src.describe()}\n")
                if getattr(src, "requested", None):
                    sys.stdout.write(f"tracking:   requested {src.requested}\n")
                    for m in src.mismatches():
                        sys.stdout.write(f"warning: {m}\n")
            stream = StereoStream(left, right, cams.pair_tolerance_ms / 1000.0, cams.stale_after_s, stop=stop)
            events = stream.events()
            rate = f"the cameras' rate (pairs within {cams.pair_tolerance_ms:g} ms)"
        else:
            events = simulated_pairs(SimulatedMarkers(calib, tr), tr.camera_rate_hz, stop)
            rate = f"{tr.camera_rate_hz:g} Hz (simulated {tr.fiducial} markers)"
        if args.record:
            recorder = StereoRecorder(args.record)
            save_calibration(calib, f"{args.record}/calibration.json")
    except (ConfigError, CalibrationError, CameraError, FiducialError, ValueError, OSError) as exc:
        sys.stderr.write(f"rtctl track: {exc}\n")
        if stream is not None:
            stream.close()
        return 2
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        # the tracking node publishes seed/registration/live, which the ACL grants the service role only
        creds = credentials_for(cfg, args.credentials)
    except AccessError as exc:
        sys.stderr.write(f"rtctl track: {exc}\n")
        if stream is not None:
            stream.close()
        return 2
    key = Keys(cfg.bus.key_prefix).registration_live

    def on_event(ev):
        from perception.cameras import StaleCamera

        if isinstance(ev, StaleCamera):
            sys.stdout.write(f"tracking: {ev.message}\n")

    try:
        with open_session(
            cfg.bus, Role.SERVICE, creds, enforce=False, listen=args.listen, connect=args.connect
        ) as session:
            sys.stdout.write(f"tracking: publishing {key} at {rate} (Ctrl-C to stop)\n")
            stats = run_stereo(
                session,
                key,
                tracker,
                events,
                stop,
                args.frames,
                on_sample=_status_printer(),
                on_event=on_event,
                recorder=recorder,
                realtime_priority=tr.realtime_priority,
            )
    finally:
        stop.set()
        if stream is not None:
            stream.close()
        if recorder is not None:
            recorder.close()
    sys.stdout.write(
        f"tracking: {stats.published} frames published, {stats.rejected} pairs gave no registration\n"
    )
    if stream is not None:
        st = stream.stats
        sys.stdout.write(
            f"tracking: {st.pairs} pairs, {st.dropped_pairs} dropped out of sync "
            f"(unpaired left {st.unpaired_frames['left']}, right {st.unpaired_frames['right']}), "
            f"{st.skipped_pairs} skipped behind, stale events {st.stale_events}\n"
        )
    for why, n in sorted(stats.reasons.items()):
        sys.stdout.write(f"tracking:   {n} x {why}\n")
    if recorder is not None:
        sys.stdout.write(
            f"tracking: {recorder.written} pairs recorded to {args.record} ({recorder.skipped} skipped)\n"
        )
    return 0
