"""`rtctl audit verify FILE` / `rtctl audit show FILE`: check and read an audit log."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="audit_action", metavar="ACTION", required=True)
    v = sub.add_parser("verify", help="check parse, sequence continuity and the hash chain; exit 1 on errors")
    v.add_argument("file")
    v.add_argument("--json", action="store_true", help="print the report as JSON")
    s = sub.add_parser("show", help="print records (one line each)")
    s.add_argument("file")
    s.add_argument(
        "--kind", action="append", help="only this kind (repeatable): command, refusal, transition, ..."
    )
    s.add_argument("--last", type=int, default=0, help="only the last N records")


def run(args: argparse.Namespace) -> int:
    from safety.audit import read_records, verify_file

    if args.audit_action == "verify":
        report = verify_file(args.file)
        if args.json:
            out = dict(vars(report))
            out["ok"] = report.ok
            print(json.dumps(out, indent=2))
        else:
            print(f"{report.path}: {report.records} records, seq {report.first_seq}..{report.last_seq}")
            print("  kinds: " + ", ".join(f"{k}={n}" for k, n in sorted(report.kinds.items())))
            if report.torn_tail_bytes:
                print(
                    f"  torn last line of {report.torn_tail_bytes} bytes (unacknowledged, trimmed on reopen)"
                )
            for e in report.errors:
                print(f"  ERROR {e}")
            print("  OK" if report.ok else f"  FAILED ({len(report.errors)} errors)")
        return 0 if report.ok else 1
    try:
        records = list(read_records(args.file))
    except (OSError, ValueError) as exc:
        print(f"cannot read {args.file}: {exc}")
        return 1
    if args.kind:
        records = [r for r in records if r.get("kind") in args.kind]
    if args.last > 0:
        records = records[-args.last :]
    for r in records:
        print(f"{r['seq']:>7} {r['time_s']:.3f} {r['kind']:<10} {r['code']:<24} {r['message']}")
    return 0
