"""Choosing the embedding engine's thresholds offline from a `bench speech --real` run's records.

Run the benchmark with the embedding engine at thresholds that make it record everything the decision
reads (every posterior, the word verifier's agreement, and whether pocketsphinx decodes the control word
the classifier prefers; config/examples/embedding-sweep.toml), then::

    python -m speech.training.embedding_sweep V.json [--max-false 1 --max-oog 2 --max-noise 0.5]

replays the engine's decision (speech/embedding.py) for every threshold combination on the grid and
prints the ones that keep, at every condition of the run, false commands <= --max-false % of the
command trials, out-of-grammar accepts <= --max-oog % and noise accepts <= --max-noise %, best first
(most exact commands over all conditions).  Stop's threshold is never above the others' (the
asymmetric policy).  go / confirm's threshold is held at ``--go`` (default: the shipped one), not swept:
the false go's come from pieces the listen path cuts (a coordinate's "golf" -> go), which these
whole-clip records do not have.  Choose on validation speakers only; measure the choice on the test
part once, through the speech node (``--listen``) as well.
"""

from __future__ import annotations

import argparse
import itertools
import json

from rtctl.protocol.language import CONTROL_WORDS, CommandError, CommandKind, CommandLanguage
from speech.embedding import COORDINATE, agreement_may_accept, classes, threshold_kind
from speech.settings import EmbeddingRecognizerSettings

GRID = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 0.97, 0.99)
WORD_GRID = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
AGREED_GRID = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 1.0)  # 1.0: never on the decoder's agreement


def _best(p: dict, by_cmd: dict, language) -> str:
    """The winning class with the phrases of one command added up (the engine's rule): a control
    phrase (the first of its command), or coordinate / garbage / noise."""
    scores = {c: q for c, q in p.items() if c not in CONTROL_WORDS}
    first = {}
    for c in sorted(CONTROL_WORDS):
        first.setdefault(language.parse(c).canonical, c)
    scores.update({first[k]: q for k, q in by_cmd.items()})
    return max(scores, key=scores.__getitem__)


def decide(rec: dict, t: dict, language: CommandLanguage) -> str | None:
    """The canonical command the engine would accept for one record at thresholds ``t`` (stop, motion,
    control, target, word, agreed), or None.  ``decoder_agrees`` is in a record when the run consulted
    pocketsphinx (a control word below its threshold): a record without it counts as no agreement."""
    p = {c: float(rec.get(f"p_{c}", 0.0)) for c in classes()}
    by_cmd: dict[str, float] = {}
    for c in CONTROL_WORDS:
        k = language.parse(c).canonical
        by_cmd[k] = by_cmd.get(k, 0.0) + p[c]
    stop = language.parse("stop").canonical
    if by_cmd[stop] >= t["stop"]:
        return stop
    best = _best(p, by_cmd, language)
    if best in CONTROL_WORDS:
        cmd = language.parse(best)
        conf = by_cmd[cmd.canonical]
        if conf >= t.get(threshold_kind(cmd), t["motion"]):  # no "go" in t: go held to motion's
            return cmd.canonical
        agreed = (agreement_may_accept(cmd) and conf >= t.get("agreed", 1.0)
                  and float(rec.get("decoder_agrees", 0.0)) >= 0.5)
        return cmd.canonical if agreed else None
    if best == COORDINATE and p[COORDINATE] >= t["target"]:
        try:
            cmd = language.parse(rec.get("heard") or "")
        except CommandError:
            return None
        if cmd.kind is CommandKind.TARGET and float(rec.get("word_agreement", 0.0)) >= t["word"]:
            return cmd.canonical
    return None


def tally(records: list[dict], t: dict, language) -> dict:
    """Per condition: exact / false of command trials, accepts of out-of-grammar and noise (counts, n)."""
    return tally_decisions(records, lambda r: decide(r, t, language))


