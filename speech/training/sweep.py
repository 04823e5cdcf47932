"""Threshold sweep of the neural recognizer over a `rtctl bench speech --json` run (tuning or validation
voices).

    rtctl bench speech --tuning --seed 2027 --engines neural --front-ends raw \
        --commands 100 --oog 50 --json T.json
    python -m speech.training.sweep T.json [--system neural/raw]
    python -m speech.training.sweep V1.json V2.json --search --split-control --at-snr 0 \
        --max-false 0.67 --max-oog 1.5 --max-twin-ratio 0.1      # the shipped choice (speech/NOTES.md)

Every clip record holds the best command's words (``heard``) and its posterior (``confidence``,
also for rejected commands), so each (targets & control, motion, stop) threshold triple, or with
``--split-control`` each (targets, control, motion, stop) tuple, is decided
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


def _prepare(records: list[dict], language) -> list[tuple]:
    """Each record parsed once: (SNR key, truth, is a stop clip, command heard or None, its category,
    confidence, member agreement, twin ratio, the run rejected it by the twin rule)."""
    from rtctl.protocol.language import CommandError, CommandKind
    from speech.neural import threshold_class

    out = []
    for r in records:
        c = None
        if r["confidence"] > 0 and r["heard"]:
            try:
                c = language.parse(r["heard"])
            except CommandError:
                c = None
        category = threshold_class(c) if c is not None else None
        stop_clip = r["truth"] is not None and language.parse(r["text"]).kind is CommandKind.STOP
        out.append(
            (
                f"{r['snr_db']:g}",
                r["truth"],
                stop_clip,
                c.canonical if c is not None else None,
                category,
                r["confidence"],
                r.get("member_agreement", 1.0),
                r.get("twin_ratio", 0.0),
                r.get("reason") == "confusable_twin",
            )
        )
    return out


def _thresholds(thresholds) -> dict[str, float]:
    """(targets & control, motion, stop) or (targets, control, motion, stop) -> per category."""
    if len(thresholds) == 3:
        a, m, st = thresholds
        return {"target": a, "control": a, "motion": m, "stop": st}
    t, c, m, st = thresholds
    return {"target": t, "control": c, "motion": m, "stop": st}


def _decide(prepared, thresholds, min_agreement: float = 0.0, max_twin_ratio: float | None = None):
    need = _thresholds(thresholds)
    out: dict[str, dict] = {}
    for snr, truth, stop_clip, heard, category, conf, agreement, twin, twin_rejected in prepared:
        e = out.setdefault(
            snr, dict.fromkeys(("n", "exact", "false", "oog", "n_oog", "stops", "stops_ok"), 0)
        )
        command = None
        if heard is not None and conf >= need[category]:
            if category == "stop":  # never held back by disagreement or a twin
                command = heard
            elif agreement >= min_agreement:
                twin_ok = not twin_rejected if max_twin_ratio is None else twin < max_twin_ratio
                command = heard if twin_ok else None
        if truth is None:
            e["n_oog"] += 1
            e["oog"] += int(command is not None)
            continue
        e["n"] += 1
        e["stops"] += int(stop_clip)
        e["stops_ok"] += int(stop_clip and command == truth)
        if command is not None:
            e["exact" if command == truth else "false"] += 1
    return {
        snr: {
            "exact_pct": 100.0 * e["exact"] / max(1, e["n"]),
            "false_pct": 100.0 * e["false"] / max(1, e["n"]),
            "oog_pct": 100.0 * e["oog"] / max(1, e["n_oog"]),
            "oog": e["oog"],
            "n_oog": e["n_oog"],
            "stops": f"{e['stops_ok']}/{e['stops']}",
        }
        for snr, e in out.items()
    }


def decide(
    records: list[dict],
    language,
    thresholds: tuple[float, ...],
    min_agreement: float = 0.0,
    max_twin_ratio: float | None = None,
) -> dict[str, dict]:
    """Per SNR: exact / false / OOG accept % and stops accepted / present, at ``thresholds`` ((targets &
    control, motion, stop) or (targets, control, motion, stop)); for every command but stop also
    ``min_agreement`` (the records' ``member_agreement``, 1.0 when absent) and, with ``max_twin_ratio``,
    the confusable-twin rule on the records' ``twin_ratio`` (None keeps the run's own twin decisions:
    only the records it rejected with reason confusable_twin stay rejected)."""
    return _decide(_prepare(records, language), thresholds, min_agreement, max_twin_ratio)


STEPS = [round(0.3 + 0.05 * k, 2) for k in range(14)]  # 0.30 .. 0.95


def fine_grid(split_control: bool = False) -> list[tuple[float, ...]]:
    """Threshold tuples on a 0.05 grid under the asymmetric policy: (targets & control, motion, stop)
    with stop <= targets & control <= motion, or with ``split_control`` (targets, control, motion,
    stop) with stop <= targets <= motion and stop <= control <= motion."""
    if not split_control:
        return [(a, m, st) for a in STEPS for m in STEPS if m >= a for st in STEPS if st <= a]
    return [
        (t, c, m, st)
        for m in STEPS
        for t in STEPS
        if t <= m
        for c in STEPS
        if c <= m
        for st in STEPS
        if st <= min(t, c)
    ]


def search(
    records,
    language,
    max_false: float,
    max_oog: float,
    top: int = 8,
    min_agreement: float = 0.0,
    max_twin_ratio: float | None = None,
    split_control: bool = False,
    at_snr: str | None = None,
):
    """The ``top`` tuples of :func:`fine_grid` with the most exact commands (at the SNR ``at_snr``, then
    over all SNRs; or over all SNRs), among those with at most ``max_false`` % false commands at every
    SNR and ``max_oog`` % out-of-grammar accepts pooled over the clips; ties go to the higher
    thresholds (fewer surprises on unseen voices)."""
    prepared = _prepare(records, language)
    scored = []
    for th in fine_grid(split_control):
        res = _decide(prepared, th, min_agreement, max_twin_ratio)
        if max(v["false_pct"] for v in res.values()) > max_false:
            continue
        if (
            100.0 * sum(v["oog"] for v in res.values()) / max(1, sum(v["n_oog"] for v in res.values()))
            > max_oog
        ):
            continue
        total = sum(v["exact_pct"] for v in res.values())
        scored.append(((res[at_snr]["exact_pct"] if at_snr in res else 0.0, total), th))
    scored.sort(key=lambda x: (-x[0][0], -x[0][1], tuple(-t for t in x[1])))
    return [th for _, th in scored[:top]]


def main(argv: list[str] | None = None) -> int:
    from rtctl.config import load_config
    from rtctl.protocol.language import CommandLanguage

    p = argparse.ArgumentParser(prog="python -m speech.training.sweep", description=__doc__.splitlines()[0])
    p.add_argument("json", nargs="+", help="`rtctl bench speech --json` files (their clips are pooled)")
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
        "--split-control",
        action="store_true",
        help="search targets and control words apart: (targets, control, motion, stop)",
    )
    p.add_argument("--at-snr", default=None, help="rank by the exact commands at this SNR (dB) first")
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
    runs = []
    for f in args.json:
        try:
            with open(f) as fh:
                runs.append(json.load(fh))
        except (OSError, ValueError) as exc:  # missing, unreadable or not JSON: a sentence, not a traceback
            print(f"python -m speech.training.sweep: cannot read {f}: {exc}")  # noqa: T201
            return 2
        if not isinstance(runs[-1], dict) or not isinstance(runs[-1].get("clips"), list):
            print(  # noqa: T201
                f"python -m speech.training.sweep: {f} is not a `rtctl bench speech --json` file (no clips)"
            )
            return 2
    data = runs[0]
    records = [r for run in runs for r in run["clips"] if r["system"] == args.system]
    if not records:
        print(f"no clips of {args.system} in {', '.join(args.json)}")  # noqa: T201
        return 2
    language = CommandLanguage.from_config(load_config(args.config))
    voices = data.get("voice_set") or ("held-out" if data.get("held_out") else "tuning")
    names = "targets / control / motion / stop" if args.split_control else "targets & control / motion / stop"
    print(f"{', '.join(args.json)} ({voices} voices): thresholds {names},")  # noqa: T201
    print("then per SNR exact / false / OOG accept % (stops accepted)")  # noqa: T201
    grid = (
        search(
            records,
            language,
            args.max_false,
            args.max_oog,
            min_agreement=args.min_agreement,
            max_twin_ratio=args.max_twin_ratio,
            split_control=args.split_control,
            at_snr=f"{float(args.at_snr):g}" if args.at_snr is not None else None,
        )
        if args.search
        else GRID
    )
    if args.search:
        print(  # noqa: T201
            f"best of the fine grid with <= {args.max_false:g} % false at every SNR and <= "
            f"{args.max_oog:g} % out-of-grammar accepts pooled (most exact first):"
        )
    prepared = _prepare(records, language)  # parsed once for every printed row
    for th in grid:
        res = _decide(prepared, th, args.min_agreement, args.max_twin_ratio)
        cells = "  ".join(
            f"{s} dB {v['exact_pct']:.1f}/{v['false_pct']:.2f}/{v['oog_pct']:.1f} ({v['stops']})"
            for s, v in res.items()
        )
        worst = max(v["false_pct"] for v in res.values())
        oog = 100.0 * sum(v["oog"] for v in res.values()) / max(1, sum(v["n_oog"] for v in res.values()))
        print("/".join(f"{t:.2f}" for t in th) + f"  {cells}  max false {worst:.2f}  OOG pooled {oog:.2f}")  # noqa: T201
    return 0


if __name__ == "__main__":
    sys.exit(main())
