"""`rtctl bench images`: phantom -> meshes (time, Dice), stereo calibration, triangulation.

Targets (2-core machine): 256 x 256 x 60 phantom -> five meshes in
<= 3 s end to end; Dice >= 0.95 per structure; stereo reprojection RMS <=
0.3 px on the synthetic set; triangulation error <= 0.5 mm at 0.5 m with
0.2 px noise.  Every figure is measured here; comparisons are run in the
same process (3-D against per-slice median; noise-free triangulation through
the calibrated rig against the truth rig).
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=5, help="end-to-end pipeline runs (default 5)")
    parser.add_argument("--pairs", type=int, default=20, help="checkerboard pairs (default 20, the paper's)")
    parser.add_argument("--points", type=int, default=2000, help="triangulated points (default 2000)")
    parser.add_argument("--seed", type=int, default=6, help="phantom and noise seed")
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument(
        "--real",
        metavar="DIR",
        help="real prostate MRI studies (t2w_tra.nii.gz + label_whole_gland_*.nii.gz per folder); "
        "default /work/shared/data/realimaging/prostate_mri_prostatex when it exists",
    )
    parser.add_argument("--real-only", action="store_true", help="only the real-MRI part")
    parser.add_argument("--no-real", action="store_true", help="skip the real-MRI part")
    parser.add_argument(
        "--box-jitter-mm",
        type=float,
        default=3.0,
        help="simulated user's box error, +- mm per face (default 3)",
    )
    parser.add_argument("--box-draws", type=int, default=20, help="jittered boxes per study (default 20)")


def _pipeline(args, cfg):
    import tempfile
    import time

    from perception.imaging.phantom import phantom_from_settings
    from perception.imaging.pipeline import process_volume
    from perception.imaging.segmentation import dice
    from perception.imaging.surfaces import write_surfaces
    from rtctl.bench.report import summarize

    imaging = cfg.perception.imaging.model_copy(update={"phantom_seed": args.seed})
    t = time.perf_counter()
    ph = phantom_from_settings(imaging)
    phantom_s = time.perf_counter() - t
    out: dict = {
        "shape_xyz": list(ph.image.array.shape[::-1]),
        "spacing_mm": list(ph.image.spacing_mm),
        "phantom_build_s": phantom_s,
    }
    for mode in ("slice", "3d"):
        settings = imaging.model_copy(update={"median_mode": mode})
        times, stages, result = [], [], None
        for _ in range(args.runs):
            with tempfile.TemporaryDirectory() as d:
                t = time.perf_counter()
                result = process_volume(ph.image, settings)
                write_surfaces(result.surfaces, d)
                times.append(time.perf_counter() - t)
                stages.append(result.stage_s)
        scores = dice(result.segmentation.labels.array, ph.labels.array)
        out[mode] = {
            "end_to_end_s": summarize(times),
            "stage_s_median": {k: sorted(s[k] for s in stages)[len(stages) // 2] for k in stages[0]},
            "dice": scores,
            "faces": {s.name: int(len(s.faces)) for s in result.surfaces},
            "watertight": {s.name: bool(s.watertight) for s in result.surfaces},
            "mesh_volume_ml": {s.name: s.volume_ml for s in result.surfaces},
            "label_volume_ml": result.segmentation.volumes_ml,
            "thresholds_au": list(result.segmentation.thresholds_au),
        }
    out["ratio_3d_over_slice_p50"] = out["3d"]["end_to_end_s"]["p50"] / out["slice"]["end_to_end_s"]["p50"]
    return out


def _foreign(args, cfg) -> dict:
    """The automatic path on pelvises another program made (phantom.make_foreign_pelvis)."""
    import time

    from perception.imaging.phantom import make_foreign_pelvis
    from perception.imaging.pipeline import process_volume
    from perception.imaging.segmentation import SegmentationError, dice

    out = {}
    for bias in (0.0, 0.3, 0.6):
        ph = make_foreign_pelvis(bias_strength=bias, seed=args.seed)
        for mode in ("none", "auto"):
            settings = cfg.perception.imaging.model_copy(update={"bias_correction": mode})
            t = time.perf_counter()
            try:
                res = process_volume(ph.image, settings)
            except SegmentationError as exc:
                out[f"gain {bias:g}, N4 {mode}"] = {"refused": str(exc), "seconds": time.perf_counter() - t}
                continue
            out[f"gain {bias:g}, N4 {mode}"] = {
                "dice": dice(res.segmentation.labels.array, ph.labels.array),
                "seconds": time.perf_counter() - t,
                "classes": 5 if len(res.segmentation.thresholds_au) == 5 else 4,
                "bias_corrected": res.bias_corrected,
            }
    return out


def _stereo(args, cfg):
    import time

    import cv2
    import numpy as np

    from perception.stereo import Board, calibrate_stereo, detect_corners
    from perception.synthetic.board import synthetic_pairs
    from perception.synthetic.rig import synthetic_rig

    st = cfg.perception.stereo
    board = Board(st.board_columns, st.board_rows, st.square_mm)
    rig = synthetic_rig(st)
    t = time.perf_counter()
    pairs = synthetic_pairs(rig, board, args.pairs, seed=args.seed)
    render_s = time.perf_counter() - t
    t = time.perf_counter()
    lc = [detect_corners(p[0], board, st.subpixel_window_px) for p in pairs]
    rc = [detect_corners(p[1], board, st.subpixel_window_px) for p in pairs]
    detect_s = time.perf_counter() - t
    ok = [i for i in range(len(pairs)) if lc[i] is not None and rc[i] is not None]
    t = time.perf_counter()
    calib = calibrate_stereo(
        [lc[i] for i in ok],
        [rc[i] for i in ok],
        board,
        rig.left.size,
        min(st.min_pairs, len(ok)),
        max_rms_px=1e6,
    )
    calib_s = time.perf_counter() - t
    d_rot = float(np.degrees(np.linalg.norm(cv2.Rodrigues(calib.rotation @ rig.rotation.T)[0])))
    return (
        calib,
        rig,
        {
            "pairs_rendered": len(pairs),
            "pairs_used": len(ok),
            "stereo_rms_px": calib.rms_px,
            "left_mean_error_px": float(np.mean(calib.left_errors_px)),
            "right_mean_error_px": float(np.mean(calib.right_errors_px)),
            "focal_error_pct": float(
                100 * np.max(np.abs(np.diag(calib.left.matrix)[:2] / np.diag(rig.left.matrix)[:2] - 1))
            ),
            "principal_point_error_px": float(
                np.max(np.abs(calib.left.matrix[:2, 2] - rig.left.matrix[:2, 2]))
            ),
            "baseline_mm": calib.baseline_mm,
            "baseline_truth_mm": float(np.linalg.norm(rig.translation_mm)),
            "baseline_error_mm": abs(calib.baseline_mm - float(np.linalg.norm(rig.translation_mm))),
            "rotation_error_deg": d_rot,
            "render_s": render_s,
            "detect_s": detect_s,
            "calibrate_s": calib_s,
        },
    )


def _triangulation(args, cfg, calib, rig):
    import numpy as np

    from perception.stereo import StereoCalibration
    from perception.synthetic.patient import SimulatedMarkers
    from perception.tracking import pair_and_triangulate

    truth_calib = StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))
    tr = cfg.perception.tracking
    out = {}
    for label, tri_calib, noise in (
        ("truth rig, 0.2 px", truth_calib, 0.2),
        ("calibrated rig, 0.2 px", calib, 0.2),
        ("calibrated rig, 0 px", calib, 0.0),
    ):
        # pixels come from the true cameras; triangulation uses the rig under test
        cam = SimulatedMarkers(truth_calib, tr.model_copy(update={"pixel_noise_px": noise}), seed=args.seed)
        errs, depth = [], []
        n = 0
        k = 0
        while n < args.points:
            pts = cam.markers_camera_mm(0.137 * k)
            k += 1
            lp, rp = cam.project(pts)
            tri = pair_and_triangulate(tri_calib, lp, rp, max_epipolar_error_px=10.0)
            if len(tri) == 0:
                continue
            d = np.linalg.norm(tri[:, None] - pts[None], axis=2)
            errs.extend(d.min(axis=1).tolist())
            depth.extend(pts[:, 2].tolist())
            n += len(tri)
        e = np.asarray(errs)
        out[label] = {
            "n": int(e.size),
            "rms_mm": float(np.sqrt(np.mean(e**2))),
            "p50_mm": float(np.median(e)),
            "p95_mm": float(np.percentile(e, 95)),
            "max_mm": float(e.max()),
            "mean_depth_mm": float(np.mean(depth)),
        }
    return out


def run(args: argparse.Namespace) -> int:
    import platform
    from pathlib import Path

    from rtctl.bench.real_mri import DEFAULT_DIR, print_real, run_real
    from rtctl.bench.report import print_table, write_json
    from rtctl.config import load_config

    cfg = load_config(args.config)
    real = None
    if not args.no_real:
        real = run_real(
            Path(args.real) if args.real else DEFAULT_DIR,
            cfg.perception.imaging,
            args.box_jitter_mm,
            args.box_draws,
            args.seed,
        )
    if args.real_only:
        print_real(real, print_table)
        write_json(args.json, {"benchmark": "images", "machine": platform.machine(), "real_mri": real})
        return 0
    pipe = _pipeline(args, cfg)
    foreign = _foreign(args, cfg)
    calib, rig, stereo = _stereo(args, cfg)
    tri = _triangulation(args, cfg, calib, rig)

    nx, ny, nz = pipe["shape_xyz"]
    rows = []
    for mode in ("slice", "3d"):
        e = pipe[mode]["end_to_end_s"]
        rows.append(
            [f"{mode} median", e["p50"], e["p99"], e["max"], "<= 3 s", "yes" if e["p99"] <= 3.0 else "NO"]
        )
    print_table(
        f"phantom {nx} x {ny} x {nz} -> five meshes, end to end (s), {args.runs} runs, shared 2-core machine",
        ["pipeline", "p50 s", "p99 s", "max s", "target", "met"],
        rows,
    )
    st = pipe["slice"]["stage_s_median"]
    print_table("stage times, per-slice median (s, median of runs)", list(st), [[v for v in st.values()]])
    d = pipe["slice"]
    print_table(
        "segmentation vs phantom truth (per-slice median)",
        ["structure", "Dice", "labels ml", "mesh ml", "faces", "watertight", "Dice >= 0.95"],
        [
            [
                k,
                v,
                d["label_volume_ml"][k],
                d["mesh_volume_ml"].get(k, float("nan")),
                d["faces"].get(k, 0),
                d["watertight"].get(k, False),
                "yes" if v >= 0.95 else "NO",
            ]
            for k, v in d["dice"].items()
        ],
    )
    names = list(d["dice"])
    print_table(
        "automatic path on a pelvis another program made (200 x 200 x 48, gain field exp(g ...), Rician 40)",
        ["image, N4 mode", "classes", "N4 ran", *names, "s"],
        [
            [k, v["classes"], v["bias_corrected"], *[v["dice"][n] for n in names], v["seconds"]]
            if "dice" in v
            else [k, "refused", "", "(no peaks)", *([""] * (len(names) - 1)), v["seconds"]]
            for k, v in foreign.items()
        ],
    )
    print_table(
        f"stereo calibration, {stereo['pairs_used']} synthetic pairs",
        ["quantity", "value", "target"],
        [
            ["stereo RMS px", stereo["stereo_rms_px"], "<= 0.3"],
            [
                "left / right mean error px",
                f"{stereo['left_mean_error_px']:.3f} / {stereo['right_mean_error_px']:.3f}",
                "",
            ],
            ["focal error %", stereo["focal_error_pct"], ""],
            ["principal point error px", stereo["principal_point_error_px"], ""],
            ["baseline error mm", stereo["baseline_error_mm"], ""],
            ["rotation error deg", stereo["rotation_error_deg"], ""],
            ["calibrate s", stereo["calibrate_s"], ""],
        ],
    )
    print_table(
        "triangulation error of marker centroids (mm)",
        ["rig, pixel noise", "n", "mean depth mm", "RMS", "p50", "p95", "max", "RMS <= 0.5"],
        [
            [
                k,
                v["n"],
                v["mean_depth_mm"],
                v["rms_mm"],
                v["p50_mm"],
                v["p95_mm"],
                v["max_mm"],
                "yes" if v["rms_mm"] <= 0.5 else "NO",
            ]
            for k, v in tri.items()
        ],
    )
    if real is not None:
        print_real(real, print_table)
    import os

    load = os.getloadavg()[0]  # the machine is shared: say how busy it was
    sys.stdout.write(f"\nload average (1 min, 2 cores) at the end: {load:.2f}\n")
    write_json(
        args.json,
        {
            "benchmark": "images",
            "machine": platform.machine(),
            "note": "shared 2-core machine",
            "load_average_1min": load,
            "pipeline": pipe,
            "stereo": stereo,
            "triangulation": tri,
            "foreign_pelvis": foreign,
            "real_mri": real,
        },
    )
    return 0
