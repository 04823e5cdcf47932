"""`rtctl bench registration`: accuracy of the registration methods and of the breathing correction.

Monte-Carlo, everything measured in this process (no constants):

A. marker layouts like the paper's (coplanar skin markers, z = 0) and a
   curved, non-coplanar skin layout; FLE 0.2 / 0.5 / 1.0 mm; clean and with one
   10 mm outlier: FRE and true TRE (p50, p99, RMS) at a target 90 mm deep,
   the FWM-predicted TRE, reflection rate, and our TRE against the paper's
   "below 3 mm".
B. the paper's Table 1 protocol: 6, 9 and 11 coplanar markers, FLE 1.0 and
   1.5 mm: mean marker error per method beside the paper's Table 1 means,
   and TRE at 90 mm.
C. the paper's accuracy experiment: 50 random points, each perturbed within a
   30 x 30 x 30 mm^3 box, with and without one gross outlier: mean distance
   of the registered points to the ideal ones, excluding the outlier.
D. time per registration (us) for 6, 11, 50 and 10,000 points.
E. breathing: irregular breathing (2-10 mm, 0.2-0.33 Hz, drift) with
   measurement noise, camera delay and control latency: RMS residual target
   error with no correction, the raw latest sample, the filter without and
   with latency prediction.

Figures come from a shared 2-core machine; timing (D) varies with load.
"""

from __future__ import annotations

import argparse
import sys
import time

# the paper's Table 1: mean of the five experiments, mm (SVD, improved) per marker count
PAPER_TABLE1_MM = {6: (3.860, 3.392), 9: (3.422, 3.100), 11: (3.284, 2.784)}
PAPER_ACCURACY_MM = 3.0  # "the registration accuracy of 3D registration algorithm is lower than 3 mm"
METHODS = ("paper-svd", "paper-iterative", "kabsch", "robust")
TARGET_DEPTH_MM = 90.0
OUTLIER_MM = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--trials", type=int, default=200, help="Monte-Carlo trials per scenario (default 200)"
    )
    parser.add_argument("--seed", type=int, default=2026, help="random seed")
    parser.add_argument("--breathing-s", type=float, default=60.0, help="simulated breathing per run, s")


# ------------------------------------------------------------------ scenario generation
def _layout(rng, kind: str, n: int):
    """Plan-frame markers (n, 3) mm and the target 90 mm deep under the patch centre."""
    import numpy as np

    xy = rng.uniform(-80.0, 80.0, (n, 2))
    if kind == "coplanar":  # the paper's mannequin data: depth replaced by zero
        z = np.zeros(n)
    else:  # an abdomen of ~150 mm radius: up to ~40 mm of depth across the patch
        z = np.sum(xy**2, axis=1) / (2 * 150.0)
    return np.c_[xy, z], np.array([[0.0, 0.0, -TARGET_DEPTH_MM]])


def _trial(rng, plan, fle_mm, outlier: bool):
    import numpy as np
    from scipy.spatial.transform import Rotation

    rotation = Rotation.random(random_state=rng).as_matrix()
    translation = rng.uniform(-500.0, 500.0, 3)
    robot = plan @ rotation.T + translation + rng.normal(0.0, fle_mm / np.sqrt(3.0), plan.shape)
    bad = None
    if outlier:
        bad = int(rng.integers(len(plan)))
        d = rng.normal(size=3)
        robot[bad] += OUTLIER_MM * d / np.linalg.norm(d)
    return rotation, translation, robot, bad


def _accuracy_rows(args, rng):
    """Table A: layouts x FLE x clean/outlier x method."""
    import numpy as np

    from perception.registration import register
    from perception.settings import RegistrationSettings
    from rtctl.bench.report import summarize

    rows = []
    for layout in ("coplanar", "curved"):
        for fle in (0.2, 0.5, 1.0):
            for outlier in (False, True):
                settings = RegistrationSettings(fle_mm=fle)
                fre = {m: [] for m in METHODS}
                tre = {m: [] for m in METHODS}
                pred = {m: [] for m in METHODS}
                refl = {m: 0 for m in METHODS}
                caught = 0
                for _ in range(args.trials):
                    plan, target = _layout(rng, layout, 9)
                    rotation, translation, robot, bad = _trial(rng, plan, fle, outlier)
                    truth = target @ rotation.T + translation
                    for m in METHODS:
                        reg = register(plan, robot, m, target, settings)
                        fre[m].append(reg.fre_mm)
                        tre[m].append(float(np.linalg.norm(reg.apply(target) - truth)))
                        pred[m].append(float(reg.predicted_tre_mm[0]))
                        refl[m] += reg.is_reflection
                        if m == "robust" and bad is not None and reg.rejected == (bad,):
                            caught += 1
                for m in METHODS:
                    t = summarize(tre[m])
                    f = summarize(fre[m])
                    rms = float(np.sqrt(np.mean(np.square(tre[m]))))
                    rows.append(
                        {
                            "layout": f"{layout}-9",
                            "fle_mm": fle,
                            "case": "outlier" if outlier else "clean",
                            "method": m,
                            "fre_p50_mm": f["p50"],
                            "fre_p99_mm": f["p99"],
                            "tre90_p50_mm": t["p50"],
                            "tre90_p99_mm": t["p99"],
                            "tre90_rms_mm": rms,
                            "predicted_tre90_mm": float(np.mean(pred[m])),
                            "reflection_rate": refl[m] / args.trials,
                            "tre90_p50_vs_paper_3mm": t["p50"] / PAPER_ACCURACY_MM,
                            "outlier_caught_rate": (caught / args.trials)
                            if (outlier and m == "robust")
                            else None,
                            "trials": args.trials,
                        }
                    )
    return rows


