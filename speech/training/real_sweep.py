"""Threshold choice on real speakers, offline, from `rtctl bench speech --real ... --json` records.

    rtctl bench speech --real DIR --part train --engines pocketsphinx --config PL.toml --json T.json
    python -m speech.training.real_sweep T.json --system pocketsphinx/raw --score loop_ratio_min \
        --max-false 1 --max-oog 2 --max-noise 0.5

Every record holds the command the engine would have given before its threshold (``parsed``) and
the score it is judged by (``--score``: ``confidence`` for the neural engine, ``loop_ratio_min`` for
pocketsphinx's phone loop), also for rejected clips.  A clip's outcome depends only on the threshold
of its own class (stop, motion, target, control), so totals add up over classes and the search over
the four thresholds is exhaustive on a grid: the most exact commands (control words and coordinates
together) whose false commands, out-of-grammar accepts and noise accepts stay within the limits at
every condition of the run, with stop's threshold at most the lowest other one (a stop is never held
back by a rule meant against false motion).  Choose on train or validation speakers, never on test.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys

import numpy as np

CLASSES = ("stop", "motion", "target", "control")


def class_of(language, canonical: str) -> str:
    from speech.neural import threshold_class

    return threshold_class(language.parse(canonical))


def tables(records, language, score: str, grid: np.ndarray) -> dict:
    """Per condition and class, per grid threshold: counts (exact, false, oog accepts, noise accepts);
    and per condition the number of command / oog / noise trials."""
    out: dict = {}
    for r in records:
        cond = out.setdefault(r["condition"], {"n": {"command": 0, "out_of_grammar": 0, "noise": 0},
                                               "counts": {c: np.zeros((grid.size, 4)) for c in CLASSES}})
        kind = "command" if r["kind"] in ("control", "coordinate") else r["kind"]
        cond["n"][kind] += 1
        cmd, value = r.get("parsed"), r.get(score)
        if cmd is None or value is None:
            continue
        accepted = grid <= float(value)
        col = (0 if cmd == r["truth"] else 1) if kind == "command" else (2 if kind == "out_of_grammar" else 3)
        cond["counts"][class_of(language, cmd)][:, col] += accepted
    return out


def search(tabs: dict, grid: np.ndarray, max_false: float, max_oog: float, max_noise: float):
    """The best (stop, motion, target, control) threshold indices and their totals per condition."""
    best, best_exact = None, -1.0
    n_g = grid.size
    for i_s, i_m, i_t, i_c in itertools.product(range(n_g), repeat=4):
        if grid[i_s] > min(grid[i_m], grid[i_t], grid[i_c]):
            continue
        ok, exact = True, 0.0
        for cond in tabs.values():
            c = cond["counts"]
            tot = c["stop"][i_s] + c["motion"][i_m] + c["target"][i_t] + c["control"][i_c]
            n = cond["n"]
            if (100 * tot[1] / max(1, n["command"]) > max_false or 100 * tot[2] / max(1, n["out_of_grammar"])
                    > max_oog or 100 * tot[3] / max(1, n["noise"]) > max_noise):
                ok = False
                break
            exact += tot[0] / max(1, n["command"])
        if ok and exact > best_exact:
            best, best_exact = (i_s, i_m, i_t, i_c), exact
    return best


def main(argv=None) -> int:
    from rtctl.config import load_config
    from rtctl.protocol.language import CommandLanguage

    p = argparse.ArgumentParser(
        prog="python -m speech.training.real_sweep", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("json", nargs="+", help="bench speech --real --json files (pooled)")
    p.add_argument("--system", required=True, help="engine/front end, e.g. pocketsphinx/raw")
    p.add_argument("--score", default="confidence", help="record field compared with the thresholds")
    p.add_argument(
        "--grid", default="", help="comma-separated thresholds (default: 17 quantiles of the scores)"
    )
    p.add_argument("--max-false", type=float, default=1.0, help="false commands, %% of command trials")
    p.add_argument("--max-oog", type=float, default=2.0, help="out-of-grammar accepts, %%")
    p.add_argument("--max-noise", type=float, default=0.5, help="noise-only accepts, %%")
    args = p.parse_args(argv)
    language = CommandLanguage.from_config(load_config())
    records = []
    for path in args.json:
        try:
            data = json.loads(open(path).read())
        except (OSError, ValueError) as exc:
            print(f"speech.training.real_sweep: cannot read {path}: {exc}")
            return 2
        records += [r for r in data.get("clips", []) if r.get("system") == args.system]
    if not records:
        print(f"speech.training.real_sweep: no records of {args.system} in {', '.join(args.json)}")
        return 2
    values = np.array([r[args.score] for r in records if r.get(args.score) is not None], float)
    if args.grid:
        grid = np.array(sorted(float(v) for v in args.grid.split(",")))
    else:
        grid = np.unique(np.quantile(values, np.linspace(0.0, 1.0, 17))) if values.size else np.zeros(1)
    tabs = tables(records, language, args.score, grid)
    best = search(tabs, grid, args.max_false, args.max_oog, args.max_noise)
    if best is None:
        print("speech.training.real_sweep: no thresholds on the grid meet the limits")
        return 1
    print("thresholds: " + ", ".join(f"{c} {grid[i]:.4g}" for c, i in zip(CLASSES, best, strict=True)))
    for name, cond in tabs.items():
        c = cond["counts"]
        tot = sum(c[k][i] for k, i in zip(CLASSES, best, strict=True))
        n = cond["n"]
        print(
            f"  {name}: exact {100 * tot[0] / max(1, n['command']):.1f} %, "
            f"false {100 * tot[1] / max(1, n['command']):.2f} % of {n['command']}; "
            f"out-of-grammar accepted {100 * tot[2] / max(1, n['out_of_grammar']):.2f} % of "
            f"{n['out_of_grammar']}; noise accepted {100 * tot[3] / max(1, n['noise']):.2f} % of {n['noise']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
