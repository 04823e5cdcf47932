"""`rtctl bench stop` / `rtctl bench command`: command path latency, Zenoh put -> arm command.

Setup (all real): the controller simulator in its own process and the service itself
(:class:`rtctl.service.Service`, what `rtctl run` builds: the arm connection process, or ur-rtde
in-process with ``--in-process``, the 500 Hz loop, supervision, the Zenoh session enforcing passwords
and the ACL), timed through its probe hook (:mod:`rtctl.probe`).  Each go moves between two poses
(:class:`rtctl.jog_targeting.JogTargeting` in place of a plan).  A console process (operator and
safety sessions) drives trials: reset, arm, select, go, wait until moving, then stop.

Measured per trial, on ``time.monotonic`` (one system-wide clock on Linux,
so comparable across the three processes), from the moment the console calls
``put`` with the encoded payload (its JSON encoding is timed and reported
apart):

- stop: the console's ``put`` on seed/safety/stop -> the simulator applying
  the servoStop to its arm model (``sim stop-times``: the controller has
  it); beside it, the service latching the stop on its Zenoh callback thread
  (after decoding and checks), the loop issuing servoStop to the arm adapter
  and ur-rtde's handshake returning (the controller's "done");
- command: the console's ``put`` of ``go`` on seed/console/command -> the
  simulator starting a servo stream with the first ``servoL`` (``sim
  servo-starts``); beside it, that servoL call returning in the loop.

Targets: stop p99 <= 4 ms (two cycles), go p99 <= 10 ms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from rtctl.probe import CommandPathProbe

# each go moves the TCP between two poses this far apart (m, rtctl.jog_targeting); diagonal, because a
# single-axis Cartesian move raises RuckigError out of rtctl.motion
JOG_M = (0.008, 0.005, 0.003)
STOP_DELAY_S = 0.03  # the console stops this long after it saw "moving"
FLOOD_PER_S = 1000  # commands per second of the flood phase (1,000/s for 10 s)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=200, help="stop/go trials (default 200)")
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument(
        "--flood-s",
        type=float,
        default=10.0,
        help="then idle this long (baseline) and flood 1,000 commands/s this long (0: skip)",
    )
    parser.add_argument("--in-process", action="store_true",
                        help="ur-rtde in the loop's own process (the baseline) instead of the connection "
                        "process `rtctl run` uses")


def _console(
    bus_json: str, creds_path: str, trials: int, flood_s: float, out_q, netns: str | None = None
) -> None:  # pragma: no cover - child process
    """The driving console (other process): returns put times of go and stop per trial.

    ``netns``: play a host of a :class:`rtctl.netns_lab.NetnsLab` (`rtctl bench deploy`).
    """
    import queue
    import threading

    if netns is not None:  # before zenoh starts any thread
        from rtctl.netns_lab import enter_netns

        enter_netns(netns)

    from rtctl.protocol.bus import BusSettings, Keys, Role, open_session
    from rtctl.protocol.messages import CommandMessage, SafetyMessage, SafetyStateMessage, decode, encode
    from rtctl.rt_threads import ZENOH_THREAD_PREFIXES, NamedThreadPromoter
    from safety.access import load_credentials
    from safety.liveliness import declare_node_token

    bus = BusSettings.model_validate_json(bus_json)
    creds = load_credentials(creds_path)
    keys = Keys(bus.key_prefix)
    op = open_session(bus, Role.OPERATOR, creds)
    sf = open_session(bus, Role.SAFETY, creds)
    token = declare_node_token(sf, keys, Role.SAFETY, "bench-console")
    states: queue.Queue = queue.Queue()
    sub = op.declare_subscriber(
        keys.safety_state, lambda s: states.put(decode(SafetyStateMessage, s.payload.to_bytes()).state)
    )
    console = op.declare_publisher(keys.console_command)
    stop_pub = sf.declare_publisher(keys.safety_stop)
    reset_pub = sf.declare_publisher(keys.safety_reset)
    for pub in (console, stop_pub, reset_pub):
        ready = threading.Event()
        listener = pub.declare_matching_listener(lambda st, ev=ready: st.matching and ev.set())
        if not (pub.matching_status.matching or ready.wait(10.0)):
            out_q.put({"error": "the service never became visible"})
            return
        listener.undeclare()
    # as `rtctl console --role safety` does: the safety console's Zenoh threads at real-time priority
    NamedThreadPromoter(ZENOH_THREAD_PREFIXES, bus.realtime_priority, "zenoh").scan()
    seq = time.time_ns() // 1000

    encode_ms: list[float] = []

    def send(pub, msg) -> float:
        # the latency starts at the put, as the target defines it; the console's own JSON encoding
        # before it is reported apart (a cold pydantic encode takes ~0.2 ms on this VM)
        t0 = time.monotonic()
        payload = encode(msg)
        t = time.monotonic()
        encode_ms.append((t - t0) * 1000.0)
        pub.put(payload)
        return t

    def current_state(timeout_s: float = 1.0) -> str | None:
        """The state the service's queryable answers now: a change notice that came late was taken and
        dropped by a wait for another state, and none comes again while the state holds."""
        for reply in sf.get(keys.safety_state, timeout=timeout_s):
            try:
                return decode(SafetyStateMessage, reply.ok.payload.to_bytes()).state
            except Exception:  # an error reply
                return None
        return None

    def wait_state(want: str, timeout_s: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return current_state() == want
            try:
                if states.get(timeout=left) == want:
                    return True
            except queue.Empty:
                return current_state() == want

    go_t, stop_t, failures = [], [], 0
    send(console, CommandMessage(seq=seq, text="AA3", sender="bench"))
    # warm-up: arming needs the service to have seen this console's safety token
    deadline = time.monotonic() + 30.0
    armed = False
    while not armed and time.monotonic() < deadline:
        seq += 1  # a reset first: the loop may have stopped already (e.g. a late first arm state)
        send(reset_pub, SafetyMessage(seq=seq, reason="bench warm-up", sender="bench-safety"))
        wait_state("idle", timeout_s=0.2)
        seq += 1
        send(console, CommandMessage(seq=seq, text="arm", sender="bench"))
        armed = wait_state("armed", timeout_s=0.5)
    seq += 1
    send(console, CommandMessage(seq=seq, text="disarm", sender="bench"))
    if not (armed and wait_state("idle")):
        out_q.put({"error": "the service never armed (safety token not seen?)"})
        return
    state = "idle"
    for _ in range(trials):
        if state != "idle":
            # reset and arm come from two sessions (no order between them): wait for idle
            seq += 1
            send(reset_pub, SafetyMessage(seq=seq, reason="bench", sender="bench-safety"))
            if not wait_state("idle"):
                failures += 1
                continue
            state = "idle"
        seq += 1
        send(console, CommandMessage(seq=seq, text="arm", sender="bench"))
        if not wait_state("armed"):
            failures += 1
            state = "unknown"
            continue
        state = "armed"
        seq += 1
        t_go = send(console, CommandMessage(seq=seq, text="go", sender="bench"))
        if not wait_state("moving"):
            failures += 1
            state = "unknown"
            continue
        time.sleep(STOP_DELAY_S)  # let the motion run a little: a stop of a moving arm is what is measured
        seq += 1
        t_stop = send(stop_pub, SafetyMessage(seq=seq, reason="bench", sender="bench-safety"))
        state = "stopped"
        if not wait_state("stopped"):
            failures += 1
            continue
        go_t.append(t_go)
        stop_t.append(t_stop)
    flood_sent = 0
    if flood_s > 0:
        seq += 1
        send(reset_pub, SafetyMessage(seq=seq, reason="bench flood", sender="bench-safety"))
        wait_state("idle")
        out_q.put({"phase": "baseline"})
        time.sleep(flood_s)  # the loop idles: the baseline of its deadline misses
        out_q.put({"phase": "flood"})
        end = time.monotonic() + flood_s
        texts = ("show path", "hide path", "AB2", "dance")  # display commands and an unknown one
        while time.monotonic() < end:
            burst_end = time.monotonic() + 0.01
            for _ in range(FLOOD_PER_S // 100):
                seq += 1
                console.put(encode(CommandMessage(seq=seq, text=texts[flood_sent % 4], sender="bench-flood")))
                flood_sent += 1
            time.sleep(max(0.0, burst_end - time.monotonic()))
        out_q.put({"phase": "end"})
    out_q.put(
        {
            "go_put_s": go_t,
            "stop_put_s": stop_t,
            "failures": failures,
            "flood_sent": flood_sent,
            "console_encode_ms": encode_ms,
        }
    )
    sub.undeclare()
    token.undeclare()
    op.close()
    sf.close()


class _Timestamps(CommandPathProbe):
    """The service's probe hook: when each stop was latched, issued and returned, and when the first
    servoL towards each goal returned (``time.monotonic``, the console's clock too)."""

    def __init__(self) -> None:
        self.stop_latched_s: list[float] = []
        self.stop_issued_s: list[float] = []
        self.stop_returned_s: list[float] = []
        self.goal_servo_s: list[float] = []

    def stop_latched(self, t_s: float) -> None:
        self.stop_latched_s.append(t_s)

    def stop_issued(self, t_s: float) -> None:
        self.stop_issued_s.append(t_s)

    def stop_returned(self, t_s: float) -> None:
        self.stop_returned_s.append(t_s)

    def goal_servo_sent(self, t_s: float) -> None:
        self.goal_servo_s.append(t_s)


def _match(puts: list[float], events: list[float], max_gap_s: float = 1.0) -> list[float]:
    """Latency of each put to the first event at or after it (within ``max_gap_s``), in ms."""
    out, j = [], 0
    for t in puts:
        while j < len(events) and events[j] < t:
            j += 1
        if j < len(events) and events[j] - t <= max_gap_s:
            out.append((events[j] - t) * 1000.0)
    return out


def measure(
    trials: int,
    config: str | None,
    flood_s: float = 0.0,
    *,
    bus: Any = None,
    credentials_path: str | Path | None = None,
    console_netns: str | None = None,
    in_process: bool = False,
) -> dict[str, Any]:
    """Run the trials; returns go and stop latencies (ms) and the loop's figures.

    ``bus`` (a BusSettings), ``credentials_path`` and ``console_netns``: the
    several-machine run of `rtctl bench deploy` (the service behind a router,
    the console on another host); default: loopback, fresh credentials.
    """
    import socket
    import threading
    from collections import Counter

    from rtctl.arm import ArmAdapter
    from rtctl.config import load_config
    from rtctl.jog_targeting import JogTargeting
    from rtctl.service import Service
    from rtctl.sim.process import SimulatorProcess, dashboard
    from safety.access import generate_credentials, load_credentials, open_service_session
    from safety.audit import read_records
    from safety.machine import SafetyState

    cfg = load_config(config)
    tmp = tempfile.TemporaryDirectory(prefix="rtctl-bench-stop-")
    creds_path = credentials_path or generate_credentials(Path(tmp.name) / "credentials.toml")
    creds = load_credentials(creds_path)
    if bus is not None:
        cfg.bus = bus
    else:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            cfg.bus.service_endpoints = [f"tcp/127.0.0.1:{s.getsockname()[1]}"]
    # no camera in this bench: the live registration's age is not a condition of arming or moving
    cfg.safety.staleness.check_registration = False
    probe = _Timestamps()
    stop_seen: list[float] = []
    go_seen: list[float] = []
    with SimulatorProcess(config=config) as sim:
        cfg.arm.host = sim.host
        # default: as `rtctl run`, ur-rtde in its connection process (stops written one way)
        arm = ArmAdapter.from_config(cfg) if in_process else None
        session = open_service_session(cfg.bus, creds)
        service = Service(cfg, JogTargeting(JOG_M), session, arm=arm, probe=probe,
                          audit_path=str(Path(tmp.name) / "audit.jsonl"), node_name="bench-service")
        loop, sup = service.loop, service.supervision
        try:
            out_q = multiprocessing.get_context("spawn").Queue()
            child = multiprocessing.get_context("spawn").Process(
                target=_console,
                args=(cfg.bus.model_dump_json(), str(creds_path), trials, flood_s, out_q, console_netns),
                daemon=True,
            )
            child.start()
            result: dict[str, Any] = {}
            done = threading.Event()

            phases: dict[str, tuple[int, int, int]] = {}

            def collect():
                while True:
                    item = out_q.get()
                    if "phase" in item:  # snapshot the loop's counters at each phase boundary
                        phases[item["phase"]] = (
                            loop.stats.cycles,
                            loop.pacer.stats.overruns,
                            len(loop.stats.stops),
                        )
                        continue
                    result.update(item)
                    done.set()
                    return

            threading.Thread(target=collect, daemon=True).start()
            # the service last: the controller's RTDE watchdog (10 Hz) stops the script if the loop does not
            # run within 100 ms of the connect (spawning the console process takes longer on a loaded machine)
            service.start()
            while not done.wait(0.5) and child.is_alive():
                pass
            done.wait(10.0)  # the console may exit right after handing over its results
            child.join(10)
            stats = loop.stats
            final_state = sup.supervisor.state
            service.close()
            records = list(read_records(Path(tmp.name) / "audit.jsonl"))
            refusals = Counter(r["code"] for r in records if r["kind"] == "refusal")
            flood_audited = sum(1 for r in records if (r.get("details") or {}).get("sender") == "bench-flood")
            stop_codes = Counter(r["code"] for r in records if r["kind"] == "stop")
            recoveries = sum(1 for r in records if r["code"] == "arm_recovered")
            try:  # what the controller saw (protective stops, program stops), for the report
                sim_events = json.loads(dashboard(sim.host, "sim events").removeprefix("ok "))[-20:]
            except Exception as exc:  # diagnostics only
                sim_events = [f"could not read sim events: {exc}"]
            # when the controller applied each stop (system-wide monotonic clock, like the puts)
            stop_seen.extend(json.loads(dashboard(sim.host, "sim stop-times")))
            go_seen.extend(json.loads(dashboard(sim.host, "sim servo-starts")))
        finally:
            service.close()  # again after a failure (closing twice is safe)
            session.close()
    if "error" in result:
        raise RuntimeError(
            f"{result['error']}; refusals {dict(refusals)}, stops {dict(stop_codes)}, "
            f"controller events {sim_events}"
        )
    flood = {}
    if {"baseline", "flood", "end"} <= phases.keys():
        (c0, o0, _), (c1, o1, s1), (c2, o2, s2) = phases["baseline"], phases["flood"], phases["end"]
        base_pct = 100.0 * (o1 - o0) / max(c1 - c0, 1)
        flood_pct = 100.0 * (o2 - o1) / max(c2 - c1, 1)
        flood = {
            "seconds": flood_s,
            "commands_sent": result.get("flood_sent", 0),
            "baseline_deadline_miss_pct": base_pct,
            "flood_deadline_miss_pct": flood_pct,
            "stops_during_flood": s2 - s1,
            "cycles_baseline": c1 - c0,
            "cycles_flood": c2 - c1,
            "flood_commands_audited": flood_audited,
        }
    stop_ms = _match(result.get("stop_put_s", []), probe.stop_returned_s)
    stop_issued_ms = _match(result.get("stop_put_s", []), probe.stop_issued_s)
    stop_latched_ms = _match(result.get("stop_put_s", []), probe.stop_latched_s)
    stop_seen_ms = _match(result.get("stop_put_s", []), stop_seen)
    # the adapter's part: the loop's servoStop -> the controller has it (the 2 ms control-cycle budget)
    issued_to_seen_ms = _match(probe.stop_issued_s, stop_seen, max_gap_s=0.1)
    go_ms = _match(result.get("go_put_s", []), probe.goal_servo_s)
    go_seen_ms = _match(result.get("go_put_s", []), go_seen)
    return {
        "trials_requested": trials,
        "trial_failures": result.get("failures", 0),
        "stop_ms": stop_ms,
        "stop_issued_ms": stop_issued_ms,
        "stop_issued_to_seen_ms": issued_to_seen_ms,
        "stop_latched_ms": stop_latched_ms,
        "console_encode_ms": result.get("console_encode_ms", []),
        "stop_seen_ms": stop_seen_ms,
        "go_ms": go_ms,
        "go_seen_ms": go_seen_ms,
        "loop": {
            "cycles": stats.cycles,
            "overruns": stats.overruns,
            "max_consecutive_overruns": stats.max_consecutive_overruns,
            "rate_hz": cfg.loop.rate_hz,
        },
        "refusals": dict(refusals),
        "stops": dict(stop_codes),
        "flood": flood,
        "sim_events": sim_events,
        "arm_recoveries": recoveries,
        "final_state": final_state.value if isinstance(final_state, SafetyState) else str(final_state),
        "cpu_count": os.cpu_count(),
    }


def report(kind: str, data: dict[str, Any], json_path: str | None) -> int:
    """Print the table of ``kind`` ("stop" or "command") and write its JSON."""
    from rtctl.bench.report import print_table, summarize, write_json

    target_ms = 4.0 if kind == "stop" else 10.0
    if kind == "stop":
        rows_in = [  # the first row is what the 4 ms target is on: it goes to latency_ms
            ("put -> servoStop seen by the simulator", data["stop_seen_ms"]),
            ("put -> stop latched by the service (Zenoh delivery, decode, checks)", data["stop_latched_ms"]),
            ("put -> servoStop issued by the loop", data["stop_issued_ms"]),
            ("servoStop issued by the loop -> seen by the simulator", data.get("stop_issued_to_seen_ms", [])),
            ("put -> servoStop acknowledged (ur-rtde handshake returned)"
             if data.get("adapter") == "in-process"
             else "put -> servoStop written to the connection process (no reply waited for)",
             data["stop_ms"]),
        ]
    else:
        rows_in = [
            ("put of go -> first servoL seen by the simulator", data["go_seen_ms"]),
            ("put of go -> first servoL towards the goal returned", data["go_ms"]),
        ]
    rows, stats = [], []
    for what, samples in rows_in:
        lat = summarize(samples, (50, 99))
        stats.append(lat)
        rows.append(
            [
                what,
                len(samples),
                lat["p50"],
                lat["p99"],
                lat["max"],
                target_ms,
                data["trial_failures"],
                data["loop"]["overruns"],
            ]
        )
    print_table(
        f"rtctl bench {kind}: Zenoh put in another process -> the arm adapter (500 Hz loop, simulator)",
        [
            "measured",
            "trials",
            "p50 ms",
            "p99 ms",
            "max ms",
            "target p99 ms",
            "failed trials",
            "loop overruns",
        ],
        rows,
    )
    samples = rows_in[0][1]
    lat = stats[0]
    out = {
        "trials": len(samples),
        "latency_ms": {"p50": lat["p50"], "p99": lat["p99"], "max": lat["max"]},
        "target_p99_ms": target_ms,
        "measured": rows_in[0][0],
        "samples_ms": samples,
        "other": {
            k: v for k, v in data.items() if k not in ("stop_seen_ms", "go_seen_ms", "console_encode_ms")
        },
    }
    fl = data.get("flood") or {}
    if fl:
        print_table(
            f"flood: {fl['commands_sent']} commands in {fl['seconds']:.0f} s on seed/console/command",
            ["phase", "cycles", "deadline miss %", "stops"],
            [
                ["baseline (idle)", fl["cycles_baseline"], fl["baseline_deadline_miss_pct"], 0],
                ["flood", fl["cycles_flood"], fl["flood_deadline_miss_pct"], fl["stops_during_flood"]],
            ],
        )
        out["flood"] = fl
    if kind == "stop":
        latched, issued = stats[1], stats[2]
        out["latched_latency_ms"] = {"p50": latched["p50"], "p99": latched["p99"], "max": latched["max"]}
        out["issued_latency_ms"] = {"p50": issued["p50"], "p99": issued["p99"], "max": issued["max"]}
    enc = summarize(data.get("console_encode_ms") or [], (50, 99))
    out["console_encode_ms"] = {"p50": enc["p50"], "p99": enc["p99"], "max": enc["max"]}
    print(
        f"the console's JSON encoding before each put (not in the latencies above): "
        f"p50 {enc['p50']:.3f} ms, p99 {enc['p99']:.3f} ms"
    )
    write_json(json_path, out)
    return 0 if samples else 1


def measured_or_stopped(kind: str, args: argparse.Namespace) -> dict[str, Any] | None:
    """measure() for `rtctl bench KIND`; None, with the sentence printed, when the run met a stop or a
    failure it could not go on from (a benchmark reports it, never a traceback)."""
    try:
        return measure(args.trials, args.config, args.flood_s, in_process=args.in_process)
    except RuntimeError as exc:
        print(f"rtctl bench {kind}: stopped, no figures: {exc}")
        return None


def run(args: argparse.Namespace) -> int:
    data = measured_or_stopped("stop", args)
    if data is None:
        return 1
    data["adapter"] = "in-process" if args.in_process else "process"
    return report("stop", data, args.json)
