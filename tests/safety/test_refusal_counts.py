"""A flood of bad input costs a bounded number of audit records: the first refusals of each key and
reason in a second are recorded one by one, the rest counted into one record when the second ends."""

from __future__ import annotations

from rtctl.config import load_config
from rtctl.protocol.bus import Keys
from rtctl.protocol.language import CommandLanguage
from safety.gateway import CommandIntake
from safety.reactions import StopLatch

KEYS = Keys()


def _intake(now, records, per_s=3):
    cfg = load_config()
    return CommandIntake(KEYS, CommandLanguage.from_config(cfg), StopLatch(),
                         lambda *r: records.append(r), clock=lambda: now[0],
                         max_rate_per_key_hz=1e6, burst=1e6, refusal_records_per_s=per_s)


def test_refusals_beyond_the_per_second_records_are_counted_into_one():
    now, records = [100.0], []
    intake = _intake(now, records)
    for _ in range(20):
        intake.admit(KEYS.console_command, b"not json")
    assert intake.refused == 20
    assert [r[1] for r in records] == ["payload_not_json"] * 3
    now[0] += 1.0
    assert intake.flush_refusal_counts() == 1
    count = records[-1]
    assert count[1] == "refusals_counted" and count[3]["count"] == 17
    assert "17 more payload_not_json refusals" in count[2] and "not JSON" in count[2]
    # a new second: recorded one by one again
    intake.admit(KEYS.console_command, b"not json")
    assert records[-1][1] == "payload_not_json"


def test_each_reason_has_its_own_allowance_and_a_stop_is_never_limited():
    now, records = [100.0], []
    intake = _intake(now, records, per_s=1)
    for _ in range(5):
        intake.admit(KEYS.console_command, b"not json")
    intake.admit(KEYS.console_command, b'{"seq": "1", "text": "AA3"}')
    assert [r[1] for r in records] == ["payload_not_json", "payload_invalid"]
    intake.admit(KEYS.safety_stop, b'{"seq": 1, "sender": "pedal"}')
    assert intake.latch and records[-1][1] == "stop"


def test_a_count_is_recorded_by_the_next_refusal_after_the_second_too():
    now, records = [100.0], []
    intake = _intake(now, records, per_s=1)
    for _ in range(4):
        intake.admit(KEYS.console_command, b"not json")
    now[0] += 1.5
    intake.admit(KEYS.console_command, b"not json")
    assert [r[1] for r in records] == ["payload_not_json", "refusals_counted", "payload_not_json"]
    assert records[1][3]["count"] == 3


def test_counts_of_an_unfinished_second_are_recorded_at_the_final_flush():
    # the service shutting down flushes with final=True: no count stays in memory, unrecorded
    now, records = [100.0], []
    intake = _intake(now, records, per_s=1)
    for _ in range(4):
        intake.admit(KEYS.console_command, b"not json")
    now[0] += 0.3
    assert intake.flush_refusal_counts() == 0  # the second is not over
    assert intake.flush_refusal_counts(final=True) == 1
    assert records[-1][1] == "refusals_counted" and records[-1][3]["count"] == 3
    assert intake.flush_refusal_counts(final=True) == 0  # recorded once


def test_rate_limit_drops_are_recorded_by_the_flush_without_another_message_on_the_key():
    now, records = [100.0], []
    cfg = load_config()
    intake = CommandIntake(KEYS, CommandLanguage.from_config(cfg), StopLatch(),
                           lambda *r: records.append(r), clock=lambda: now[0],
                           max_rate_per_key_hz=1.0, burst=2, refusal_records_per_s=100)
    for i in range(7):
        intake.admit(KEYS.console_command, b'{"seq": %d, "text": "show path", "sender": "op"}' % (i + 1))
    assert intake.rate_limited == 5
    assert not [r for r in records if r[1] == "rate_limited"]  # the window is still open
    now[0] += 1.0
    assert intake.flush_refusal_counts() == 1  # the once-a-second flush, no new message needed
    drop = records[-1]
    assert drop[1] == "rate_limited" and drop[3]["dropped"] == 5 and drop[3]["key"] == KEYS.console_command
    for i in range(3):
        intake.admit(KEYS.console_command, b'{"seq": %d, "text": "show path", "sender": "op"}' % (i + 20))
    assert intake.flush_refusal_counts(final=True) == 1 and records[-1][3]["dropped"] == 2