def _table1_rows(args, rng):
    """Table B: the paper's Table 1 protocol, coplanar markers."""
    import numpy as np

    from perception.registration import register
    from perception.settings import RegistrationSettings

    rows = []
    for n in (6, 9, 11):
        for fle in (1.0, 1.5):
            settings = RegistrationSettings(fle_mm=fle)
            mean_err = {m: [] for m in METHODS}
            tre = {m: [] for m in METHODS}
            for _ in range(args.trials):
                plan, target = _layout(rng, "coplanar", n)
                rotation, translation, robot, _ = _trial(rng, plan, fle, False)
                truth = target @ rotation.T + translation
                for m in METHODS:
                    reg = register(plan, robot, m, target, settings)
                    mean_err[m].append(float(np.mean(reg.residuals_mm)))
                    tre[m].append(float(np.linalg.norm(reg.apply(target) - truth)))
            for m in METHODS:
                paper = PAPER_TABLE1_MM[n][0 if m == "paper-svd" else 1] if m.startswith("paper") else None
                rows.append(
                    {
                        "markers": n,
                        "fle_mm": fle,
                        "method": m,
                        "mean_marker_error_mm": float(np.mean(mean_err[m])),
                        "paper_table1_mm": paper,
                        "tre90_rms_mm": float(np.sqrt(np.mean(np.square(tre[m])))),
                        "tre90_p99_mm": float(np.percentile(tre[m], 99)),
                    }
                )
    return rows


