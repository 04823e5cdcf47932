"""The audit log: append-only JSON lines, durable before acknowledged, verifiable.

One record per line::

    {"seq": 7, "time_s": 1765630000.12, "kind": "refusal", "code": "go_in_idle",
     "message": "...", "details": {...}, "prev": "<sha256 of line 6>"}

- ``seq`` increases by one per record, across restarts of the service (a
  reopened log continues where it ended);
- ``prev`` is the SHA-256 of the previous line's bytes (64 zeros for the
  first record), so a removed, reordered or edited line breaks the chain;
- a record is *acknowledged* (its ``on_durable`` callback runs, e.g. the
  seed/events publication) only after ``write`` + ``fsync`` returned: a kill -9
  of the service loses no acknowledged record.  A torn last line (killed in
  the middle of a write) was never acknowledged; reopening the log trims it.

:class:`AuditLog` writes synchronously; :class:`AuditWriter` puts it on its
own thread so the control loop only enqueues (``submit`` is a
``SimpleQueue.put``), and groups records that arrive together into one
``fsync``.

One writer per log: :class:`AuditLog` holds an exclusive ``flock`` on the file while it is open (a
second service or a teach-mode session on the same file is refused instead of forking the chain).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtctl.protocol.messages import EventMessage

log = logging.getLogger(__name__)

GENESIS = "0" * 64
KINDS = ("command", "refusal", "transition", "stop", "fault", "info")
_FIELDS = ("seq", "time_s", "kind", "code", "message", "details", "prev")
_MAX_BATCH = 1024


class AuditError(RuntimeError):
    """The audit log cannot be opened or written."""


def _digest(line: bytes) -> str:
    return hashlib.sha256(line).hexdigest()


def _last_line(path: Path) -> tuple[bytes | None, int]:
    """The last complete line (without its newline) and the byte length up to its end."""
    size = path.stat().st_size
    if size == 0:
        return None, 0
    with open(path, "rb") as fh:
        # read backwards in blocks until two newlines (or the start) are seen
        block = 64 * 1024
        end = size
        buf = b""
        while True:
            start = max(0, end - block)
            fh.seek(start)
            buf = fh.read(end - start) + buf
            end = start
            complete_end = buf.rfind(b"\n")
            if complete_end == -1:
                if start == 0:
                    return None, 0  # only a torn line
                continue
            prev_nl = buf.rfind(b"\n", 0, complete_end)
            if prev_nl != -1 or start == 0:
                line = buf[prev_nl + 1 : complete_end]
                return line, start + complete_end + 1


# the lifecycle records the service writes first and last in each run
RUN_START_CODE = "service_start"
RUN_END_CODE = "service_stop"
# a clean end writes RUN_END_CODE among its very last records: this much of the tail is searched for it
_PREVIOUS_RUN_TAIL_BYTES = 256 * 1024


@dataclass(frozen=True)
class PreviousRun:
    """How the run that wrote the end of a continued log ended.

    ``clean`` is True when the newest lifecycle record in the log's tail is
    ``service_stop``: the run before this one shut down.  False when it is a
    ``service_start`` (the run was killed, crashed or lost power), or when no
    lifecycle record is in the tail (a run too long to find its start there,
    and no end), or when a torn line had to be trimmed.
    """

    clean: bool
    last_seq: int
    last_time_s: float
    last_code: str
    torn_bytes: int

    def sentence(self) -> str:
        """What happened, for the stop reason and the operator."""
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.last_time_s))
        torn = f"; a torn record of {self.torn_bytes} bytes was trimmed" if self.torn_bytes else ""
        return (
            f"the previous run of the service ended without shutting down (its last audit record is "
            f"seq {self.last_seq} at {when}, {self.last_code!r}{torn}): check the arm and the patient, "
            "then the safety officer resets"
        )


def _previous_run(path: Path, good_len: int, torn_bytes: int) -> PreviousRun | None:
    """Read the tail of a continued log (``good_len`` bytes are complete lines) for how its last run ended."""
    start = max(0, good_len - _PREVIOUS_RUN_TAIL_BYTES)
    with open(path, "rb") as fh:
        fh.seek(start)
        lines = fh.read(good_len - start).split(b"\n")
    if start > 0:
        lines = lines[1:]  # the first one may be the end of a line cut by the window
    records = []
    for line in lines:
        if not line:
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # ``rtctl audit verify`` reports it; here only the lifecycle matters
        if isinstance(rec, dict):
            records.append(rec)
    if not records:
        return None
    last = records[-1]
    codes = (r.get("code") for r in reversed(records))
    lifecycle = next((c for c in codes if c in (RUN_START_CODE, RUN_END_CODE)), None)
    try:
        last_seq, last_time_s = int(last.get("seq", -1)), float(last.get("time_s", 0.0))
    except (TypeError, ValueError):
        last_seq, last_time_s = -1, 0.0  # a record of another shape: the chain check names it
    return PreviousRun(
        clean=lifecycle == RUN_END_CODE and torn_bytes == 0,
        last_seq=last_seq,
        last_time_s=last_time_s,
        last_code=str(last.get("code", "")),
        torn_bytes=torn_bytes,
    )


class AuditLog:
    """Synchronous append-only writer of one audit file.

    Parameters
    ----------
    path : str or Path
        created (with its directory) if missing; an existing log is
        continued: its torn tail, if any, is trimmed, and ``seq``/``prev``
        follow its last record.

    Raises
    ------
    AuditError
        if the existing last record does not parse, or another writer holds the log.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        created = not self.path.exists()
        self.trimmed_bytes = 0
        self.next_seq = 0
        self._prev = GENESIS
        self.previous_run: PreviousRun | None = None  # None: a new (or empty) log
        self._fd = -1
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o640)
        try:  # locked before its tail is read: another writer's record in flight is not a torn line
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise AuditError(
                f"audit log {self.path} is held by another writer (a running `rtctl run` or teach-mode "
                "session): one writer per log; stop it or use another [safety] audit_path"
            ) from None
        try:
            if created:  # make the new directory entry durable too
                dfd = os.open(self.path.parent, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
            else:
                self._continue()
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def _continue(self) -> None:
        """Follow an existing log: trim a torn tail, take seq and prev from its last record."""
        last, good_len = _last_line(self.path)
        size = self.path.stat().st_size
        if good_len < size:
            # bytes after the last newline: a write cut by a kill, never acknowledged
            self.trimmed_bytes = size - good_len
            os.truncate(self.path, good_len)
            log.warning("audit log %s: trimmed a torn last line of %d bytes", self.path, self.trimmed_bytes)
        if last is None:
            return
        try:
            rec = json.loads(last)
            self.next_seq = int(rec["seq"]) + 1
        except (ValueError, KeyError, TypeError) as exc:
            raise AuditError(
                f"audit log {self.path}: last record does not parse ({exc}); "
                "run `rtctl audit verify` on it and start a new file"
            ) from None
        self._prev = _digest(last)
        self.previous_run = _previous_run(self.path, good_len, self.trimmed_bytes)

    def append_batch(self, items: list[tuple[float, str, str, str, dict[str, Any]]]) -> list[dict[str, Any]]:
        """Write records ``(time_s, kind, code, message, details)`` with one fsync; return them as written."""
        if self._fd < 0:
            raise AuditError(f"audit log {self.path} is closed")
        out: list[dict[str, Any]] = []
        chunks: list[bytes] = []
        seq, prev = self.next_seq, self._prev
        for time_s, kind, code, message, details in items:
            rec = {
                "seq": seq,
                "time_s": time_s,
                "kind": kind,
                "code": code,
                "message": message,
                "details": details,
                "prev": prev,
            }
            line = json.dumps(rec, separators=(",", ":"), default=str, allow_nan=False).encode("utf-8")
            chunks.append(line + b"\n")
            prev = _digest(line)
            seq += 1
            out.append(rec)
        data = b"".join(chunks)
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self.next_seq, self._prev = seq, prev
        return out

    def append(
        self,
        kind: str,
        code: str,
        message: str,
        details: dict[str, Any] | None = None,
        time_s: float | None = None,
    ) -> int:
        """Write one record durably; return its ``seq``."""
        rec = self.append_batch(
            [(time.time() if time_s is None else time_s, kind, code, message, details or {})]
        )
        return rec[0]["seq"]

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class AuditWriter:
    """The audit log on its own thread: ``submit`` never blocks the caller.

    Parameters
    ----------
    audit : AuditLog
    on_durable : callable(record: dict) -> None, optional
        called on the writer thread for each record after it is on disk
        (publish it on seed/events here: what is published is logged).
    """

    def __init__(self, audit: AuditLog, on_durable: Callable[[dict[str, Any]], None] | None = None):
        self.audit = audit
        self.on_durable = on_durable
        self.error: str | None = None  # set when a write fails: the service must treat it as a fault
        self.written = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="audit-writer", daemon=True)
        self._thread.start()

    @property
    def healthy(self) -> bool:
        return self.error is None and self._thread.is_alive()

    def submit(self, kind: str, code: str, message: str, details: dict[str, Any] | None = None) -> None:
        """Queue one record (any thread; no I/O, no lock held by the writer)."""
        self._queue.put((time.time(), kind, code, message, details or {}))

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything submitted before this call is durable; False on timeout or failure."""
        done = threading.Event()
        self._queue.put(done)
        return done.wait(timeout_s) and self.error is None

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, stop the thread, close the file."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join(timeout_s)
        self.audit.close()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            batch, markers, stop = [], [], False
            while True:
                if item is None:
                    stop = True
                elif isinstance(item, threading.Event):
                    markers.append(item)
                else:
                    batch.append(item)
                if len(batch) >= _MAX_BATCH:
                    break
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
            if batch and self.error is None:
                try:
                    records = self.audit.append_batch(batch)
                except Exception as exc:  # disk full, fd closed: no more acknowledgements
                    self.error = f"audit write failed: {exc!r}"
                    log.error("%s (%d records not written)", self.error, len(batch))
                    records = []
                self.written += len(records)
                for rec in records:
                    if self.on_durable is not None:
                        try:
                            self.on_durable(rec)
                        except Exception:
                            log.exception("audit on_durable callback failed for seq %s", rec["seq"])
            for m in markers:
                m.set()
            if stop:
                return


# ---------------------------------------------------------------------- reading and verifying
@dataclass
class AuditReport:
    """What :func:`verify_file` found."""

    path: str
    records: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    torn_tail_bytes: int = 0  # an unterminated last line: a write cut by a kill, never acknowledged
    kinds: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors


def read_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """Records of a log, in order (complete lines only; raises ValueError on a line that does not parse)."""
    with open(path, "rb") as fh:
        for n, line in enumerate(fh, start=1):
            if not line.endswith(b"\n"):
                return
            try:
                yield json.loads(line)
            except ValueError as exc:
                raise ValueError(f"{path}: line {n} does not parse: {exc}") from None


def verify_file(path: str | Path, max_errors: int = 20) -> AuditReport:
    """Check every line: parses, has the fields, ``seq`` continues by one, ``prev`` chains the hashes."""
    report = AuditReport(str(path))
    prev_digest, expect_seq = GENESIS, None
    try:
        fh = open(path, "rb")
    except OSError as exc:
        report.errors.append(f"cannot open: {exc}")
        return report
    with fh:
        for n, line in enumerate(fh, start=1):
            if len(report.errors) >= max_errors:
                report.errors.append("too many errors; stopped")
                break
            if not line.endswith(b"\n"):
                report.torn_tail_bytes = len(line)
                break
            body = line[:-1]
            try:
                rec = json.loads(body)
            except ValueError as exc:
                report.errors.append(f"line {n}: not JSON ({exc})")
                prev_digest = _digest(body)
                continue
            if not isinstance(rec, dict) or any(k not in rec for k in _FIELDS):
                report.errors.append(f"line {n}: not an audit record (needs {', '.join(_FIELDS)})")
                prev_digest = _digest(body)
                continue
            seq = rec["seq"]
            if not isinstance(seq, int) or isinstance(seq, bool):
                report.errors.append(f"line {n}: seq {seq!r} is not an integer")
            elif expect_seq is not None and seq != expect_seq:
                report.errors.append(
                    f"line {n}: seq {seq} follows {expect_seq - 1} (records missing or reordered)"
                )
            if rec["prev"] != prev_digest:
                report.errors.append(
                    f"line {n}: prev hash does not match line {n - 1} (edited or removed line)"
                )
            if rec["kind"] not in KINDS:
                report.errors.append(f"line {n}: unknown kind {rec['kind']!r}")
            report.records += 1
            report.kinds[rec["kind"]] = report.kinds.get(rec["kind"], 0) + 1
            if isinstance(seq, int):
                report.first_seq = seq if report.first_seq is None else report.first_seq
                report.last_seq = seq
                expect_seq = seq + 1
            prev_digest = _digest(body)
    return report


# audit kinds -> seed/events kinds (an admitted command or a selection change is "info")
_EVENT_KIND = {
    "command": "info",
    "refusal": "refusal",
    "transition": "transition",
    "stop": "stop",
    "fault": "fault",
    "info": "info",
}


def event_of(record: dict[str, Any]):
    """The seed/events message of a durable audit record (publish it from ``AuditWriter.on_durable``).

    ``details`` carries the record's details plus ``audit_seq``; a command's
    outcome has the sender's ``sender`` and ``seq`` in its details.
    """
    details = dict(record.get("details") or {})
    details["audit_seq"] = record["seq"]
    return EventMessage(
        time_s=record["time_s"],
        kind=_EVENT_KIND.get(record["kind"], "info"),
        code=record["code"],
        message=record["message"],
        details=details,
    )
