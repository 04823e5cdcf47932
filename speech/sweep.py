"""Threshold sweep of the neural recognizer over a `rtctl bench speech --json` run (tuning or validation voices).

    rtctl bench speech --tuning --seed 2027 --engines neural --front-ends raw \
        --commands 100 --oog 50 --json T.json
    python -m speech.sweep T.json [--system neural/raw]

Every clip record holds the best command's words (``heard``) and its posterior (``confidence``,
also for rejected commands), so each (targets & control, motion, stop) threshold triple is decided
offline: exact / false / out-of-grammar accepts % per SNR, and the stops accepted.  Thresholds
are chosen on tuning (or `--validation`: never-trained espeak-ng voices) clips, never on a held-out run.
"""

from __future__ import annotations

import argparse
import json
import sys

GRID = [
    (0.3, 0.3, 0.3),
    (0.5, 0.5, 0.5),
    (0.7, 0.7, 0.5),
    (0.8, 0.8, 0.5),
    (0.8, 0.85, 0.7),
    (0.85, 0.85, 0.8),
    (0.85, 0.9, 0.8),
    (0.87, 0.9, 0.8),
    (0.9, 0.9, 0.8),
    (0.9, 0.9, 0.9),
    (0.95, 0.95, 0.9),
]


def decide(
    records: list[dict],
    language,
    thresholds: tuple[float, float, float],
    min_agreement: float = 0.0,
    max_twin_ratio: float | None = None,
) -> dict[str, dict]:
    """Per SNR: exact / false / OOG accept % and stops accepted / present, at ``thresholds`` (and, for
    every command but stop, ``min_agreement``: the records' ``member_agreement``, 1.0 when absent;
    with ``max_twin_ratio``, a command whose ``twin_ratio`` reaches it is rejected: the confusable-twin
    rule; None keeps the run's own decisions on that rule, i.e. drops only the records it rejected)."""
    from rtctl.language import CommandError, CommandKind

    t_any, t_motion, t_stop = thresholds
    out: dict[str, dict] = {}
    for r in records:
        e = out.setdefault(
            f"{r['snr_db']:g}", dict.fromkeys(("n", "exact", "false", "oog", "n_oog", "stops", "stops_ok"), 0)
        )
        command = None
        if r["confidence"] > 0 and r["heard"]:
            try:
                c = language.parse(r["heard"])
            except CommandError:
                c = None
            if c is not None:
                need = t_stop if c.kind is CommandKind.STOP else t_motion if c.moves_arm else t_any
                agrees = c.kind is CommandKind.STOP or r.get("member_agreement", 1.0) >= min_agreement
                if max_twin_ratio is None:
                    twin_ok = r.get("reason") != "confusable_twin"
                else:  # as the recognizer: a stop is never held back by a twin
                    twin_ok = c.kind is CommandKind.STOP or r.get("twin_ratio", 0.0) < max_twin_ratio
                command = c.canonical if r["confidence"] >= need and agrees and twin_ok else None
        if r["truth"] is None:
            e["n_oog"] += 1
            e["oog"] += int(command is not None)
            continue
        e["n"] += 1
        stop = language.parse(r["text"]).kind is CommandKind.STOP
        e["stops"] += int(stop)
        e["stops_ok"] += int(stop and command == r["truth"])
        if command is not None:
            e["exact" if command == r["truth"] else "false"] += 1
    return {
        snr: {
            "exact_pct": 100.0 * e["exact"] / max(1, e["n"]),
            "false_pct": 100.0 * e["false"] / max(1, e["n"]),
            "oog_pct": 100.0 * e["oog"] / max(1, e["n_oog"]),
            "stops": f"{e['stops_ok']}/{e['stops']}",
        }
        for snr, e in out.items()
    }


