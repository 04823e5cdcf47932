"""Audit log: append, continue, trim a torn tail, detect tampering, survive kill -9 of its writer."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from safety.audit import (
    RUN_END_CODE,
    RUN_START_CODE,
    AuditError,
    AuditLog,
    AuditWriter,
    read_records,
    verify_file,
)

REPO = Path(__file__).resolve().parents[2]


def _write(path, n, start_kind="info"):
    log = AuditLog(path)
    seqs = [
        log.append(start_kind if i == 0 else "command", f"c{i}", f"record {i}", {"i": i}) for i in range(n)
    ]
    log.close()
    return seqs


def test_append_and_verify(tmp_path):
    path = tmp_path / "a" / "audit.jsonl"
    assert _write(path, 5) == [0, 1, 2, 3, 4]
    report = verify_file(path)
    assert report.ok, report.errors
    assert (report.records, report.first_seq, report.last_seq) == (5, 0, 4)
    assert [r["details"]["i"] for r in read_records(path)] == [0, 1, 2, 3, 4]


def test_reopen_continues_sequence_and_chain(tmp_path):
    path = tmp_path / "audit.jsonl"
    _write(path, 3)
    assert _write(path, 2) == [3, 4]
    report = verify_file(path)
    assert report.ok and report.records == 5


def test_torn_tail_reported_then_trimmed_on_reopen(tmp_path):
    path = tmp_path / "audit.jsonl"
    _write(path, 3)
    with open(path, "ab") as fh:
        fh.write(b'{"seq": 3, "time_s": 1.0, "ki')  # a write cut by a kill
    report = verify_file(path)
    assert report.ok and report.records == 3 and report.torn_tail_bytes > 0
    log = AuditLog(path)
    assert log.trimmed_bytes == report.torn_tail_bytes and log.next_seq == 3
    log.append("info", "reopened", "after a crash")
    log.close()
    report = verify_file(path)
    assert report.ok and report.records == 4 and report.torn_tail_bytes == 0


def _run(path, *, clean: bool, records_after_start: int = 2, after_end: int = 0):
    log = AuditLog(path)
    log.append("info", RUN_START_CODE, "started")
    log.append_batch([(1.0, "command", f"c{i}", "a command", {}) for i in range(records_after_start)])
    if clean:
        log.append("info", RUN_END_CODE, "stopped")
        for _ in range(after_end):
            log.append("info", "node_left", "a console leaves during the shutdown")
    log.close()


def test_a_new_log_has_no_previous_run(tmp_path):
    log = AuditLog(tmp_path / "audit.jsonl")
    assert log.previous_run is None
    log.close()


@pytest.mark.parametrize(("clean", "after_end"), [(True, 0), (True, 3), (False, 0)])
def test_previous_run_is_clean_only_when_its_last_lifecycle_record_is_the_stop(tmp_path, clean, after_end):
    path = tmp_path / "audit.jsonl"
    _run(path, clean=True)
    _run(path, clean=clean, after_end=after_end)
    prev = AuditLog(path).previous_run
    assert prev is not None and prev.clean is clean
    records = list(read_records(path))
    assert prev.last_seq == records[-1]["seq"] and prev.last_code == records[-1]["code"]
    if not clean:
        assert "without shutting down" in prev.sentence() and f"seq {prev.last_seq}" in prev.sentence()


def test_a_torn_last_line_is_an_unclean_end_even_after_a_stop_record(tmp_path):
    path = tmp_path / "audit.jsonl"
    _run(path, clean=True)
    with open(path, "ab") as fh:
        fh.write(b'{"seq": 9, "ti')
    prev = AuditLog(path).previous_run
    assert prev is not None and not prev.clean and prev.torn_bytes > 0
    assert "torn record" in prev.sentence()


def test_a_run_longer_than_the_searched_tail_without_an_end_is_unclean(tmp_path):
    path = tmp_path / "audit.jsonl"
    _run(path, clean=True)
    _run(path, clean=False, records_after_start=4000)  # about 600 KB after its start record
    assert AuditLog(path).previous_run.clean is False


@pytest.mark.parametrize(
    "tamper,needle",
    [
        (lambda lines: lines[:2] + lines[3:], "seq 3 follows 1"),
        (lambda lines: [lines[0], lines[2], lines[1]] + lines[3:], "follows"),
        (lambda lines: lines[:1] + [lines[1].replace(b"record 1", b"record X")] + lines[2:], "prev hash"),
        (lambda lines: lines[:1] + [b"not json\n"] + lines[2:], "not JSON"),
        (lambda lines: lines[:1] + [b'{"seq": 1}\n'] + lines[2:], "not an audit record"),
    ],
)
def test_tampering_is_detected(tmp_path, tamper, needle):
    path = tmp_path / "audit.jsonl"
    _write(path, 5)
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(tamper(lines)))
    report = verify_file(path)
    assert not report.ok
    assert any(needle in e for e in report.errors), report.errors


def test_corrupt_last_record_refuses_to_continue(tmp_path):
    path = tmp_path / "audit.jsonl"
    _write(path, 2)
    with open(path, "ab") as fh:
        fh.write(b"garbage\n")
    with pytest.raises(AuditError, match="last record does not parse"):
        AuditLog(path)


def test_writer_thread_acknowledges_after_disk(tmp_path):
    path = tmp_path / "audit.jsonl"
    acked = []
    on_disk_at_ack = []

    def on_durable(rec):
        acked.append(rec["seq"])
        # what is acknowledged is already in the file
        on_disk_at_ack.append(any(r["seq"] == rec["seq"] for r in read_records(path)))

    writer = AuditWriter(AuditLog(path), on_durable=on_durable)
    threads = [
        threading.Thread(target=lambda k=k: [writer.submit("command", f"t{k}", str(j)) for j in range(50)])
        for k in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert writer.flush(10.0)
    writer.close()
    assert acked == list(range(200)) and all(on_disk_at_ack)
    assert verify_file(path).ok


def test_writer_reports_failure(tmp_path):
    writer = AuditWriter(AuditLog(tmp_path / "audit.jsonl"))
    writer.audit.close()  # the file goes away under the writer
    writer.submit("info", "x", "y")
    assert not writer.flush(5.0)
    assert writer.error and not writer.healthy


WRITER = r"""
import sys
from safety.audit import AuditLog, AuditWriter
path = sys.argv[1]
def ack(r):
    sys.stdout.write(f"ack {r['seq']}\n")
    sys.stdout.flush()
