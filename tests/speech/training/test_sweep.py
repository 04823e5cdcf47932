"""speech.training.sweep: thresholds decided offline from a benchmark's per-clip records."""

import json

from speech.training import sweep


def _rec(snr, truth, text, heard, confidence):
    return {"snr_db": snr, "truth": truth, "text": text, "heard": heard, "confidence": confidence,
            "system": "neural/raw"}


RECORDS = [
    _rec(20.0, "AB3", "alpha bravo three", "alpha bravo three", 0.95),  # right, sure
    _rec(20.0, "AB3", "alpha bravo three", "alpha delta three", 0.6),  # wrong, unsure
    _rec(20.0, "stop", "stop", "stop", 0.75),  # a stop at middling confidence
    _rec(20.0, "go", "go", "go", 0.88),  # motion
    _rec(20.0, None, "path", "back", 0.7),  # out of grammar heard as a command
    _rec(20.0, None, "", "", 0.0),  # noise, nothing heard
]


def test_decide_applies_the_asymmetric_thresholds(language):
    low = sweep.decide(RECORDS, language, (0.5, 0.5, 0.5))["20"]
    assert (low["exact_pct"], low["false_pct"], low["oog_pct"], low["stops"]) == (75.0, 25.0, 50.0, "1/1")
    high = sweep.decide(RECORDS, language, (0.85, 0.9, 0.7))["20"]
    assert (high["exact_pct"], high["false_pct"], high["oog_pct"], high["stops"]) == (50.0, 0.0, 0.0, "1/1")


def test_main_prints_one_row_per_grid_point(tmp_path, capsys):
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"held_out": False, "clips": RECORDS}))
    assert sweep.main([str(f)]) == 0
    out = capsys.readouterr().out
    assert "tuning voices" in out and out.count("max false") == len(sweep.GRID)
    assert sweep.main([str(f), "--system", "pocketsphinx/raw"]) == 2


def test_min_agreement_rejects_disputed_commands_but_never_stop(language):
    records = [dict(r, member_agreement=0.3) for r in RECORDS]
    off = sweep.decide(records, language, (0.5, 0.5, 0.5))["20"]
    assert off == sweep.decide(RECORDS, language, (0.5, 0.5, 0.5))["20"]  # 0 = off; absent = 1.0
    on = sweep.decide(records, language, (0.5, 0.5, 0.5), min_agreement=0.5)["20"]
    # every command but the stop is disputed: only the stop is still accepted
    assert (on["exact_pct"], on["false_pct"], on["oog_pct"], on["stops"]) == (25.0, 0.0, 0.0, "1/1")


def test_twin_ratio_rejects_a_five_that_may_be_a_nine(language):
    nine_as_five = dict(_rec(0.0, "AB9", "alpha bravo nine", "alpha bravo five", 0.85), twin_ratio=0.2)
    true_five = dict(_rec(0.0, "CD5", "charlie delta five", "charlie delta five", 0.9), twin_ratio=0.01)
    rejected = dict(nine_as_five, reason="confusable_twin")  # what a run with the rule on recorded
    records = [nine_as_five, true_five]
    off = sweep.decide(records, language, (0.5, 0.5, 0.5))["0"]
    assert (off["exact_pct"], off["false_pct"]) == (50.0, 50.0)  # records without the rule's reason
    on = sweep.decide(records, language, (0.5, 0.5, 0.5), max_twin_ratio=0.1)["0"]
    assert (on["exact_pct"], on["false_pct"]) == (50.0, 0.0)
    assert sweep.decide([rejected, true_five], language, (0.5, 0.5, 0.5))["0"]["false_pct"] == 0.0
    # a lenient ratio re-admits what the run rejected
    assert (
        sweep.decide([rejected, true_five], language, (0.5, 0.5, 0.5), max_twin_ratio=0.5)["0"]["false_pct"]
        == 50.0
    )


def test_split_control_search_ranks_by_the_chosen_snr(language, tmp_path, capsys):
    records = [
        _rec(0.0, "AB3", "alpha bravo three", "alpha bravo three", 0.72),  # right target, middling
        _rec(0.0, "arm", "arm", "arm", 0.68),  # right control word, lower
        _rec(0.0, "go", "go", "arm", 0.6),  # "go" heard as arm: a false control word
        _rec(20.0, "CD4", "charlie delta four", "charlie delta four", 0.99),
    ]
    # control words apart from targets: the 4-tuple keeps AB3 and the right arm, not the false one
    res = sweep.decide(records, language, (0.7, 0.65, 0.7, 0.5))["0"]
    assert (res["exact_pct"], res["false_pct"]) == (200 / 3, 0.0)
    assert (
        sweep.decide(records, language, (0.7, 0.7, 0.5))["0"]["exact_pct"] == 100 / 3
    )  # one threshold: arm lost
    assert sweep.decide(records, language, (0.7, 0.7, 0.5)) == sweep.decide(
        records, language, (0.7, 0.7, 0.7, 0.5)
    )
    best = sweep.search(records, language, max_false=0.0, max_oog=100.0, split_control=True, at_snr="0")
    t, c, m, st = best[0]
    assert t <= 0.72 and c == 0.65 and st <= min(t, c) and m >= max(t, c)  # the policy's order
    assert all(len(th) == 4 for th in best)
    f1, f2 = tmp_path / "a.json", tmp_path / "b.json"
    f1.write_text(json.dumps({"held_out": False, "clips": records[:2]}))
    f2.write_text(json.dumps({"held_out": False, "clips": records[2:]}))
    assert (
        sweep.main([str(f1), str(f2), "--search", "--split-control", "--at-snr", "0", "--max-false", "0"])
        == 0
    )
    out = capsys.readouterr().out
    assert "targets / control / motion / stop" in out and "0 dB 66.7/0.00" in out


def test_missing_or_foreign_json_is_a_sentence_not_a_traceback(tmp_path, capsys):
    assert sweep.main([str(tmp_path / "none.json")]) == 2
    assert "cannot read" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert sweep.main([str(bad)]) == 2
    assert "cannot read" in capsys.readouterr().out
    other = tmp_path / "other.json"
    other.write_text('{"benchmark": "loop"}')
    assert sweep.main([str(other)]) == 2
    assert "not a `rtctl bench speech --json` file" in capsys.readouterr().out
