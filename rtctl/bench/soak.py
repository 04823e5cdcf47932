"""`rtctl bench soak --minutes N`: random valid procedures against the running service for N minutes.

The deployment is README's desk setup in child processes (:class:`rtctl.service_process.DeskService`)
with live registration on: this process tracks the simulated breathing patient's skin markers
(:mod:`perception.tracking`, the same code as `rtctl track`) and publishes seed/registration/live as
the tracking node does, so the breathing correction and its staleness check run all along.  Every
``--voice-every`` procedures the target is selected by voice: a speech node (`rtctl listen --wav`, a
child process logged in as the operator) on a committed WAV fixture.

A procedure: select a random planned target, arm, go; then either let the needle sequence run to its
end (approach, insertion, deposit, retraction: back to armed), or stop it at a random moment from the
safety console and reset.  Sometimes disarm.  Measured over time:

- the service's resident memory (VmRSS of its PID), growth per hour from a least-squares line;
- loop deadline misses per minute (the service's own counters on seed/robot/state);
- stop latency (the console's put -> servoStop applied by the simulator, ``sim stop-times``) per
  window, p50 / p99;
- commands lost: every command the soak sent has its intake record in the audit log (by sender
  and seq); audit records lost: the hash chain and seq continuity verify;
- stops nobody asked for (their codes), procedures completed, stopped, failed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]  # the repository (rtctl/bench/NAME.py)
VOICE_FIXTURES = {"FG2": REPO / "tests" / "speech" / "fixtures" / "fg2_10db.wav"}
RSS_GROWTH_TARGET_MB_H = 5.0
WINDOW_S = 120.0  # stop latency and deadline misses are reported per window of this length
STEP_TIMEOUT_S = 90.0  # a needle sequence at the desk's 10 mm/s takes well under this
VOICE_NODE_TIMEOUT_S = 120.0  # one `rtctl listen --wav` run, torch's start-up included


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=30.0, help="how long (default 30)")
    parser.add_argument("--seed", type=int, default=1, help="random seed of the procedures (default 1)")
    parser.add_argument(
        "--voice-every", type=int, default=5, help="select by voice every N procedures (0: never; default 5)"
    )
    parser.add_argument(
        "--stop-fraction", type=float, default=0.5, help="share of motions stopped by the safety console"
    )
    parser.add_argument("--config", metavar="FILE", help="override file merged on the desk settings")


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def _windows(samples: list[tuple[float, float, float]], t0: float, width_s: float) -> list[dict]:
    """Deadline misses per window of ``width_s`` from (t, cycles, overruns) samples."""
    out = []
    if not samples:
        return out
    end = samples[-1][0]
    start = t0
    while start < end:
        w = [s for s in samples if start <= s[0] < start + width_s]
        if len(w) >= 2:
            cycles, overruns = w[-1][1] - w[0][1], w[-1][2] - w[0][2]
            minutes = (w[-1][0] - w[0][0]) / 60.0
            out.append(
                {
                    "from_min": (start - t0) / 60.0,
                    "cycles": cycles,
                    "overruns": overruns,
                    "misses_per_min": overruns / minutes if minutes > 0 else math.nan,
                    "miss_pct": 100.0 * overruns / cycles if cycles else math.nan,
                }
            )
        start += width_s
    return out


def measure(minutes: float, seed: int, voice_every: int, stop_fraction: float, override_file) -> dict:
    """Run the soak; returns its figures (``error`` set when it could not run)."""
    from rtctl.bench.report import summarize
    from rtctl.bus_observer import ServiceObserver
    from rtctl.config import ConfigError, load_config
    from rtctl.protocol.bus import Keys, Role, open_session
    from rtctl.protocol.plan import load_plan
    from rtctl.service_process import (
        DeskService,
        ServiceStartError,
        simulated_patient_registration,
        start_simulated_tracking,
    )
    from safety.liveliness import declare_node_token

    rng = random.Random(seed)
    out: dict[str, Any] = {"minutes_requested": minutes, "seed": seed, "error": None}
    desk = DeskService(
        override_file,
        overrides={"safety": {"staleness": {"check_registration": True}}},
        registration=simulated_patient_registration(load_config(override_file)),
    )
    try:
        desk.start()
    except (ServiceStartError, ConfigError) as exc:
        out["error"] = f"the service did not start: {exc}"
        return out
    stop_tracking = threading.Event()
    sessions: list = []
    observer = None
    tracking_thread = None
    try:
        cfg, keys = desk.config, Keys(desk.config.bus.key_prefix)
        operator = open_session(cfg.bus, Role.OPERATOR, desk.credentials)
        safety = open_session(cfg.bus, Role.SAFETY, desk.credentials)
        tracking = open_session(cfg.bus, Role.SERVICE, desk.credentials, enforce=False)
        sessions += [operator, safety, tracking]
        token = declare_node_token(safety, keys, Role.SAFETY, "soak-safety-console")
        observer = ServiceObserver(operator, keys)
        tracking_thread = start_simulated_tracking(tracking, cfg, stop_tracking, "soak-tracking")
        plan = load_plan(REPO / "config" / "plans" / "demo_plan.toml", cfg.template)
        targets = [f"{p.hole.name}{i}" for p in plan.paths.values() for i in range(1, len(p.depths_mm) + 1)]
        console = operator.declare_publisher(keys.console_command)
        stop_pub = safety.declare_publisher(keys.safety_stop)
        reset_pub = safety.declare_publisher(keys.safety_reset)
        seq = time.time_ns() // 1000
        sent: list[tuple[str, int]] = []  # (channel, seq) of every command this soak sent
        stop_puts: list[float] = []
        voice_errors: list[str] = []

        def command(text: str) -> None:
            nonlocal seq
            seq += 1
            console.put(json.dumps({"seq": seq, "text": text, "sender": "soak"}).encode())
            sent.append(("console", seq))

        def safety_put(pub, channel: str) -> float:
            nonlocal seq
            seq += 1
            payload = json.dumps({"seq": seq, "sender": "soak-safety", "reason": "soak"}).encode()
            t = time.monotonic()
            pub.put(payload)
            sent.append((channel, seq))
            return t

        def voice_select(target: str) -> bool:
            wav = VOICE_FIXTURES.get(target)
            if wav is None or not wav.exists():
                return False
            try:
                run = subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "rtctl.cli",
                        "listen",
                        "--wav",
                        str(wav),
                        "--config",
                        str(desk.override_path),
                    ],
                    cwd=REPO,
                    capture_output=True,
                    text=True,
                    timeout=VOICE_NODE_TIMEOUT_S,
                    env=dict(os.environ, PYTHONPATH=str(REPO)),
                )
            except subprocess.TimeoutExpired:
                # a speech node that did not finish is the node's failure, not the service's: the
                # procedure goes on with the target typed, and the report says so
                voice_errors.append(f"speech node still running after {VOICE_NODE_TIMEOUT_S:.0f} s: killed")
                return False
            if run.returncode != 0:
                voice_errors.append(f"speech node exit {run.returncode}: {run.stderr.strip()[-200:]}")
            return run.returncode == 0

        # the service must see the safety console's token before arming
        deadline = time.monotonic() + 30.0
        command(rng.choice(targets))
        while True:
            command("arm")
            if observer.wait_state({"armed"}, 1.0):
                break
            if time.monotonic() > deadline:
                out["error"] = "could not arm: " + json.dumps(observer.transitions[-3:])
                return out
        t0 = time.monotonic()
        end = t0 + minutes * 60.0
        rss: list[tuple[float, float]] = [(0.0, _rss_mb(desk.proc.pid))]
        next_rss = t0 + 10.0
        outcomes: Counter[str] = Counter()
        unasked: Counter[str] = Counter()
        unasked_reasons: list[str] = []
        stop_latency: list[tuple[float, float]] = []  # (minute, ms)
        state = "armed"
        n = 0
        while time.monotonic() < end and desk.alive:
            n += 1
            if time.monotonic() >= next_rss:
                rss.append(((time.monotonic() - t0) / 60.0, _rss_mb(desk.proc.pid)))
                next_rss += 10.0
            observer.drain()
            if state == "idle":
                command("arm")
                if observer.wait_state({"armed", "stopped"}, 5.0) != "armed":
                    outcomes["arm_failed"] += 1
                    state = _recover(observer, reset_pub, safety_put, command)
                    continue
            target = "FG2" if voice_every and n % voice_every == 0 else rng.choice(targets)
            if target in VOICE_FIXTURES and voice_every and n % voice_every == 0:
                if voice_select(target):
                    outcomes["selected_by_voice"] += 1
                else:
                    outcomes["voice_failed"] += 1
                    command(target)
            else:
                command(target)
            observer.drain()
            command("go")
            if observer.wait_state({"moving", "stopped"}, 10.0) != "moving":
                outcomes["go_failed"] += 1
                state = _recover(observer, reset_pub, safety_put, command)
                continue
            if rng.random() < stop_fraction:
                got = observer.wait_state({"armed", "stopped"}, rng.uniform(0.2, 3.0))
                if got is None:
                    before = len(json.loads(desk.sim.sim("stop-times")))
                    t_put = safety_put(stop_pub, "safety_stop")
                    stop_puts.append(t_put)
                    if observer.wait_state({"stopped"}, 5.0) != "stopped":
                        outcomes["stop_not_seen"] += 1
                    times = json.loads(desk.sim.sim("stop-times"))
                    later = [t for t in times[before:] if t >= t_put]
                    if later:
                        stop_latency.append(((t_put - t0) / 60.0, (later[0] - t_put) * 1000.0))
                    outcomes["stopped_by_safety_officer"] += 1
                    safety_put(reset_pub, "safety_reset")
                    state = "idle" if observer.wait_state({"idle"}, 5.0) else "unknown"
                    continue
                state = got
            else:
                state = observer.wait_state({"armed", "stopped"}, STEP_TIMEOUT_S) or "unknown"
            if state == "armed":
                outcomes["completed"] += 1
                if rng.random() < 0.1:
                    command("disarm")
                    state = "idle" if observer.wait_state({"idle"}, 5.0) else "unknown"
            else:
                last = observer.transitions[-1] if observer.transitions else {"code": "none", "reason": ""}
                unasked[last.get("code", "?")] += 1
                if len(unasked_reasons) < 10:
                    unasked_reasons.append(f"{last.get('code')}: {last.get('reason')}")
                outcomes["stopped_unasked"] += 1
                state = _recover(observer, reset_pub, safety_put, command)
        elapsed_min = (time.monotonic() - t0) / 60.0
        rss.append((elapsed_min, _rss_mb(desk.proc.pid)))
        alive = desk.alive
        # every command sent has its intake record (admitted, stop latched, or refused with a reason)
        time.sleep(1.0)  # the audit writer fsyncs in batches; the last ones land within its period
        from safety.audit import read_records

        audited = set()
        for r in read_records(desk.audit_path):
            d = r.get("details", {})
            if d.get("sender") in ("soak", "soak-safety") and "seq" in d:
                audited.add(d["seq"])
        lost = [s for _, s in sent if s not in audited]
        warm = [(m, v) for m, v in rss if m >= 1.0] or rss
        slope_mb_h = math.nan
        if len(warm) >= 3:
            slope_mb_h = float(np.polyfit([m for m, _ in warm], [v for _, v in warm], 1)[0]) * 60.0
        stop_windows = []
        for w0 in np.arange(0.0, max(elapsed_min, 1e-9), WINDOW_S / 60.0):
            lat = [ms for m, ms in stop_latency if w0 <= m < w0 + WINDOW_S / 60.0]
            if lat:
                s = summarize(lat, (50, 99))
                stop_windows.append(
                    {"from_min": float(w0), "stops": len(lat), "p50_ms": s["p50"], "p99_ms": s["p99"]}
                )
        all_stops = summarize([ms for _, ms in stop_latency], (50, 99))
        token.undeclare()
        out.update(
            minutes=elapsed_min,
            procedures=n,
            outcomes=dict(outcomes),
            unasked_stop_codes=dict(unasked),
            unasked_stop_reasons=unasked_reasons,
            voice_errors=voice_errors[:5],
            service_alive=alive,
            rss_mb=rss,
            rss_growth_mb_per_h=slope_mb_h,
            deadline_windows=_windows(observer.loop_samples, t0, WINDOW_S),
            stop_windows=stop_windows,
            stop_latency_ms={
                "n": len(stop_latency),
                "p50": all_stops["p50"],
                "p99": all_stops["p99"],
                "max": all_stops["max"],
            },
            commands_sent=len(sent),
            commands_lost=len(lost),
            lost_seqs=lost[:20],
            correction_max_mm=max(observer.corrections_mm, default=math.nan),
        )
    except Exception as exc:  # noqa: BLE001 - a benchmark reports what stopped it, with what it measured
        out["error"] = f"the soak stopped on {type(exc).__name__}: {exc}"
    finally:
        stop_tracking.set()
        if tracking_thread is not None:
            tracking_thread.join(5.0)
        if observer is not None:
            observer.close()
        from rtctl.service_process import close_sessions

        close_sessions(sessions)
        out["service_exit_code"] = desk.close()
        out["service_output_tail"] = "".join(desk.output[-5:])
    from safety.audit import verify_file

    report = verify_file(desk.audit_path)
    out["audit_verified"] = report.ok
    out["audit_verify_message"] = "; ".join(report.errors[:3]) or "chain intact"
    return out


def _recover(observer, reset_pub, safety_put, command) -> str:
    """After an unplanned stop or a refused step: the safety officer resets; returns the state.

    ``observer`` is the soak's :class:`rtctl.bus_observer.ServiceObserver`.
    """
    safety_put(reset_pub, "safety_reset")
    got = observer.wait_state({"idle"}, 10.0)
    if got is None:
        command("disarm")  # an armed arm whose go was refused: back to idle
        got = observer.wait_state({"idle"}, 5.0)
    return got or "unknown"


def report(data: dict, json_path: str | None) -> int:
    from rtctl.bench.report import print_table, write_json

    if data.get("error"):
        print(f"rtctl bench soak: stopped: {data['error']}")
        write_json(json_path, data)
        return 1
    print_table(
        f"rtctl bench soak: {data['procedures']} procedures in {data['minutes']:.1f} min "
        f"(seed {data['seed']})",
        ["outcome", "count"],
        [[k, v] for k, v in sorted(data["outcomes"].items())]
        + [[f"unasked stop: {k}", v] for k, v in sorted(data["unasked_stop_codes"].items())],
    )
    print_table(
        "loop deadline misses per window",
        ["from min", "cycles", "overruns", "misses / min", "miss %"],
        [
            [w["from_min"], w["cycles"], w["overruns"], w["misses_per_min"], w["miss_pct"]]
            for w in data["deadline_windows"]
        ],
    )
    print_table(
        "stop latency (console put -> servoStop at the simulator) per window",
        ["from min", "stops", "p50 ms", "p99 ms"],
        [[w["from_min"], w["stops"], w["p50_ms"], w["p99_ms"]] for w in data["stop_windows"]],
    )
    rss = data["rss_mb"]
    rows = [
        ["RSS at start / end, MB", f"{rss[0][1]:.1f} / {rss[-1][1]:.1f}", ""],
        [
            "RSS growth, MB/h (least squares after the first minute)",
            data["rss_growth_mb_per_h"],
            f"<= {RSS_GROWTH_TARGET_MB_H}",
        ],
        ["commands sent / lost", f"{data['commands_sent']} / {data['commands_lost']}", "lost 0"],
        ["audit chain verified", "yes" if data["audit_verified"] else "NO", "yes"],
        [
            "stop latency p50 / p99 ms (all)",
            f"{data['stop_latency_ms']['p50']:.2f} / {data['stop_latency_ms']['p99']:.2f}",
            "",
        ],
        ["largest breathing correction seen, mm", data["correction_max_mm"], ""],
        [
            "service alive at the end / exit code",
            f"{data['service_alive']} / {data['service_exit_code']}",
            "",
        ],
    ]
    print_table("outcome", ["measured", "value", "target"], rows)
    for reason in data["unasked_stop_reasons"]:
        print(f"unasked stop: {reason}")
    for error in data.get("voice_errors", []):
        print(f"voice selection failed (typed instead): {error}")
    write_json(json_path, data)
    ok = data["commands_lost"] == 0 and data["audit_verified"] and data["service_alive"]
    return 0 if ok else 1


def run(args: argparse.Namespace) -> int:
    if not (0 < args.minutes <= 24 * 60) or args.voice_every < 0 or not (0.0 <= args.stop_fraction <= 1.0):
        print("rtctl bench soak: --minutes in (0, 1440], --voice-every >= 0, --stop-fraction in [0, 1]")
        return 2
    data = measure(args.minutes, args.seed, args.voice_every, args.stop_fraction, args.config)
    return report(data, args.json)
