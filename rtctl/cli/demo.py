"""`rtctl demo`: the embedded simulator and a scripted session that shows what exists.

Starts `rtctl sim` in a child process on a free loopback address, connects the
real ur-rtde client through the arm adapter, and drives the 500 Hz loop
through a short script, printing what the arm did after each step.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")


class _Printer:
    def __init__(self) -> None:
        self.n = 0

    def step(self, title: str) -> None:
        self.n += 1
        print(f"\n[{self.n}] {title}", flush=True)

    def say(self, text: str) -> None:
        print(f"    {text}", flush=True)


def _mm(v) -> str:
    return "(" + ", ".join(f"{x * 1000:.2f}" for x in v[:3]) + ") mm"


def run_service_part(attempt, say) -> int:
    """Run ``attempt()`` (the service part on a fresh controller); once more when the machine stalled it.

    0 when it ran to the end; 1, with a sentence instead of a traceback, when it stopped: a second
    stall, or any other stop (the exception's text names the stop and the controller's events)."""
    from rtctl.demo_service import SimulatorStalled

    for n in (1, 2):
        try:
            attempt()
            return 0
        except SimulatorStalled as exc:
            if n == 2:
                print(f"\ndemo stopped: the machine stalled the simulated controller twice ({exc}); "
                      "on a machine this loaded, pass --config config/examples/loaded-machine.toml",
                      flush=True)
                return 1
            # the service stopped as it must; the machine, not the service, was at fault: say so, run again
            say(f"the simulated controller stalled ({exc}); the service stopped as it must. "
                "Once more on a fresh controller:")
        except RuntimeError as exc:
            print(f"\ndemo stopped: {exc}", flush=True)
            return 1
    return 1


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from rtctl.arm import ArmAdapter, ArmError
    from rtctl.config import ConfigError, load_config
    from rtctl.loop import ControlLoop
    from rtctl.sim.process import SimulatorProcess
    from safety.reactions import ArmReactions

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"rtctl demo: {exc}", file=sys.stderr)
        return 2
    out = _Printer()
    out.step("start the UR e-series controller simulator in its own process")
    with SimulatorProcess(config=args.config) as sim:
        out.say(f"listening on {sim.host}: dashboard 29999, RTDE 30004, script 30003")
        out.say(f"dashboard 'PolyscopeVersion' -> {sim.command('PolyscopeVersion')!r}")
        cfg.arm.host = sim.host
        arm = ArmAdapter.from_config(cfg)
        out.step("connect the real ur-rtde client (receive, control, IO) through the arm adapter")
        t0 = time.monotonic()
        try:
            arm.connect()
        except ArmError as exc:
            print(f"rtctl demo: {exc}", file=sys.stderr)
            return 1
        out.say(f"connected in {time.monotonic() - t0:.2f} s; control script uploaded and running; "
                f"RTDE watchdog {cfg.arm.watchdog_min_frequency_hz:g} Hz")
        loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop, arm.stale_cause))
        loop.start()  # the loop runs all the time: the RTDE watchdog halts the arm if it pauses
        try:
            loop.wait_until(lambda lp: lp.state is not None, 2.0)
            home = loop.state.tcp_pose.copy()
            out.say(f"TCP at {_mm(home)}, joints {np.round(np.degrees(loop.state.q), 1).tolist()} deg")

            def move(delta_m, label: str) -> None:
                goal = home.copy() if delta_m is None else loop.state.tcp_pose.copy()
                if delta_m is not None:
                    goal[:3] += delta_m
                sim.sim("peaks reset")
                t = time.monotonic()
                loop.call(lambda: loop.move_to(goal))
                loop.wait_until(
                    lambda lp: not lp.moving and np.linalg.norm(lp.state.tcp_speed[:3]) < 1e-4, 10.0
                )
                err = np.linalg.norm(loop.state.tcp_pose[:3] - goal[:3]) * 1000
                peaks = json.loads(sim.sim("peaks"))
                out.say(f"{label}: arrived at {_mm(loop.state.tcp_pose)} in {time.monotonic() - t:.2f} s, "
                        f"error {err:.3f} mm; peak speed {peaks['peak_speed_m_s']:.3f} m/s "
                        f"(limit {cfg.limits.max_speed_m_s}), "
                        f"peak accel {peaks['peak_accel_m_s2']:.2f} m/s^2 "
                        f"(limit {cfg.limits.max_accel_m_s2})")

            out.step(f"Ruckig-limited servoL moves at {cfg.loop.rate_hz:.0f} Hz")
            move(np.array([0.02, 0.0, 0.0]), "20 mm along +x")
            move(np.array([0.0, 0.0, -0.02]), "20 mm along -z")
            s = loop.stats
            out.say(f"{s.cycles} cycles, {s.overruns} deadline misses, {s.servo_commands} servoL commands")

            out.step("seed deposit: pulse standard digital output "
                     f"{cfg.arm.deposit_digital_output} for {cfg.arm.deposit_pulse_s:g} s")
            loop.call(lambda: loop.pulse_output(cfg.arm.deposit_digital_output, cfg.arm.deposit_pulse_s))
            bit = 1 << cfg.arm.deposit_digital_output
            loop.wait_until(lambda lp: not lp.pulses_pending and not (lp.state.digital_out & bit), 2.0)
            for t_s, bit, level in json.loads(sim.sim("io-log")):
                out.say(f"controller saw DO{bit} -> {'high' if level else 'low'} at t = {t_s:.3f} s")

            out.step("stop mid-motion: request_stop -> servoStop in the same cycle")
            goal = loop.state.tcp_pose.copy()
            goal[:3] += [0.0, 0.06, 0.0]
            loop.call(lambda: loop.move_to(goal))
            loop.wait_until(lambda lp: abs(lp.state.tcp_pose[1] - goal[1]) < 0.035, 5.0)
            v, p_stop = loop.call(
                lambda: (float(np.linalg.norm(loop.state.tcp_speed[:3])), loop.state.tcp_pose.copy())
            )
            loop.request_stop("operator_stop", "demo: stop requested mid-motion")
            loop.wait_until(lambda lp: lp.halted and np.linalg.norm(lp.state.tcp_speed[:3]) < 1e-4, 3.0)
            d = np.linalg.norm(loop.state.tcp_pose[:3] - p_stop[:3]) * 1000
            a = cfg.stop.deceleration_m_s2
            out.say(f"stopped at {v:.3f} m/s: travelled {d:.2f} mm after the request; "
                    f"v^2/2a = {v * v / (2 * a) * 1000:.2f} mm at {a} m/s^2 (+ servo lag)")
            out.say(f"stop record: {loop.stats.stops[-1].code}: {loop.stats.stops[-1].reason}")
            loop.call(loop.clear_halt)

            out.step("fault: the controller raises a protective stop")
            sim.sim("protective-stop demo fault")
            loop.wait_until(lambda lp: lp.halted, 2.0)
            out.say(f"loop: {loop.stats.stops[-1].code}: {loop.stats.stops[-1].reason}")
            out.say(f"dashboard 'safetystatus' -> {sim.command('safetystatus')!r}")
            unlocked = sim.command("unlock protective stop")
            out.say(f"dashboard 'unlock protective stop' (at once) -> {unlocked!r}")
            out.say(f"recovering on request (unlock after {cfg.simulator.unlock_delay_s:g} s, "
                    "reupload script) ...")
            t = time.monotonic()
            # recovery talks to the dashboard and reuploads the script: never from the streaming thread
            loop.recover_protective_stop(timeout_s=cfg.simulator.unlock_delay_s + 10)
            loop.call(loop.clear_halt)
            loop.wait_until(lambda lp: lp.state.program_running, 2.0)
            out.say(f"recovered in {time.monotonic() - t:.1f} s; "
                    f"script running: {loop.state.program_running}")
            out.step("return home")
            move(None, "home")
        finally:
            loop.shutdown()
            arm.disconnect()

    from rtctl.demo_service import run_service_demo

    out.step("the service on a fresh controller: registration, live tracking, commands, a seed, "
             "a safety stop")

    def on_fresh_controller() -> None:
        with SimulatorProcess(config=args.config) as sim:
            cfg.arm.host = sim.host
            run_service_demo(cfg, sim, out.say)

    if run_service_part(on_fresh_controller, out.say) != 0:
        return 1
    print("\ndemo finished: simulators stopped", flush=True)
    return 0
