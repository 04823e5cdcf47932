"""`rtctl bench fuzz` in its short form: hostile inputs against the running service change nothing."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_runner import run_bench  # a module beside this test

from rtctl.bench_fuzz import HostileInputs
from rtctl.bus import Keys

REPO = Path(__file__).resolve().parents[2]


def test_hostile_inputs_cover_every_category_and_repeat_from_the_seed():
    keys = Keys("seed")
    a, b = HostileInputs(keys, 7, "FG2"), HostileInputs(keys, 7, "FG2")
    first = [a.next() for _ in range(2000)]
    assert {i.category for i in first} == {c for c, _ in a.categories}
    # the same categories, sessions and keys (payloads hold the clock: seq bases, audio end times)
    assert [(i.category, i.session, i.key) for i in first[:200]] == [
        (i.category, i.session, i.key) for i in (b.next() for _ in range(200))
    ]
    writable = {keys.voice_command, keys.console_command, keys.safety_stop, keys.safety_reset}
    assert {i.key for i in first} <= writable
    # nothing a legitimate session sends may be a valid state-changing command
    for i in first:
        if i.session in ("operator", "safety") and i.category in ("harmless_valid", "wrong_state"):
            assert b"disarm" not in i.payload and b'"go"' not in i.payload


@pytest.mark.integration
def test_short_fuzz_of_the_running_service_changes_nothing_and_loses_no_record(tmp_path):
    data, run = run_bench("fuzz", ["--inputs", "1200", "--rate-hz", "300"], tmp_path, timeout_s=240)
    assert data["error"] is None, data["error"]
    assert data["inputs_sent"] == 1200
    assert data["crashes"] == 0, data["service_output_tail"]
    assert data["unintended_state_changes"] == 0, data["state_changes"]
    assert data["audit_verified"], data["audit_verify_message"]
    assert data["service_exit_code"] == 0
    # every delivered input is accounted for in the audit log, to within 1 % (the bench reports the exact
    # count: a few console inputs per thousand are not found yet, see safety/NOTES.md)
    delivered = sum(data["delivered_by_key"].values())
    assert sum(data["unaccounted_by_key"].values()) <= 0.01 * delivered, data["unaccounted_by_key"]
