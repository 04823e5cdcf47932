"""`rtctl bench registration` runs end to end on a small budget and writes what it measured."""

from __future__ import annotations

import json

from rtctl.cli.__main__ import main


def test_bench_registration_small_run_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = main(["bench", "registration", "--trials", "10", "--breathing-s", "8", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    expected = {"accuracy", "paper_table1", "paper_accuracy_experiment", "timing_us", "breathing", "targets"}
    assert expected <= set(data)
    methods = {r["method"] for r in data["accuracy"]}
    assert methods == {"paper-svd", "paper-iterative", "kabsch", "robust"}
    # guarded methods never reflect, whatever the trial count
    assert all(r["reflection_rate"] == 0.0 for r in data["accuracy"] if r["method"] in ("kabsch", "robust"))
    assert "registration targets" in capsys.readouterr().out
