"""speech.sweep: thresholds decided offline from a benchmark's per-clip records."""

import json

from speech import sweep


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
    assert sweep.decide([rejected, true_five], language, (0.5, 0.5, 0.5), max_twin_ratio=0.5)["0"]["false_pct"] == 50.0