def _paper_accuracy_rows(args, rng):
    """Table C: 50 random points perturbed within 30 x 30 x 30 mm^3 (the paper's section 3.1.1)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from perception.registration import register
    from perception.settings import RegistrationSettings

    # uniform +-15 mm per axis is 15 mm RMS in 3D; the config allows FLE up to 10 mm, which still puts the
    # robust threshold (3 x FLE = 30 mm) far below the 200 mm outlier
    settings = RegistrationSettings(fle_mm=10.0)
    rows = []
    trials = max(10, args.trials // 4)
    for outlier in (False, True):
        err = {m: [] for m in METHODS}
        for _ in range(trials):
            ideal = rng.uniform(-100.0, 100.0, (50, 3))
            rotation = Rotation.random(random_state=rng).as_matrix()
            translation = rng.uniform(-500.0, 500.0, 3)
            actual = ideal @ rotation.T + translation + rng.uniform(-15.0, 15.0, ideal.shape)
            keep = np.ones(50, dtype=bool)
            if outlier:
                actual[0] += 200.0  # the paper's "one point with a big deviation"
                keep[0] = False
            truth = ideal @ rotation.T + translation
            for m in METHODS:
                reg = register(ideal, actual, m, settings=settings)
                err[m].append(float(np.mean(np.linalg.norm(reg.apply(ideal) - truth, axis=1)[keep])))
        for m in METHODS:
            rows.append(
                {
                    "case": "one 200 mm outlier" if outlier else "clean",
                    "method": m,
                    "mean_error_to_ideal_mm": float(np.mean(err[m])),
                    "p99_mm": float(np.percentile(err[m], 99)),
                    "trials": trials,
                }
            )
    return rows


def _timing_rows(rng):
    """Table D: microseconds per registration (median, p99) per method and size."""
    from scipy.spatial.transform import Rotation

    from perception.registration import register
    from perception.settings import RegistrationSettings
    from rtctl.bench.report import summarize

    settings = RegistrationSettings(fle_mm=1.0)
    rows = []
    for n in (6, 11, 50, 10_000):
        plan = rng.uniform(-100.0, 100.0, (n, 3))
        rotation = Rotation.random(random_state=rng).as_matrix()
        robot = plan @ rotation.T + 100.0 + rng.normal(0, 0.5, plan.shape)
        repeats = 200 if n <= 50 else 10
        base = None
        for m in METHODS:
            samples = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                register(plan, robot, m, settings=settings)
                samples.append((time.perf_counter() - t0) * 1e6)
            s = summarize(samples)
            if m == "paper-svd":
                base = s["p50"]
            rows.append(
                {
                    "points": n,
                    "method": m,
                    "p50_us": s["p50"],
                    "p99_us": s["p99"],
                    "vs_paper_svd": s["p50"] / base,
                }
            )
    return rows


def _breathing_signal(rng, duration_s, amplitude_mm, dt_s):
    """Irregular breathing: amplitude +-20 %, 0.2-0.33 Hz wandering, 1 mm/min drift; (k, 3) mm."""
    import numpy as np

    t = np.arange(0.0, duration_s, dt_s)
    freq = np.clip(0.265 + np.cumsum(rng.normal(0, 0.004, t.size)) * np.sqrt(dt_s), 0.2, 0.33)
    phase = 2 * np.pi * np.cumsum(freq) * dt_s
    amp = amplitude_mm * (1.0 + 0.2 * np.sin(2 * np.pi * t / 23.0 + rng.uniform(0, 6.3)))
    direction = np.array([0.15, 0.25, 1.0]) / np.linalg.norm([0.15, 0.25, 1.0])
    drift = np.outer(t / 60.0, np.array([0.6, 0.0, 0.8]))  # 1 mm per minute
    # exhale is longer than inhale: a skewed waveform in [-1, 1], not a sine
    wave = 2.0 * (0.5 * (1.0 - np.cos(phase))) ** 1.5 - 1.0
    return t, amp[:, None] * wave[:, None] * direction + drift


def _breathing_rows(args, rng):
    """Table E: residual target error under breathing for four correction modes."""
    import numpy as np

    from perception.breathing import BreathingCompensation
    from perception.settings import BreathingSettings

    loop_dt = 0.002  # 500 Hz control loop
    camera_dt = 1.0 / 40.0
    camera_delay_s = 0.03  # capture -> sample delivered (stamped with the capture time)
    latency_s = BreathingSettings().latency_s  # servo lookahead + transport, what the arm adds after us
    noise_mm = 0.2
    horizon = int(round(latency_s / loop_dt))
    rows = []
    for amplitude in (2.0, 5.0, 10.0):
        t, truth = _breathing_signal(rng, args.breathing_s + 1.0, amplitude, loop_dt)
        n = len(t) - horizon - 1
        cam_idx = np.arange(0, n, int(round(camera_dt / loop_dt)))
        samples = truth[cam_idx] + rng.normal(0, noise_mm, (len(cam_idx), 3))
        for k in rng.choice(len(cam_idx), size=len(cam_idx) // 100, replace=False):  # 1 % tracking glitches
            samples[k] += rng.normal(0, 8.0, 3)
        no_lead = BreathingSettings(latency_s=0.0, max_rate_mm_s=60.0)
        lead = BreathingSettings(max_rate_mm_s=60.0)
        modes = {
            "none": None,
            "raw latest sample": None,
            # the service's compensation (estimator, then the per-cycle ramp)
            "filtered": BreathingCompensation(no_lead, loop_dt),
            "filtered + latency prediction": BreathingCompensation(lead, loop_dt),
        }
        errors = {name: [] for name in modes}
        delivered = 0
        latest = np.zeros(3)
        for i in range(n):
            now = t[i]
            while delivered < len(cam_idx) and t[cam_idx[delivered]] + camera_delay_s <= now:
                ts = t[cam_idx[delivered]]
                latest = samples[delivered]
                for est in modes.values():
                    if est is not None:
                        est.add_sample(ts, samples[delivered])
                delivered += 1
            if now < 5.0:  # warm-up
                for est in modes.values():
                    if est is not None and delivered:
                        est.cycle(now)
                continue
            arrive = truth[i + horizon]  # where the target is when the servo target is reached
            errors["none"].append(np.linalg.norm(arrive))
            errors["raw latest sample"].append(np.linalg.norm(arrive - latest))
            for name in ("filtered", "filtered + latency prediction"):
                errors[name].append(np.linalg.norm(arrive - modes[name].cycle(now) * 1000.0))
        base = float(np.sqrt(np.mean(np.square(errors["none"]))))
        for name, e in errors.items():
            rms = float(np.sqrt(np.mean(np.square(e))))
            est = modes[name]
            rows.append(
                {
                    "amplitude_mm": amplitude,
                    "mode": name,
                    "rms_error_mm": rms,
                    "p99_error_mm": float(np.percentile(e, 99)),
                    "fraction_of_uncorrected": rms / base,
                    "rejected_samples": None if est is None else est.estimator.n_rejected,
                    "glitches_injected": len(cam_idx) // 100,
                }
            )
    return rows


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from rtctl.bench.report import print_table, write_json

    if args.trials < 10:
        raise SystemExit("--trials must be at least 10")
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    accuracy = _accuracy_rows(args, rng)
    print_table(
        f"A. TRE at a target {TARGET_DEPTH_MM:.0f} mm deep, 9 markers, {args.trials} trials per row (mm)",
        [
            "layout",
            "FLE",
            "case",
            "method",
            "FRE p50",
            "TRE p50",
            "TRE p99",
            "TRE rms",
            "pred TRE",
            "reflect",
            "p50/3mm",
        ],
        [
            [
                r["layout"],
                r["fle_mm"],
                r["case"],
                r["method"],
                r["fre_p50_mm"],
                r["tre90_p50_mm"],
                r["tre90_p99_mm"],
                r["tre90_rms_mm"],
                r["predicted_tre90_mm"],
                r["reflection_rate"],
                r["tre90_p50_vs_paper_3mm"],
            ]
            for r in accuracy
        ],
    )
    table1 = _table1_rows(args, rng)
    print_table(
        "B. The paper's Table 1 protocol (coplanar markers): mean marker error beside the paper's means (mm)",
        ["markers", "FLE", "method", "mean error", "paper Table 1", "TRE90 rms", "TRE90 p99"],
        [
            [
                r["markers"],
                r["fle_mm"],
                r["method"],
                r["mean_marker_error_mm"],
                "-" if r["paper_table1_mm"] is None else r["paper_table1_mm"],
                r["tre90_rms_mm"],
                r["tre90_p99_mm"],
            ]
            for r in table1
        ],
    )
    paper_acc = _paper_accuracy_rows(args, rng)
    print_table(
        "C. The paper's accuracy experiment: 50 points, +-15 mm uniform perturbation (mm to ideal points)",
        ["case", "method", "mean error", "p99", "trials"],
        [[r["case"], r["method"], r["mean_error_to_ideal_mm"], r["p99_mm"], r["trials"]] for r in paper_acc],
    )
    timing = _timing_rows(rng)
    print_table(
        "D. Time per registration (us, shared 2-core machine)",
        ["points", "method", "p50 us", "p99 us", "x paper-svd"],
        [[r["points"], r["method"], r["p50_us"], r["p99_us"], r["vs_paper_svd"]] for r in timing],
    )
    breathing = _breathing_rows(args, rng)
    print_table(
        f"E. Breathing: residual target error, {args.breathing_s:.0f} s of irregular breathing (mm)",
        ["amplitude", "mode", "rms", "p99", "of uncorrected", "rejected"],
        [
            [
                r["amplitude_mm"],
                r["mode"],
                r["rms_error_mm"],
                r["p99_error_mm"],
                r["fraction_of_uncorrected"],
                "-" if r["rejected_samples"] is None else r["rejected_samples"],
            ]
            for r in breathing
        ],
    )

    def pick(rows, **kw):
        return next(r for r in rows if all(r[k] == v for k, v in kw.items()))

    clean = pick(table1, markers=9, fle_mm=1.0, method="robust")["tre90_rms_mm"]
    # one 10 mm outlier at FLE 1.0: table A's coplanar rows
    a_clean = pick(accuracy, layout="coplanar-9", fle_mm=1.0, case="clean", method="robust")["tre90_rms_mm"]
    a_out = pick(accuracy, layout="coplanar-9", fle_mm=1.0, case="outlier", method="robust")["tre90_rms_mm"]
    guarded_reflections = sum(r["reflection_rate"] for r in accuracy if r["method"] in ("kabsch", "robust"))
    b5 = pick(breathing, amplitude_mm=5.0, mode="filtered + latency prediction")["fraction_of_uncorrected"]
    checks = [
        ["TRE90 rms, 9 markers, FLE 1 mm (robust) <= 1.0 mm", clean, clean <= 1.0],
        ["outlier TRE90 rms / clean (robust, FLE 1 mm) <= 1.5", a_out / a_clean, a_out / a_clean <= 1.5],
        ["guarded + robust reflection rate == 0", guarded_reflections, guarded_reflections == 0],
        ["filtered+predicted / uncorrected at 5 mm <= 0.25", b5, b5 <= 0.25],
    ]
    print_table("registration targets", ["check", "measured", "met"], checks)
    elapsed = time.perf_counter() - t0
    sys.stdout.write(f"\n(benchmark took {elapsed:.1f} s on a shared 2-core machine)\n")
    write_json(
        getattr(args, "json", None),
        {
            "benchmark": "registration",
            "trials": args.trials,
            "seed": args.seed,
            "accuracy": accuracy,
            "paper_table1": table1,
            "paper_accuracy_experiment": paper_acc,
            "timing_us": timing,
            "breathing": breathing,
            "targets": [{"check": c, "measured": m, "met": bool(ok)} for c, m, ok in checks],
            "elapsed_s": elapsed,
            "machine": "shared 2-core machine; timing varies with load",
        },
    )
    return 0
