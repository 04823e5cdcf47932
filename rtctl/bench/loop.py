"""`rtctl bench loop`: the 500 Hz servoL loop against the simulator in another process.

Streams back-and-forth Cartesian moves (20 mm, the configured limits) for
``--seconds`` idle, then again with the machine loaded by one CPU-bound
process, and reports per phase: achieved rate, deadline misses, cycle compute
time (the loop's own work: state read, Ruckig step, checks; the servoL call
excluded), servoL call time, the whole cycle's work (both), and tracking
error (distance between the commanded target and the measured TCP; during
motion it includes the servo lag of lookahead + 1/bandwidth, about 34 ms x
speed).  The simulator's own timing is not a benchmark of a real controller;
the loop's figures are.

``--adapter both`` (default) measures the adapter `rtctl run` uses (ur-rtde in
a connection process, :class:`rtctl.arm_process.ArmProcess`) and, in the same
command against the same simulator, ur-rtde in the loop's own process
(:class:`rtctl.arm.ArmAdapter`, the baseline), and reports their ratios.  The
top level of the JSON is the connection-process adapter's, ``in_process`` the
baseline's.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="streaming time per phase (default 60)")
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--no-load", action="store_true", help="skip the loaded phase")
    parser.add_argument("--adapter", choices=("both", "process", "in-process"), default="both",
                        help="ur-rtde in a connection process (what rtctl run uses), in the loop's process, "
                        "or both in turn with their ratios (default)")


MAX_STOPS_CARRIED = 20  # a phase streams on after this many stops, not after more (the link is gone then)
RESUME_AFTER_STOP_S = 0.5  # a phase streams on this long after a stop


def _burn(start) -> None:  # pragma: no cover - runs in a child process
    start.wait()
    x = 0
    while True:
        x += 1


def _phase(loop, seconds: float, amplitude_m: float) -> dict:
    """One measured phase on a loop running in its own thread (:meth:`ControlLoop.start`).

    The loop never pauses between phases (a pause longer than the RTDE
    watchdog's 100 ms stops the control script): set-up and read-out run in
    the loop thread through :meth:`ControlLoop.call`, the statistics are
    computed here while the arm holds still at home, outside the window.
    """
    import numpy as np

    from rtctl.bench.report import summarize

    k = [0]
    goals: list = []
    first_stop = [0]

    def next_goal() -> None:
        k[0] += 1
        loop.move_to(goals[k[0] % 2])

    def carry_on(lp, state, now) -> None:
        # a stop (counted in the phase's "stops") ends a motion with no motion_finished: the benchmark
        # has no safety officer, so it clears the halt and streams on, or the rest of the phase would
        # measure a parked arm; after a pause, or a stale stream would count as one stop per cycle
        if (lp.halted and goals and len(lp.stats.stops) - first_stop[0] < MAX_STOPS_CARRIED
                and now - lp.stats.stops[-1].time_s >= RESUME_AFTER_STOP_S):
            lp.clear_halt()
            next_goal()

    def begin():
        # a fresh ring buffer: what it holds now is the settling / homing between phases (a few hundred)
        loop.records = type(loop.records)(maxlen=loop.records.maxlen)
        home = loop.state.tcp_pose.copy()
        goals[:] = [home.copy(), home.copy()]
        goals[0][0] += amplitude_m
        loop.motion_finished = lambda: loop.post(next_goal)
        if loop.halted:  # a stop between the phases
            loop.clear_halt()
        loop.move_to(goals[0])
        loop.hooks.append(carry_on)
        st = loop.stats
        first_stop[0] = len(st.stops)
        return home, (st.cycles, st.overruns, st.skipped, loop.clock())

    def end():
        loop.motion_finished = None
        loop.hooks.remove(carry_on)
        goals.clear()
        st = loop.stats
        counters = (st.cycles, st.overruns, st.skipped, loop.clock())
        # hand the phase's buffer to the caller and keep recording into a fresh one: freeing 30 k
        # records in the loop thread took 25 ms (the next begin() replaced the buffer here before)
        recs, loop.records = loop.records, type(loop.records)(maxlen=loop.records.maxlen)
        return recs, counters, [s.code for s in st.stops[first_stop[0]:]]

    home, (c0, o0, s0, t0) = loop.call(begin)
    loop.wait_until(lambda lp: lp.clock() - t0 >= seconds, timeout_s=seconds + 30.0)
    recs, (c1, o1, s1, t1), stops = loop.call(end)
    # return home gently for the next phase, then read the records while the arm holds
    loop.call(lambda: (loop.clear_halt(), loop.move_to(home)))
    loop.wait_until(lambda lp: not lp.moving, timeout_s=10.0)
    elapsed = t1 - t0
    cycles = c1 - c0
    recs = list(recs)
    compute = [r.compute_us for r in recs]
    servo = [r.servo_call_us for r in recs if r.target is not None]
    work = [r.compute_us + r.servo_call_us for r in recs]
    track = [r.tracking_error_mm for r in recs if r.target is not None and np.isfinite(r.tracking_error_mm)]
    return {
        "seconds": elapsed,
        "cycles": cycles,
        "rate_hz": cycles / elapsed,
        "deadline_miss_pct": 100.0 * (o1 - o0) / max(cycles, 1),
        "skipped_cycles": s1 - s0,
        "max_consecutive_overruns": loop.stats.max_consecutive_overruns,
        "cycle_compute_us": summarize(compute),
        "servol_call_us": summarize(servo),
        "cycle_us": summarize(work),
        "tracking_error_mm": summarize(track),
        "moves": k[0] + 1,
        "stops": stops,
    }


def run(args: argparse.Namespace) -> int:
    import math
    import sys

    from rtctl.arm import ArmError
    from rtctl.bench.report import print_table, write_json
    from rtctl.config import ConfigError, load_config
    from rtctl.sim.process import SimulatorProcess

    if not (math.isfinite(args.seconds) and 1.0 <= args.seconds <= 3600.0):
        print(f"rtctl bench loop: --seconds must be 1..3600 s, got {args.seconds}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"rtctl bench loop: {exc}", file=sys.stderr)
        return 2
    results: dict = {"config": {"rate_hz": cfg.loop.rate_hz, "lookahead_s": cfg.servo.lookahead_s,
                                "gain": cfg.servo.gain, "realtime_priority": cfg.loop.realtime_priority,
                                "max_speed_m_s": cfg.limits.max_speed_m_s,
                                "max_accel_m_s2": cfg.limits.max_accel_m_s2},
                     "cpu_count": os.cpu_count()}
    kinds = {"both": ("in-process", "process"), "process": ("process",), "in-process": ("in-process",)}
    measured: dict[str, dict] = {}
    with SimulatorProcess(config=args.config) as sim:
        cfg.arm.host = sim.host
        for kind in kinds[args.adapter]:
            try:
                measured[kind] = _measure(kind, cfg, args)
            except ArmError as exc:  # reported, not a traceback: the other adapter's figures still count
                measured[kind] = {"error": f"{exc.code}: {exc}"}
                print(f"rtctl bench loop: the {kind} adapter failed: {exc}", file=sys.stderr)
    main = measured.get("process") or measured["in-process"]
    results.update(main)
    results["adapter"] = "process" if "process" in measured else "in-process"
    if "process" in measured and "in-process" in measured:
        results["in_process"] = measured["in-process"]
    rows = []
    for kind, res in measured.items():
        if "error" in res:
            rows.append([kind, "-", "-", "-", "-", "-", "-", "-", "-", "-", "-", "-", "-", res["error"]])
            continue
        for name, r in [("idle", res)] + ([("loaded", res["loaded"])] if "loaded" in res else []):
            rows.append([
                kind, name, r["rate_hz"], r["deadline_miss_pct"], r["cycle_us"]["p50"], r["cycle_us"]["p99"],
                r["cycle_compute_us"]["p50"], r["cycle_compute_us"]["p99"], r["servol_call_us"]["p50"],
                r["servol_call_us"]["p99"], r["tracking_error_mm"]["p50"], r["tracking_error_mm"]["p99"],
                r["tracking_error_mm"]["max"], ",".join(r["stops"]) or "-",
            ])
    print_table(
        f"rtctl bench loop: {args.seconds:.0f} s per phase, {cfg.loop.rate_hz:.0f} Hz servoL "
        "against the simulator",
        ["adapter", "phase", "rate Hz", "miss %", "cycle p50 us", "p99 us", "compute p50 us", "p99 us",
         "servoL p50 us", "p99 us", "track p50 mm", "p99 mm", "max mm", "stops"],
        rows,
    )
    if "loaded" in results:
        ratio = results["loaded"]["cycle_compute_us"]["p99"] / max(results["cycle_compute_us"]["p99"], 1e-9)
        results["loaded_vs_idle_compute_p99_ratio"] = ratio
        print(f"loaded / idle compute p99: {ratio:.2f}x")
    base = results.get("in_process")
    if base is not None and "error" not in base and "error" not in main:
        ratios = {}
        for name, a, b in [("idle", main, base)] + (
            [("loaded", main["loaded"], base["loaded"])] if "loaded" in main and "loaded" in base else []
        ):
            ratios[name] = {q: a["cycle_us"][q] / max(b["cycle_us"][q], 1e-9) for q in ("p50", "p99")}
            print(f"{name}: connection process / in-process cycle p50 {ratios[name]['p50']:.2f}x, "
                  f"p99 {ratios[name]['p99']:.2f}x")
        results["process_vs_in_process_cycle_ratio"] = ratios
    write_json(args.json, results)
    return 0 if "error" not in main else 1


def _measure(kind: str, cfg, args) -> dict:
    """Both phases with one adapter kind ("process" or "in-process") on the running simulator."""
    from rtctl.arm import ArmAdapter
    from rtctl.arm_process import ArmProcess
    from rtctl.loop import ControlLoop
    from safety.reactions import ArmReactions

    # the CPU-bound process is started before the loop runs and only waits: spawning it between the
    # phases took longer than the RTDE watchdog's 100 ms on a busy machine (the loop is not kicking then)
    ctx = multiprocessing.get_context("spawn")
    burn_now = ctx.Event()
    burner = None if args.no_load else ctx.Process(target=_burn, args=(burn_now,), daemon=True)
    if burner is not None:
        burner.start()
    results: dict = {}
    try:
        if kind == "process":
            arm = ArmProcess.from_config(cfg)
        else:
            arm = ArmAdapter.from_config(cfg)
        arm.connect()
        try:
            reactions = ArmReactions.for_loop(cfg.loop, arm.stale_cause)
            keep = int(cfg.loop.rate_hz * args.seconds * 1.2) + 10
            loop = ControlLoop(cfg, arm, reactions=reactions, record_cycles=keep)
            loop.start()
            try:
                loop.wait_until(lambda lp: lp.stats.cycles >= 100, timeout_s=10.0)  # settled
                results.update(_phase(loop, args.seconds, 0.02))
                if burner is not None:
                    burn_now.set()
                    results["loaded"] = _phase(loop, args.seconds, 0.02)
            finally:
                loop.shutdown()
        finally:
            arm.disconnect()
    finally:
        if burner is not None:
            burner.terminate()
            burner.join(5)
    return results