def fine_grid() -> list[tuple[float, float, float]]:
    """Triples on a 0.05 grid with stop <= targets & control <= motion (the asymmetric policy)."""
    steps = [round(0.3 + 0.05 * k, 2) for k in range(14)]  # 0.30 .. 0.95
    return [(a, m, st) for a in steps for m in steps if m >= a for st in steps if st <= a]


def search(
    records,
    language,
    max_false: float,
    max_oog: float,
    top: int = 8,
    min_agreement: float = 0.0,
    max_twin_ratio: float | None = None,
):
    """The ``top`` triples of :func:`fine_grid` with the most exact commands over all SNRs, among those
    with at most ``max_false`` % false commands at every SNR and ``max_oog`` % out-of-grammar accepts
    pooled over the SNRs; ties go to the higher thresholds (fewer surprises on unseen voices)."""
    scored = []
    for th in fine_grid():
        res = decide(records, language, th, min_agreement, max_twin_ratio)
        if max(v["false_pct"] for v in res.values()) > max_false:
            continue
        if sum(v["oog_pct"] for v in res.values()) / len(res) > max_oog:
            continue
        scored.append((sum(v["exact_pct"] for v in res.values()), th))
    scored.sort(key=lambda x: (-x[0], tuple(-t for t in x[1])))
    return [th for _, th in scored[:top]]


def main(argv: list[str] | None = None) -> int:
    from rtctl.config import load_config
    from rtctl.language import CommandLanguage

    p = argparse.ArgumentParser(prog="python -m speech.sweep", description=__doc__.splitlines()[0])
    p.add_argument("json", help="a `rtctl bench speech --json` file")
    p.add_argument("--system", default="neural/raw")
    p.add_argument("--config", default=None, help="TOML override file (the language)")
    p.add_argument(
        "--search",
        action="store_true",
        help="search a finer grid: the triples with the most exact commands under --max-false and --max-oog",
    )
    p.add_argument("--max-false", type=float, default=1.0, help="false commands %% allowed at every SNR")
    p.add_argument("--max-oog", type=float, default=2.0, help="out-of-grammar accepts %% allowed, pooled")
    p.add_argument(
        "--min-agreement",
        type=float,
        default=0.0,
        help="also reject a command (not stop) that one network alone gives less posterior than this",
    )
    p.add_argument(
        "--max-twin-ratio",
        type=float,
        default=None,
        help="reject a command whose confusable twin has this share of its posterior (records' twin_ratio); "
        "default: as the run decided",
    )
    args = p.parse_args(argv)
    data = json.loads(open(args.json).read())
    records = [r for r in data["clips"] if r["system"] == args.system]
    if not records:
        print(f"no clips of {args.system} in {args.json}")  # noqa: T201
        return 2
    language = CommandLanguage.from_config(load_config(args.config))
    voices = data.get("voice_set") or ("held-out" if data.get("held_out") else "tuning")
    print(f"{args.json} ({voices} voices): thresholds targets & control / motion / stop,")  # noqa: T201
    print("then per SNR exact / false / OOG accept % (stops accepted)")  # noqa: T201
    grid = (
        search(records, language, args.max_false, args.max_oog, min_agreement=args.min_agreement,
               max_twin_ratio=args.max_twin_ratio)
        if args.search
        else GRID
    )
    if args.search:
        print(f"best of the fine grid with <= {args.max_false:g} % false at every SNR and <= "  # noqa: T201
              f"{args.max_oog:g} % out-of-grammar accepts pooled (most exact first):")
    for th in grid:
        res = decide(records, language, th, args.min_agreement, args.max_twin_ratio)
        cells = "  ".join(
            f"{s} dB {v['exact_pct']:.0f}/{v['false_pct']:.0f}/{v['oog_pct']:.0f} ({v['stops']})"
            for s, v in res.items()
        )
        worst = max(v["false_pct"] for v in res.values())
        print(f"{th[0]:.2f}/{th[1]:.2f}/{th[2]:.2f}  {cells}  max false {worst:.1f}")  # noqa: T201
    return 0


if __name__ == "__main__":
    sys.exit(main())
