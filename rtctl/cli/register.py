"""`rtctl register`: a plan -> robot base registration.

Offline, from two CSV files of corresponding markers (x, y, z in mm, one point
per line, same order, an optional header line)::

    rtctl register --from-files config/plans/markers_plan.csv config/plans/markers_robot_demo.csv \\
        --plan config/plans/demo_plan.toml --method robust --json

prints one JSON object: ``rotation`` (3 x 3, plan to robot), ``translation_mm``,
``fre_mm``, ``predicted_tre_mm`` (one per target), ``method``, ``rejected``
(indices of outlier markers), ``warnings``, plus ``residuals_mm``,
``targets_base_m`` (targets in the robot base frame, metres, for the motion
code) and the figures behind them.  Bad input (corrupt CSV, mismatched
counts, NaN, degenerate markers) is a message on stderr and exit code 2.

``--teach`` touches the markers with the arm in freedrive (rtctl.teach)
adapter; the acquisition logic is :class:`perception.acquisition.MarkerAcquisition`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

EXIT_BAD_INPUT = 2


class PointsFileError(ValueError):
    """A points CSV that cannot be read; the message names the file and line."""


def read_points_csv(path: str | Path) -> list[list[float]]:
    """Read ``x,y,z`` rows (mm) from a CSV file; a first non-numeric line is a header.

    Raises
    ------
    PointsFileError
        missing file, a row without exactly 3 fields, a non-number, NaN or infinity, no points.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PointsFileError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PointsFileError(f"{path}: cannot read ({exc})") from None
    points: list[list[float]] = []
    seen_row = False
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or all(not c.strip() for c in row):
            continue
        cells = [c.strip() for c in row]
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if not seen_row:  # the header
                seen_row = True
                continue
            raise PointsFileError(f"{path}:{lineno}: {','.join(cells)!r} is not three numbers") from None
        seen_row = True
        if len(values) != 3:
            raise PointsFileError(f"{path}:{lineno}: expected 3 values x,y,z (mm), got {len(values)}")
        if not all(math.isfinite(v) for v in values):
            raise PointsFileError(f"{path}:{lineno}: NaN or infinity in {cells}")
        points.append(values)
    if not points:
        raise PointsFileError(f"{path}: no points")
    return points


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--from-files",
        nargs=2,
        metavar=("PLAN.csv", "ROBOT.csv"),
        help="corresponding markers, x,y,z mm per line",
    )
    src.add_argument(
        "--teach",
        action="store_true",
        help="touch the markers with the arm ([arm] host) in freedrive; type mark / redo K / accept / quit",
    )
    parser.add_argument("--markers", metavar="PLAN.csv",
                        help="planned markers to touch, in order (--teach; default [perception.tracking])")
    parser.add_argument("--out", metavar="FILE", help="write the accepted registration JSON here (--teach)")
    parser.add_argument("--targets", metavar="TARGETS.csv", help="plan-frame targets (mm) for predicted TRE")
    parser.add_argument("--plan", metavar="PLAN.toml", help="take the targets from a plan file instead")
    parser.add_argument(
        "--method",
        choices=["paper-svd", "paper-iterative", "kabsch", "robust"],
        help="registration method (default: [perception.registration] method, shipped as robust)",
    )
    parser.add_argument(
        "--fle-mm", type=float, help="fiducial localisation error prior, mm (default from config)"
    )
    parser.add_argument("--config", metavar="FILE", help="config override file (TOML)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _fail(message: str) -> int:
    sys.stderr.write(f"rtctl register: error: {message}\n")
    return EXIT_BAD_INPUT


def _teach(args: argparse.Namespace, config) -> int:
    """`rtctl register --teach`: touch the markers on the arm ([arm] host), type mark / accept."""
    import json
    import sys

    from perception.acquisition import AcquisitionError
    from rtctl.arm import ArmError
    from rtctl.protocol.plan import PlanError, load_plan
    from rtctl.teach import TeachAborted, acquire_registration
    from safety.audit import AuditError, AuditLog, AuditWriter

    try:
        markers = (
            read_points_csv(args.markers) if args.markers else config.perception.tracking.markers_plan_mm
        )
        targets = load_plan(args.plan, config.template).target_points_mm() if args.plan else None
    except (PointsFileError, PlanError) as exc:
        return _fail(str(exc))

    def read_line():
        line = sys.stdin.readline()
        return line if line else None

    def write(text: str) -> None:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()

    try:  # the service's audit log: a teach session is part of the procedure's record
        audit = AuditWriter(AuditLog(config.safety.audit_path))
    except (AuditError, OSError) as exc:
        return _fail(f"cannot open the audit log: {exc}")
    try:
        reg = acquire_registration(config, markers, targets, read_line, write, audit=audit)
    except (ArmError, TeachAborted, AcquisitionError) as exc:
        return _fail(str(exc))
    finally:
        audit.close()
        if audit.error is not None:
            sys.stderr.write(f"rtctl register: the audit log failed: {audit.error}\n")
    data = reg.to_dict()
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(data, fh, indent=2)
        write(f"registration written to {args.out}")
    if args.json:
        write(json.dumps(data))
    return 0


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from perception.registration import RegistrationError, register
    from rtctl.config import ConfigError, load_config
    from rtctl.protocol.plan import PlanError, load_plan

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return _fail(str(exc))
    if args.teach:
        return _teach(args, config)
    settings = config.perception.registration
    if args.fle_mm is not None:
        if not (math.isfinite(args.fle_mm) and 0.0 < args.fle_mm <= 10.0):
            return _fail(f"--fle-mm must be in (0, 10] mm, got {args.fle_mm}")
        settings = settings.model_copy(update={"fle_mm": args.fle_mm})
    if args.targets and args.plan:
        return _fail("give --targets or --plan, not both")
    target_names: list[str] | None = None
    try:
        plan_pts = read_points_csv(args.from_files[0])
        robot_pts = read_points_csv(args.from_files[1])
        targets = read_points_csv(args.targets) if args.targets else None
        if args.plan:
            plan = load_plan(args.plan, config.template)
            targets = plan.target_points_mm().tolist()
            target_names = [t.name for t in plan.targets()]
    except (PointsFileError, PlanError) as exc:
        return _fail(str(exc))
    if len(plan_pts) != len(robot_pts):
        return _fail(
            f"{args.from_files[0]} has {len(plan_pts)} markers but "
            f"{args.from_files[1]} has {len(robot_pts)}: "
            "the files must list the same markers in the same order"
        )
    try:
        reg = register(plan_pts, robot_pts, args.method, targets, settings)
    except RegistrationError as exc:
        return _fail(f"{exc.code}: {exc}")

    out = reg.to_dict()
    out["targets_base_m"] = (reg.apply(np.asarray(targets)) / 1000.0).tolist() if targets else []
    if target_names is not None:
        out["target_names"] = target_names
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
        return 0
    rot = np.asarray(out["rotation"])
    lines = [
        f"method {reg.method}: {reg.n_used} of {len(plan_pts)} markers used, rejected {list(reg.rejected)}",
        "rotation (plan -> robot):",
        *("  " + " ".join(f"{v:+.6f}" for v in row) for row in rot),
        "translation_mm: " + " ".join(f"{v:+.3f}" for v in reg.translation_mm),
        f"FRE {reg.fre_mm:.3f} mm (FLE prior {reg.fle_mm} mm)",
    ]
    if len(reg.predicted_tre_mm):
        tre = reg.predicted_tre_mm
        lines.append(
            f"predicted TRE at {len(tre)} targets: median {np.median(tre):.3f} mm, max {tre.max():.3f} mm"
        )
    lines += [f"warning: {w}" for w in reg.warnings]
    sys.stdout.write("\n".join(lines) + "\n")
    return 0
