"""Choosing the coordinate reader's two thresholds offline from a `bench speech --real` run's records.

Run the benchmark with the reader accepting everything it reads (config/examples/reader-sweep.toml:
both reader thresholds 0, so every record the reader decided holds its posterior, its coordinate and
whether pocketsphinx heard the same one), then::

    python -m speech.training.reader_sweep V.json [--max-false 1 --max-oog 2 --max-noise 0.5]

replays the reader's rule (``EmbeddingRecognizer._read_coordinate``) for every pair of thresholds on
the grid: a record the reader decided gives its coordinate when the posterior reaches the agreed
threshold (pocketsphinx heard the same) or the alone one; every other record keeps the command the run
gave it.  It prints the pairs that keep, at every condition, false commands <= --max-false % of the
command trials, out-of-grammar accepts <= --max-oog % and noise accepts <= --max-noise %, most exact
commands first and, of equal ones, the strictest.  Choose on validation speakers only.
"""

from __future__ import annotations

import argparse
import itertools

from speech.training.embedding_sweep import add_limit_arguments, read_records, tally_decisions, within_limits

GRID = (0.0, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.99, 0.995, 1.0)


def decide(rec: dict, agreed: float, alone: float) -> str | None:
    """The canonical command the engine would publish for one record at these reader thresholds."""
    if "reader_posterior" not in rec:
        return rec.get("command")
    threshold = agreed if float(rec.get("reader_agrees", 0.0)) >= 0.5 else alone
    return rec["reader_coordinate"] if float(rec["reader_posterior"]) >= threshold else None


def tally(records: list[dict], agreed: float, alone: float) -> dict:
    """Per condition: [exact, false, n] of command trials, [accepted, n] of out-of-grammar and noise."""
    return tally_decisions(records, lambda r: decide(r, agreed, alone))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_limit_arguments(ap, "bench speech --real --json files (reader-sweep.toml records)")
    args = ap.parse_args(argv)
    records = read_records(args.runs, args.system)
    if not any("reader_posterior" in r for r in records):
        print(f"no coordinate reader records of {args.system} in {', '.join(args.runs)}")  # noqa: T201
        return 2
    found = []
    for agreed, alone in itertools.product(GRID, GRID):
        if agreed > alone:
            continue  # agreeing with pocketsphinx never needs more than reading alone
        per = tally(records, agreed, alone)
        if within_limits(per, args.max_false, args.max_oog, args.max_noise):
            exact = sum(c["control"][0] + c["coordinate"][0] for c in per.values())
            found.append((exact, agreed + alone, agreed, alone, per))
    found.sort(key=lambda f: (f[0], f[1]), reverse=True)
    print(f"{len(records)} records; {len(found)} threshold pairs within the limits")  # noqa: T201
    for exact, _, agreed, alone, per in found[: args.top]:
        cells = "; ".join(
            f"{cond}: coordinate {c['coordinate'][0]}/{c['coordinate'][2]} ({c['coordinate'][1]} false), "
            f"commands false {c['control'][1] + c['coordinate'][1]}, OOG {c['out_of_grammar'][0]}/"
            f"{c['out_of_grammar'][1]}, noise {c['noise'][0]}/{c['noise'][1]}"
            for cond, c in sorted(per.items())
        )
        print(f"exact {exact}: agreed={agreed:g} alone={alone:g} | {cells}")  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