def tally_decisions(records: list[dict], decide_one) -> dict:
    """:func:`tally` for any replayed rule: ``decide_one(record)`` -> the canonical command or None."""
    out: dict = {}
    for r in records:
        c = out.setdefault(r["condition"], {"control": [0, 0, 0], "coordinate": [0, 0, 0],
                                            "out_of_grammar": [0, 0], "noise": [0, 0]})
        got = decide_one(r)
        row = c[r["kind"]]
        if r["kind"] in ("control", "coordinate"):
            row[0] += got == r["truth"]
            row[1] += got is not None and got != r["truth"]
            row[2] += 1
        else:
            row[0] += got is not None
            row[1] += 1
    return out


def _columns(records: list[dict], language) -> dict:
    """Per record, what the decision needs (numpy arrays): the vectorised form of :func:`decide`."""
    import numpy as np

    stop = language.parse("stop").canonical
    kinds = {"motion": 0, "control": 1, "stop": 2, "go": 3}
    col = {k: [] for k in ("p_stop", "best_kind", "best_conf", "best_cmd", "coord_ok", "p_coord", "word",
                           "coord_cmd", "cond", "kind", "truth", "agrees")}
    for r in records:
        p = {c: float(r.get(f"p_{c}", 0.0)) for c in classes()}
        by_cmd: dict[str, float] = {}
        for c in CONTROL_WORDS:
            k = language.parse(c).canonical
            by_cmd[k] = by_cmd.get(k, 0.0) + p[c]
        best = _best(p, by_cmd, language)
        col["p_stop"].append(by_cmd[stop])
        if best in CONTROL_WORDS:
            cmd = language.parse(best)
            col["best_kind"].append(kinds[threshold_kind(cmd)])
            col["best_conf"].append(by_cmd[cmd.canonical])
            col["best_cmd"].append(cmd.canonical)
        else:
            col["best_kind"].append(-1)
            col["best_conf"].append(0.0)
            col["best_cmd"].append(None)
        target = None
        if best == COORDINATE:
            try:
                cmd = language.parse(r.get("heard") or "")
                target = cmd.canonical if cmd.kind is CommandKind.TARGET else None
            except CommandError:
                target = None
        col["coord_ok"].append(target is not None)
        col["coord_cmd"].append(target)
        col["p_coord"].append(p[COORDINATE])
        col["word"].append(float(r.get("word_agreement", 0.0)))
        may = best in CONTROL_WORDS and agreement_may_accept(language.parse(best))
        col["agrees"].append(float(r.get("decoder_agrees", 0.0)) if may else 0.0)
        col["cond"].append(r["condition"])
        col["kind"].append(r["kind"])
        col["truth"].append(r["truth"])
    text = ("best_cmd", "coord_cmd", "truth", "cond", "kind")
    out = {k: np.asarray(v, dtype=object if k in text else float) for k, v in col.items()}
    out["stop"] = stop
    return out


def tally_fast(cols: dict, t: dict) -> dict:
    """:func:`tally` on the columns of :func:`_columns`."""
    import numpy as np

    stop_hit = cols["p_stop"] >= t["stop"]
    thr = np.select([cols["best_kind"] == 0, cols["best_kind"] == 1, cols["best_kind"] == 2,
                     cols["best_kind"] == 3],
                    [t["motion"], t["control"], t["stop"], t.get("go", t["motion"])], 2.0)
    agreed = (cols["best_conf"] >= t.get("agreed", 1.0)) & (cols["agrees"] >= 0.5)
    ctrl_hit = ~stop_hit & (cols["best_kind"] >= 0) & ((cols["best_conf"] >= thr) | agreed)
    coord_hit = (~stop_hit & cols["coord_ok"].astype(bool) & (cols["p_coord"] >= t["target"])
                 & (cols["word"] >= t["word"]))
    got = np.where(stop_hit, cols["stop"], np.where(ctrl_hit, cols["best_cmd"],
                                                    np.where(coord_hit, cols["coord_cmd"], None)))
    accepted = stop_hit | ctrl_hit | coord_hit
    right = accepted & (got == cols["truth"])
    out = {}
    for cond in sorted(set(cols["cond"])):
        m = cols["cond"] == cond
        c = {}
        for kind in ("control", "coordinate"):
            k = m & (cols["kind"] == kind)
            c[kind] = [int(right[k].sum()), int((accepted & ~right)[k].sum()), int(k.sum())]
        for kind in ("out_of_grammar", "noise"):
            k = m & (cols["kind"] == kind)
            c[kind] = [int(accepted[k].sum()), int(k.sum())]
        out[cond] = c
    return out


