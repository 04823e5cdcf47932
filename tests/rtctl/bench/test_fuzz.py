"""`rtctl bench fuzz` in its short form: hostile inputs against the running service change nothing."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_runner import run_bench  # a module beside this test

from rtctl.bench.fuzz import HostileInputs
from rtctl.protocol.bus import Keys

REPO = Path(__file__).resolve().parents[3]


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


def test_replayed_inputs_never_take_the_drivers_sender():
    # the driver's own records (its arm and selection) are left out of the audit count: a fuzz input
    # under its name would be delivered and never counted
    import json

    gen = HostileInputs(Keys("seed"), 3, "FG2")
    gen._valid(gen.keys.console_command, "arm", "fuzz-driver")
    replays = [gen._replayed_seq("replayed_seq") for _ in range(300)]
    assert {json.loads(i.payload)["sender"] for i in replays} <= set(gen.senders)


@pytest.mark.integration
def test_short_fuzz_of_the_running_service_changes_nothing_and_loses_no_record(tmp_path):
    data, run = run_bench("fuzz", ["--inputs", "1200", "--rate-hz", "300"], tmp_path, timeout_s=240)
    assert data["error"] is None, data["error"]
    assert data["inputs_sent"] == 1200
    assert data["crashes"] == 0, data["service_output_tail"]
    assert data["unintended_state_changes"] == 0, data["state_changes"]
    assert data["audit_verified"], data["audit_verify_message"]
    assert data["service_exit_code"] == 0
    # every delivered input is accounted for in the audit log: one record, or a count in an aggregate
    assert sum(data["delivered_by_key"].values()) > 0
    assert sum(data["unaccounted_by_key"].values()) == 0, data["unaccounted_by_key"]