w = AuditWriter(AuditLog(path), on_durable=ack)
i = 0
while True:  # until killed
    w.submit("command", "flood", f"record {i}", {"i": i, "pad": "x" * (i % 300)})
    i += 1
    if i % 64 == 0:
        w.flush(5.0)
"""


@pytest.mark.integration
def test_kill_9_loses_no_acknowledged_record(tmp_path):
    path = tmp_path / "audit.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    acked = []
    try:
        for line in proc.stdout:
            acked.append(int(line.split()[1]))
            if len(acked) >= 3000:
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert len(acked) >= 3000, "writer died before acknowledging enough records"
    report = verify_file(path)
    assert report.ok, report.errors
    assert report.last_seq >= acked[-1]
    on_disk = {r["seq"] for r in read_records(path)}
    assert set(acked) <= on_disk
    # the log continues after the crash, trimming a torn tail if the kill cut a write
    log = AuditLog(path)
    log.append("info", "restart", "service restarted")
    log.close()
    assert verify_file(path).ok


def test_audit_cli_verify(tmp_path, capsys):
    from rtctl.cli.__main__ import main

    path = tmp_path / "audit.jsonl"
    _write(path, 3)
    assert main(["audit", "verify", str(path)]) == 0
    assert "3 records" in capsys.readouterr().out
    assert main(["audit", "show", str(path), "--last", "1"]) == 0
    assert "record 2" in capsys.readouterr().out
    path.write_bytes(path.read_bytes().replace(b"record 1", b"record X"))
    assert main(["audit", "verify", "--json", str(path)]) == 1
    assert json.loads(capsys.readouterr().out)["ok"] is False


def test_a_second_writer_is_refused_and_changes_nothing(tmp_path):
    path = tmp_path / "audit.jsonl"
    first = AuditLog(path)
    first.append("info", "one", "first writer")
    before = path.read_bytes()
    with pytest.raises(AuditError, match="held by another writer"):
        AuditLog(path)
    assert path.read_bytes() == before
    first.append("info", "two", "still the only writer")
    first.close()
    second = AuditLog(path)  # free once the first is closed; the chain goes on
    assert second.next_seq == 2
    second.close()
    assert verify_file(path).ok
