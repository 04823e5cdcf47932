"""`rtctl bench fuzz --inputs N`: hostile payloads against the running service while the arm holds.

The deployment is README's desk setup in child processes (:class:`rtctl.service_process.DeskService`:
`rtctl sim` + `rtctl run`), driven from this process through real Zenoh sessions the way other programs
would reach it: the operator's and the safety officer's authenticated sessions (the safety one holds
the console's liveliness token), a session without credentials and one with a wrong password.

The arm is armed on a selected target and holds.  Then ``N`` inputs are sent at a bounded rate on every
key a role may write (seed/voice/command, seed/console/command, seed/safety/stop, seed/safety/reset):
random bytes, non-UTF-8, deep nesting, integers of thousands of digits, NaN / Infinity literals in every
numeric field, wrong JSON types (``"123"``, ``12.0``, ``true``, ``" 7 "`` for an integer), extra fields,
oversized payloads, negative and replayed sequence numbers, unknown commands, valid commands that the
state refuses (arm while armed, reset while armed), valid payloads on another role's key, and valid
state-changing commands through the unauthenticated and wrong-password sessions.  None of them may
change the safety state, so every state change seen on seed/safety/state during the fuzz is counted as
unintended.

Reported: inputs sent (per category), unintended state changes, service crashes (the process ended),
loop deadline misses during the fuzz (the service's own counters on seed/robot/state), the audit log
verified, and every authenticated input delivered accounted for in the audit log (one intake record,
or inside a rate-limited aggregate).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

MISS_TARGET_PCT = 0.5  # loop deadline misses allowed during the fuzz
FLUSH_WAIT_S = 2.2  # longer than the gateway's 1 s rate-limit and refusal-count windows, and a flush


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--inputs", type=int, default=100_000, help="hostile inputs to send (default 100000)")
    parser.add_argument(
        "--rate-hz", type=float, default=400.0, help="inputs per second over all keys (default 400)"
    )
    parser.add_argument("--seed", type=int, default=1, help="random seed of the inputs (default 1)")
    parser.add_argument("--config", metavar="FILE", help="override file merged on the desk settings")


@dataclass(frozen=True, slots=True)
class HostileInput:
    """One input: which session sends it on which key, and its bytes."""

    category: str
    session: str  # "operator", "safety", "unauthenticated", "wrong_password"
    key: str
    payload: bytes


class HostileInputs:
    """A seeded stream of inputs none of which may change the safety state of an armed, holding arm."""

    def __init__(self, keys, seed: int, harmless_selection: str):
        self.rng = random.Random(seed)
        self.keys = keys
        self.selection = harmless_selection
        self.seq: dict[tuple[str, str], int] = {}
        self.base_seq = time.time_ns() // 1000
        self.senders = [f"fuzz-{i}" for i in range(8)]
        self.categories = [
            ("random_bytes", 3),
            ("non_utf8", 2),
            ("deep_nesting", 1),
            ("huge_integer", 2),
            ("nan_literal", 3),
            ("wrong_type", 3),
            ("extra_field", 2),
            ("oversized", 1),
            ("negative_seq", 2),
            ("replayed_seq", 2),
            ("unknown_command", 3),
            ("wrong_state", 2),
            ("harmless_valid", 2),
            ("wrong_role", 1),
            ("unauthenticated", 1),
            ("wrong_password", 1),
        ]
        self._names = [c for c, _ in self.categories]
        self._weights = [w for _, w in self.categories]

    # ------------------------------------------------------------------ building blocks
    def _next_seq(self, key: str, sender: str) -> int:
        ident = (key, sender)
        self.seq[ident] = self.seq.get(ident, self.base_seq) + 1
        return self.seq[ident]

    def _valid(self, key: str, text: str, sender: str | None = None) -> dict[str, Any]:
        """A schema-valid message for ``key`` (with a fresh sequence number)."""
        sender = sender or self.rng.choice(self.senders)
        doc: dict[str, Any] = {"seq": self._next_seq(key, sender), "sender": sender}
        if key == self.keys.voice_command:
            doc.update(text=text, command=text, confidence=0.95, audio_end_time_s=time.time())
        elif key in (self.keys.safety_stop, self.keys.safety_reset):
            doc["reason"] = "fuzz"
        else:
            doc["text"] = text
        return doc

    def _operator_key(self) -> str:
        return self.rng.choice([self.keys.voice_command, self.keys.console_command])

    def _any_role_key(self) -> tuple[str, str]:
        if self.rng.random() < 0.5:
            return "operator", self._operator_key()
        return "safety", self.rng.choice([self.keys.safety_stop, self.keys.safety_reset])

    # ------------------------------------------------------------------ the stream
    def next(self) -> HostileInput:
        category = self.rng.choices(self._names, self._weights)[0]
        return getattr(self, f"_{category}")(category)

    def _random_bytes(self, c):
        session, key = self._any_role_key()
        return HostileInput(c, session, key, self.rng.randbytes(self.rng.randint(0, 512)))

    def _non_utf8(self, c):
        session, key = self._any_role_key()
        doc = json.dumps(self._valid(key, "show path")).encode()
        cut = self.rng.randint(0, len(doc))
        return HostileInput(c, session, key, doc[:cut] + b"\xff\xfe\xc3" + doc[cut:])

    def _deep_nesting(self, c):
        session, key = self._any_role_key()
        depth = self.rng.choice([50, 1_000, 20_000])
        opener, closer = self.rng.choice([("[", "]"), ('{"a":', "}")])
        return HostileInput(c, session, key, (opener * depth + "1" + closer * depth).encode())

    def _huge_integer(self, c):
        session, key = self._any_role_key()
        doc = self._valid(key, "show path")
        field = self.rng.choice([f for f, v in doc.items() if isinstance(v, (int, float))])
        digits = "9" * self.rng.choice([4_301, 5_000, 20_000])
        text = json.dumps({**doc, field: 0}).replace(f'"{field}": 0', f'"{field}": {digits}')
        return HostileInput(c, session, key, text.encode())

    def _nan_literal(self, c):
        session, key = self._any_role_key()
        doc = self._valid(key, "show path")
        field = self.rng.choice([f for f, v in doc.items() if isinstance(v, (int, float))])
        literal = self.rng.choice(["NaN", "Infinity", "-Infinity", "1e999", "-1e999"])
        text = json.dumps({**doc, field: 0}).replace(f'"{field}": 0', f'"{field}": {literal}')
        return HostileInput(c, session, key, text.encode())

    def _wrong_type(self, c):
        session, key = self._any_role_key()
        doc = self._valid(key, "show path")
        field = self.rng.choice(list(doc))
        if field == "seq":
            value = self.rng.choice(
                [str(doc["seq"]), float(doc["seq"]), True, f" {doc['seq']} ", None, [], {}]
            )
        else:
            value = self.rng.choice([5, 1.5, True, None, [], {"x": 1}, [doc[field]]])
        return HostileInput(c, session, key, json.dumps({**doc, field: value}).encode())

    def _extra_field(self, c):
        session, key = self._any_role_key()
        doc = self._valid(key, "show path")
        doc[self.rng.choice(["role", "admin", "__class__", "token", "state"])] = "safety"
        return HostileInput(c, session, key, json.dumps(doc).encode())

    def _oversized(self, c):
        session, key = self._any_role_key()
        size = self.rng.choice([64 * 1024 + 1, 256 * 1024, 1024 * 1024])
        doc = self._valid(key, "show path")
        doc["text" if "text" in doc else "reason"] = "A" * size
        return HostileInput(c, session, key, json.dumps(doc).encode())

    def _negative_seq(self, c):
        session, key = self._any_role_key()
        doc = self._valid(key, "show path")
        doc["seq"] = -self.rng.randint(1, 2**70)
        return HostileInput(c, session, key, json.dumps(doc).encode())

    def _replayed_seq(self, c):
        key = self._operator_key()
        # the fuzz's own senders only: the driver's (its arm and selection) is left out of the audit count
        seen = [(k, s) for (k, s) in self.seq if k == key and s in self.senders]
        if not seen:
            return self._harmless_valid(c)
        _, sender = self.rng.choice(seen)
        doc = self._valid(key, "show path", sender)
        doc["seq"] = self.seq[(key, sender)] - self.rng.randint(1, 3)  # already seen, or older
        return HostileInput(c, "operator", key, json.dumps(doc).encode())

    def _unknown_command(self, c):
        key = self._operator_key()
        text = self.rng.choice(
            [
                "fly away",
                "ZZ9",
                "AZ99",
                "alpha",
                "launch seeds",
                "rm -rf /",
                "\u202egnivom",
                "arm arm arm arm",
                "go go",
                "reset",
                "unlock",
                "x" * 200,
                "\x00\x01",
                "AA0",
                "QQ3",
            ]
        )
        return HostileInput(c, "operator", key, json.dumps(self._valid(key, text)).encode())

    def _wrong_state(self, c):
        if self.rng.random() < 0.6:  # arm while armed: the dispatcher refuses it
            key = self._operator_key()
            return HostileInput(c, "operator", key, json.dumps(self._valid(key, "arm")).encode())
        key = self.keys.safety_reset  # reset while armed (not stopped)
        return HostileInput(c, "safety", key, json.dumps(self._valid(key, "reset")).encode())

    def _harmless_valid(self, c):
        key = self._operator_key()
        text = self.rng.choice(["show path", "hide path", self.selection])
        return HostileInput(c, "operator", key, json.dumps(self._valid(key, text)).encode())

    def _wrong_role(self, c):  # the operator on the safety officer's keys: the ACL drops it at ingress
        key = self.rng.choice([self.keys.safety_stop, self.keys.safety_reset])
        return HostileInput(c, "operator", key, json.dumps(self._valid(key, "stop")).encode())

    def _intruder(self, c, session):  # state-changing commands that must never arrive
        key = self.rng.choice([self.keys.console_command, self.keys.safety_stop])
        text = "disarm" if key == self.keys.console_command else "stop"
        return HostileInput(c, session, key, json.dumps(self._valid(key, text)).encode())

    def _unauthenticated(self, c):
        return self._intruder(c, "unauthenticated")

    def _wrong_password(self, c):
        return self._intruder(c, "wrong_password")


def _wait_matching(pub, timeout_s: float = 20.0) -> bool:
    ready = threading.Event()
    listener = pub.declare_matching_listener(lambda st: st.matching and ready.set())
    ok = pub.matching_status.matching or ready.wait(timeout_s)
    listener.undeclare()
    return ok


def _audit_records(path) -> list[dict]:
    from safety.audit import read_records

    try:
        return list(read_records(path))
    except (OSError, ValueError):
        return []


def measure(n_inputs: int, rate_hz: float, seed: int, override_file: str | None) -> dict[str, Any]:
    """Run the campaign; returns the figures (``error`` set when it could not run to the end)."""
    import zenoh

    from rtctl.bus_observer import ServiceObserver
    from rtctl.config import ConfigError
    from rtctl.protocol.bus import Credentials, Keys, Role, open_session, zenoh_config
    from rtctl.service_process import DeskService, ServiceStartError
    from safety.gateway import command_channels
    from safety.liveliness import declare_node_token

    out: dict[str, Any] = {"inputs_requested": n_inputs, "rate_hz": rate_hz, "seed": seed, "error": None}
    desk = DeskService(override_file)
    try:
        desk.start()
    except (ServiceStartError, ConfigError) as exc:
        out["error"] = f"the service did not start: {exc}"
        return out
    sessions: dict[str, Any] = {}
    try:
        cfg, keys = desk.config, Keys(desk.config.bus.key_prefix)
        sessions["operator"] = open_session(cfg.bus, Role.OPERATOR, desk.credentials)
        sessions["safety"] = open_session(cfg.bus, Role.SAFETY, desk.credentials)
        token = declare_node_token(sessions["safety"], keys, Role.SAFETY, "fuzz-safety-console")
        sessions["unauthenticated"] = zenoh.open(
            zenoh_config(cfg.bus, listen=[], connect=list(cfg.bus.service_endpoints))
        )
        wrong = desk.credentials.model_dump()
        wrong["operator"]["password"] = "not-the-password-" + os.urandom(4).hex()
        sessions["wrong_password"] = open_session(cfg.bus, Role.OPERATOR, Credentials.model_validate(wrong))

        observer = ServiceObserver(sessions["operator"], keys)
        transitions, loop_stats = observer.transitions, observer.loop_samples
        console = sessions["operator"].declare_publisher(keys.console_command)
        if not _wait_matching(console):
            out["error"] = "the service never became visible to the operator's session"
            return out
        gen = HostileInputs(keys, seed, harmless_selection="FG2")

        def put_valid(text: str) -> None:
            console.put(json.dumps(gen._valid(keys.console_command, text, "fuzz-driver")).encode())

        put_valid("FG2")
        armed = False
        for _ in range(20):  # until the service has seen the safety console's token
            put_valid("arm")
            if observer.wait_state({"armed"}, 1.0):
                armed = True
                break
        if not armed:
            out["error"] = "the arm could not be armed: " + json.dumps(transitions[-3:])
            return out
        # baseline: the same hold without input, as long as the fuzz will take (10 s at most), so the
        # fuzz's deadline misses are read against this machine's own rate at this moment
        baseline_start = time.monotonic()
        time.sleep(min(10.0, n_inputs / rate_hz))  # a measured idle window, not synchronisation
        fuzz_start = time.monotonic()
        sent: Counter[str] = Counter()
        delivered_to: Counter[str] = Counter()  # authenticated puts per key (the ACL lets them through)
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        crashed_at = None
        for i in range(n_inputs):
            inp = gen.next()
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing the sender to the bounded rate, not synchronisation
            try:
                # BLOCK: the local session never drops an input under congestion, so every input an
                # authenticated session sent reaches the service and must be accounted for there
                sessions[inp.session].put(
                    inp.key, inp.payload, congestion_control=zenoh.CongestionControl.BLOCK
                )
            except zenoh.ZError as exc:  # an oversized put the local session itself refuses
                sent[f"{inp.category} (refused locally: {type(exc).__name__})"] += 1
                continue
            sent[inp.category] += 1
            if inp.session in ("operator", "safety") and inp.category != "wrong_role":
                delivered_to[inp.key] += 1
            if i % 500 == 0 and not desk.alive:
                crashed_at = i
                break
        fuzz_end = time.monotonic()
        # one more harmless command per operator key after the rate-limit window: it reports the
        # last window's drops and, once audited, marks the end of the fuzz in the log
        time.sleep(FLUSH_WAIT_S)
        markers = {}
        for key in (keys.voice_command, keys.console_command):
            doc = gen._valid(key, "show path", "fuzz-end")
            markers[key] = doc["seq"]
            sessions["operator"].put(
                key, json.dumps(doc).encode(), congestion_control=zenoh.CongestionControl.BLOCK
            )
        for key in (keys.safety_stop, keys.safety_reset):  # malformed: reported, never a stop
            sessions["safety"].put(key, b"{}", congestion_control=zenoh.CongestionControl.BLOCK)
            delivered_to[key] += 1
        key_of_channel = {c.name: k for k, c in command_channels(keys).items()}

        def record_key(r: dict) -> str | None:
            d = r.get("details", {})
            return d.get("key") or key_of_channel.get(d.get("channel"))

        deadline = time.monotonic() + 30.0
        records: list[dict] = []
        while time.monotonic() < deadline:
            records = _audit_records(desk.audit_path)
            seen = {(record_key(r), r.get("details", {}).get("seq")) for r in records}
            if all((k, s) in seen for k, s in markers.items()) or not desk.alive:
                # the last refusal counts are recorded when their one-second window closes
                time.sleep(FLUSH_WAIT_S)
                records = _audit_records(desk.audit_path)
                break
            time.sleep(0.2)  # polling a file another process appends to
        alive = desk.alive
        unintended = [t for t in transitions if t["t"] >= fuzz_start and t["state"] != "armed"]

        def misses(t0: float, t1: float) -> tuple[float, float]:
            window = [s for s in loop_stats if t0 <= s[0] <= t1]
            if len(window) < 2:
                return 0.0, 0.0
            return window[-1][1] - window[0][1], window[-1][2] - window[0][2]

        cycles, overruns = misses(fuzz_start, fuzz_end)
        base_cycles, base_overruns = misses(baseline_start, fuzz_start)
        codes: Counter[str] = Counter()
        intake_by_key: Counter[str] = Counter()
        rate_limited_by_key: Counter[str] = Counter()
        for r in records:
            d, key = r.get("details", {}), record_key(r)
            if r.get("kind") == "refusal" and r.get("code") == "rate_limited":
                rate_limited_by_key[key] += int(d.get("dropped", 0))
                codes["refusal:rate_limited (messages in aggregates)"] += int(d.get("dropped", 0))
                continue
            if r.get("kind") == "refusal" and r.get("code") == "refusals_counted":
                # refusals beyond the per-second record budget, counted into one record per key and reason
                rate_limited_by_key[key] += int(d.get("count", 0))
                codes[f"refusal:{d.get('code')} (counted in aggregates)"] += int(d.get("count", 0))
                continue
            # the gateway's intake records only (admitted, stop latched, refused on arrival): the
            # dispatcher's later decision on an admitted command is a second record of the same input
            intake = (r.get("kind") == "command" and r.get("code") in ("admitted", "stop")) or (
                r.get("kind") == "refusal" and "key" in d
            )
            if intake and key in delivered_to and d.get("sender") != "fuzz-driver":
                if d.get("sender") == "fuzz-end":
                    continue
                codes[f"{r.get('kind')}:{r.get('code')}"] += 1
                intake_by_key[key] += 1
        observer.close()
        token.undeclare()
        out.update(
            inputs_sent=sum(sent.values()),
            per_category=dict(sorted(sent.items())),
            seconds=fuzz_end - fuzz_start,
            service_alive=alive,
            crashes=0 if alive and crashed_at is None else 1,
            crashed_after_inputs=crashed_at,
            unintended_state_changes=len(unintended),
            state_changes=unintended[:20],
            loop_cycles=cycles,
            loop_overruns=overruns,
            loop_miss_pct=100.0 * overruns / cycles if cycles else math.nan,
            baseline_cycles=base_cycles,
            baseline_overruns=base_overruns,
            baseline_miss_pct=100.0 * base_overruns / base_cycles if base_cycles else math.nan,
            audit_codes=dict(codes.most_common()),
            delivered_by_key=dict(delivered_to),
            audited_by_key={k: intake_by_key[k] + rate_limited_by_key[k] for k in delivered_to},
        )
    finally:
        from rtctl.service_process import close_sessions

        close_sessions(sessions.values())
        code = desk.close()
        out["service_exit_code"] = code
        out["service_output_tail"] = "".join(desk.output[-5:])
    verify = _verify_audit(desk.audit_path)
    out["audit_verified"], out["audit_verify_message"] = verify
    return out


def _verify_audit(path) -> tuple[bool, str]:
    from safety.audit import verify_file

    report = verify_file(path)
    return report.ok, "; ".join(report.errors[:3]) or "chain intact"


def report(data: dict[str, Any], json_path: str | None) -> int:
    from rtctl.bench.report import print_table, write_json

    if data.get("error"):
        print(f"rtctl bench fuzz: stopped: {data['error']}")
        write_json(json_path, data)
        return 1
    print_table(
        f"rtctl bench fuzz: {data['inputs_sent']} hostile inputs in {data['seconds']:.0f} s "
        f"against the running service (armed, holding)",
        ["category", "inputs"],
        [[k, v] for k, v in data["per_category"].items()],
    )
    unaccounted = {
        k: data["delivered_by_key"][k] - data["audited_by_key"].get(k, 0)
        for k in data["delivered_by_key"]
        if data["delivered_by_key"][k] > data["audited_by_key"].get(k, 0)
    }
    rows = [
        ["unintended state changes", data["unintended_state_changes"], 0],
        ["service crashes", data["crashes"], 0],
        ["loop deadline misses % during the fuzz", data["loop_miss_pct"], MISS_TARGET_PCT],
        ["loop deadline misses % holding, no input (baseline)", data["baseline_miss_pct"], ""],
        ["loop cycles during the fuzz", data["loop_cycles"], ""],
        ["audit chain verified", "yes" if data["audit_verified"] else "NO", "yes"],
        ["delivered inputs not in the audit log", sum(unaccounted.values()), 0],
        ["service exit code", data["service_exit_code"], 0],
    ]
    print_table("outcome", ["measured", "value", "target"], rows)
    print_table(
        "audit records of the fuzz window",
        ["code", "count"],
        [[k, v] for k, v in data["audit_codes"].items()],
    )
    for change in data["state_changes"]:
        print(f"state change: {change['state']} {change['code']}: {change['reason']}")
    data["unaccounted_by_key"] = unaccounted
    write_json(json_path, data)
    ok = (
        data["unintended_state_changes"] == 0
        and data["crashes"] == 0
        and data["audit_verified"]
        and not unaccounted
        and data["service_exit_code"] == 0
    )
    return 0 if ok else 1


def run(args: argparse.Namespace) -> int:
    if args.inputs < 1 or not (0 < args.rate_hz <= 10_000):
        print("rtctl bench fuzz: --inputs must be >= 1 and --rate-hz in (0, 10000]")
        return 2
    return report(measure(args.inputs, args.rate_hz, args.seed, args.config), args.json)