def add_limit_arguments(ap: argparse.ArgumentParser, runs_help: str) -> None:
    """The arguments every offline threshold sweep takes: the runs, the system, the limits, --top."""
    ap.add_argument("runs", nargs="+", help=runs_help)
    ap.add_argument("--system", default="embedding/raw")
    ap.add_argument("--max-false", type=float, default=1.0, help="%% of command trials, every condition")
    ap.add_argument("--max-oog", type=float, default=2.0)
    ap.add_argument("--max-noise", type=float, default=0.5)
    ap.add_argument("--top", type=int, default=10)


def read_records(paths: list[str], system: str) -> list[dict]:
    """The per-trial records of ``system`` in these `bench speech --real --json` files."""
    records = []
    for path in paths:
        with open(path) as fh:
            records += [r for r in json.load(fh)["clips"] if r["system"] == system]
    return records


def within_limits(per: dict, max_false: float, max_oog: float, max_noise: float) -> bool:
    """Whether a tally (:func:`tally`) keeps every condition's false commands, out-of-grammar and noise
    accepts (% of their trials) within the limits."""
    for c in per.values():
        n_cmd = c["control"][2] + c["coordinate"][2]
        if 100.0 * (c["control"][1] + c["coordinate"][1]) / max(1, n_cmd) > max_false:
            return False
        if 100.0 * c["out_of_grammar"][0] / max(1, c["out_of_grammar"][1]) > max_oog:
            return False
        if 100.0 * c["noise"][0] / max(1, c["noise"][1]) > max_noise:
            return False
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_limit_arguments(ap, "bench speech --real --json files (embedding engine records)")
    ap.add_argument("--go", type=float, default=None,
                    help="go / confirm's threshold, held fixed (default: the shipped min_confidence_go); "
                    "not swept: its false accepts come from the listen path's pieces, which whole clips lack")
    args = ap.parse_args(argv)
    language = CommandLanguage()
    if args.go is None:
        args.go = EmbeddingRecognizerSettings().min_confidence_go
    records = read_records(args.runs, args.system)
    if not records or "p_stop" not in records[0]:
        print(f"no embedding records of {args.system} in {', '.join(args.runs)}")  # noqa: T201
        return 2
    cols = _columns(records, language)
    found = []
    grid = itertools.product(GRID, GRID, GRID, GRID, WORD_GRID, AGREED_GRID)
    for stop, motion, control, target, word, agreed in grid:
        if stop > min(motion, control) or (agreed < 1.0 and agreed >= max(motion, control)):
            continue  # stop strictly easiest; an agreement threshold above both others changes nothing
        t = {"stop": stop, "motion": motion, "control": control, "target": target, "word": word,
             "agreed": agreed, "go": args.go}
        per = tally_fast(cols, t)
        if within_limits(per, args.max_false, args.max_oog, args.max_noise):
            exact = sum(c["control"][0] + c["coordinate"][0] for c in per.values())
            found.append((exact, -stop, t, per))
    found.sort(key=lambda f: (f[0], f[1]), reverse=True)
    print(f"{len(records)} records; {len(found)} threshold sets within the limits")  # noqa: T201
    for exact, _, t, per in found[: args.top]:
        cells = "; ".join(
            f"{cond}: control {c['control'][0]}/{c['control'][2]} ({c['control'][1]} false), coordinate "
            f"{c['coordinate'][0]}/{c['coordinate'][2]} ({c['coordinate'][1]} false), OOG "
            f"{c['out_of_grammar'][0]}/{c['out_of_grammar'][1]}, noise {c['noise'][0]}/{c['noise'][1]}"
            for cond, c in sorted(per.items())
        )
        print(f"exact {exact}: " + " ".join(f"{k}={v:g}" for k, v in t.items()) + f" | {cells}")  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
