"""`rtctl bench refusals`: what a refused message costs the service's interpreter.

The gateway as the service runs it (CommandIntake on the caller's thread, the AuditWriter thread
fsyncing every record and publishing it on seed/events through a Zenoh session) is fed bursts of
hostile payloads of each kind.  For each kind it reports the interpreter time per message (process
CPU time, all threads, from the first put until the audit writer has made the last record durable
and published it) and how many audit records the burst produced.  The control loop shares this
interpreter: what a flood costs here is taken from its cycles.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

KINDS = ("not_json", "wrong_type", "huge_int", "oversized", "unknown_command", "extra_field")


def _payloads(kind: str, n: int) -> list[bytes]:
    if kind == "not_json":
        return [b"\xff\xfe{not json %d" % i for i in range(n)]
    if kind == "wrong_type":
        return [json.dumps({"seq": str(i), "text": "AA3", "sender": f"h{i % 4}"}).encode() for i in range(n)]
    if kind == "huge_int":
        return [b'{"seq": ' + b"7" * 4301 + b', "text": "AA3"}' for _ in range(n)]
    if kind == "oversized":
        return [b'{"seq": 1, "text": "' + b"a" * 60_000 + b'"}' for _ in range(n)]
    if kind == "unknown_command":
        return [json.dumps({"seq": i + 1, "text": "launch rocket", "sender": "h"}).encode() for i in range(n)]
    if kind == "extra_field":
        return [
            json.dumps({"seq": i + 1, "text": "AA3", "sender": "h", "x": [1] * 50}).encode() for i in range(n)
        ]
    raise ValueError(kind)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--messages", type=int, default=400, help="messages per kind and repeat (default 400)"
    )
    parser.add_argument("--repeats", type=int, default=5, help="repeats per kind (default 5)")


def measure(messages: int, repeats: int) -> dict:
    import zenoh

    from rtctl.bench.report import summarize
    from rtctl.config import load_config
    from rtctl.protocol.bus import Keys
    from rtctl.protocol.language import CommandLanguage
    from rtctl.protocol.messages import encode
    from safety.audit import AuditLog, AuditWriter, event_of
    from safety.gateway import CommandIntake
    from safety.reactions import StopLatch

    cfg = load_config()
    keys = Keys(cfg.bus.key_prefix)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    out: dict = {"messages_per_burst": messages, "repeats": repeats, "kinds": {}}
    with tempfile.TemporaryDirectory(prefix="bench-refusals-") as tmp, zenoh.open(conf) as session:
        pub = session.declare_publisher(keys.events)
        for kind in KINDS:
            per_msg_us, records, refused = [], [], []
            for r in range(repeats):
                writer = AuditWriter(AuditLog(str(Path(tmp) / f"{kind}-{r}.jsonl")),
                                     on_durable=lambda rec: pub.put(encode(event_of(rec))))
                intake = CommandIntake(
                    keys, CommandLanguage.from_config(cfg), StopLatch(), writer.submit,
                    max_senders=cfg.safety.max_senders,
                    # the per-key limiter would drop most of a burst unseen: measured here is the
                    # cost of a message that gets as far as a refusal
                    max_rate_per_key_hz=1e6, burst=1e6,
                    **({"refusal_records_per_s": cfg.safety.refusal_records_per_s}
                       if hasattr(cfg.safety, "refusal_records_per_s") else {}),
                )
                payloads = _payloads(kind, messages)
                writer.flush()
                w0 = writer.written
                c0, t0 = time.process_time(), time.perf_counter()
                escaped = 0
                for p in payloads:
                    try:
                        intake.admit(keys.console_command, p)
                    except Exception:  # a defect: in the service this ends the Zenoh callback unrecorded
                        escaped += 1
                if hasattr(intake, "flush_refusal_counts"):
                    intake._clock = lambda: time.monotonic() + 1.0  # the burst's second is over
                    intake.flush_refusal_counts()
                writer.flush(60.0)
                cpu_s, wall_s = time.process_time() - c0, time.perf_counter() - t0
                per_msg_us.append(cpu_s / messages * 1e6)
                records.append(writer.written - w0)
                refused.append(intake.refused)
                writer.close()
            s = summarize(per_msg_us)
            out["kinds"][kind] = {
                "cpu_us_per_message_median": s["p50"], "cpu_us_per_message_min": min(per_msg_us),
                "cpu_us_per_message_max": max(per_msg_us), "audit_records_per_burst": records[-1],
                "refused_per_burst": refused[-1], "escaped_unrecorded": escaped, "wall_s_last": wall_s,
            }
        pub.undeclare()
    return out


def run(args: argparse.Namespace) -> int:
    from rtctl.bench.report import print_table, write_json

    if args.messages < 1 or args.repeats < 1:
        print("rtctl bench refusals: --messages and --repeats must be >= 1")
        return 2
    data = measure(args.messages, args.repeats)
    rows = []
    for kind, k in data["kinds"].items():
        rows.append([kind, f"{k['cpu_us_per_message_median']:.1f}",
                     f"{k['cpu_us_per_message_min']:.1f}-{k['cpu_us_per_message_max']:.1f}",
                     k["refused_per_burst"], k["escaped_unrecorded"], k["audit_records_per_burst"],
                     f"{k['cpu_us_per_message_median'] * 90 / 1e4:.2f}"])
    print_table(
        f"interpreter time per refused message ({data['messages_per_burst']} per burst, "
        f"{data['repeats']} bursts)",
        ["kind", "CPU us/msg (median)", "range", "refused", "escaped (unrecorded)", "audit records",
         "% of a CPU at 90/s"], rows,
    )
    write_json(args.json, data)
    return 0
