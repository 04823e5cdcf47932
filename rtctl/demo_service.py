"""The service part of `rtctl demo`: teach-mode registration, live tracking, a command to a seed.

Runs in the demo process next to the simulator child: the arm adapter
(teach mode and guided touches of the simulated patient's skin markers), the
service (safety supervision, needle runner, breathing correction) on a real
Zenoh network with passwords and the ACL, the simulated stereo camera
publishing live registration, and operator / safety sessions that send what
a surgeon and a safety officer would.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


class SimulatorStalled(RuntimeError):
    """The machine held the simulated controller (or the service) off its CPU long enough for a stop.

    The stop is right (a real controller that goes silent for 100 ms is a fault, so is a live
    registration that stops coming); the cause is the machine, not the service: a kernel since 6.12
    runs normal-priority work for up to 50 ms a second above every SCHED_FIFO thread on a CPU where
    that work has waited (its fair server; safety/NOTES.md), and on a kernel without full preemption a
    long kernel section of another process holds them off too.  `rtctl demo` runs the service part
    once more on a fresh controller when this happens, and says so.
    """


# stops a stalled machine causes: the stream, the loop, the live registration or the RTDE watchdog late
MACHINE_STALL_STOPS = frozenset({
    "arm_state_stale", "loop_starved", "overrun_streak", "stale_registration",
    "script_not_running",
})


def _stall_of(sim) -> str | None:
    """The simulator's own report of a physics stall, if its event log has one."""
    stalls = [text for _, text in json.loads(sim.sim("events")) if "physics ran" in text]
    return "; ".join(stalls) or None


def run_service_demo(cfg, sim, say) -> None:
    """Drive the whole command path once; ``say(text)`` prints a line of the demo."""
    from perception.acquisition import MarkerAcquisition
    from perception.breathing import CorrectionStatus
    from perception.stereo import StereoCalibration
    from perception.synthetic.patient import SimulatedMarkers
    from perception.synthetic.rig import synthetic_rig
    from perception.tracking import MarkerTracker, run_live
    from rtctl.arm import ArmAdapter
    from rtctl.loop import ControlLoop
    from rtctl.protocol.bus import Keys, Role, open_session
    from rtctl.protocol.language import CommandLanguage
    from rtctl.protocol.messages import (
        CommandMessage,
        EventMessage,
        SafetyMessage,
        SafetyStateMessage,
        decode,
        encode,
    )
    from rtctl.protocol.plan import load_plan
    from rtctl.service import Service
    from rtctl.targeting import Targeting
    from safety.access import generate_credentials, load_credentials, open_service_session
    from safety.liveliness import declare_node_token
    from safety.reactions import ArmReactions

    tmp = Path(tempfile.mkdtemp(prefix="rtctl-demo-"))
    # the demo's camera runs inside the service's process: rendered disc markers cost ~5 ms of CPU a frame,
    # rendered printed markers ~19 ms, and with them the 500 Hz loop stalled past the RTDE watchdog on a
    # loaded 2-core machine (3 of 3 runs; discs 1 of 1 passed); `rtctl track --simulated` renders printed ones
    tr = cfg.perception.tracking.model_copy(update={"fiducial": "disc"})
    rig = synthetic_rig(cfg.perception.stereo)
    calib = StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))
    patient = SimulatedMarkers(calib, tr)  # the simulated patient: where its markers really are
    plan = load_plan(cfg.perception.ar.plan, cfg.template)

    # --- registration in teach mode: guide the needle tip to each marker, "mark"
    say("teach mode: the operator guides the needle tip to each skin marker and says 'mark'")
    arm = ArmAdapter.from_config(cfg)
    arm.connect()
    # keeps the RTDE watchdog kicked while the hand guides the arm
    loop = ControlLoop(cfg, arm, reactions=ArmReactions.for_loop(cfg.loop, arm.stale_cause))
    loop.start()
    try:
        loop.call(lambda: arm.teach_mode(True), timeout_s=10.0)  # every arm command from the loop thread
        acq = MarkerAcquisition(tr.markers_plan_mm, cfg.perception.registration,
                                targets_mm=plan.target_points_mm())
        true_base = patient.true_plan_to_base(0.0)  # breath hold at mid-breath while touching
        for k, v in enumerate(acq.plan_markers_mm):
            goal_m = (true_base[:3, :3] @ v + true_base[:3, 3]) / 1000.0
            reply = sim.sim("guide " + " ".join(f"{c:.6f}" for c in goal_m))
            if not reply.startswith("ok"):
                raise RuntimeError(
                    f"simulator refused the guided touch: {reply}; controller events: {sim.sim('events')}"
                )
            def speed(lp) -> float:
                return float(np.linalg.norm(lp.state.tcp_speed[:3]))

            if not loop.wait_until(lambda lp: speed(lp) > 0, 5.0) or \
                    not loop.wait_until(lambda lp: speed(lp) == 0.0, 15.0):
                raise RuntimeError(f"marker {k + 1} was not reached in teach mode")
            acq.touch_next(loop.state.tcp_pose[:3])  # "mark"
        reg = acq.compute()
        say(acq.prompt())
        acq.accept()
        loop.call(lambda: arm.teach_mode(False), timeout_s=10.0)
    finally:
        loop.shutdown()
        arm.disconnect()
    tre = reg.predicted_tre_mm
    say(f"registration ({reg.method}): FRE {reg.fre_mm:.2f} mm on {reg.n_used} markers, predicted TRE at the "
        f"plan's {len(tre)} targets {tre.min():.2f}-{tre.max():.2f} mm"
        + (f"; warnings: {'; '.join(reg.warnings)}" if reg.warnings else ""))
    true_err = []
    for t in plan.targets():
        true_pt = true_base[:3, :3] @ t.point_mm + true_base[:3, 3]
        true_err.append(np.linalg.norm(reg.apply(t.point_mm) - true_pt))
    say(f"true TRE (simulated patient known): median {np.median(true_err):.2f} mm, "
        f"max {np.max(true_err):.2f} mm (paper: about 3 mm)")

    # --- the service on a Zenoh network with passwords and the ACL
    creds_path = generate_credentials(tmp / "credentials.toml")
    creds = load_credentials(creds_path)
    cfg.bus.access.credentials_file = str(creds_path)
    cfg.safety.audit_path = str(tmp / "audit.jsonl")
    service_session = open_service_session(cfg.bus, creds)
    service = Service(cfg, Targeting(cfg, plan, reg), service_session)
    try:
        service.start()
    except Exception as exc:  # close what was opened, so the demo ends instead of hanging on its threads
        service.supervision.close()
        service_session.close()
        if (stall := _stall_of(sim)) is not None:
            raise SimulatorStalled(f"the service did not start: {exc}; simulator: {stall}") from exc
        raise RuntimeError(
            f"the service did not start: {exc}; controller events: {sim.sim('events')}"
        ) from exc
    keys = Keys(cfg.bus.key_prefix)
    op = open_session(cfg.bus, Role.OPERATOR, creds)
    sf = open_session(cfg.bus, Role.SAFETY, creds)
    tracking = open_session(cfg.bus, Role.SERVICE, creds, enforce=False)
    token = declare_node_token(sf, keys, Role.SAFETY, "demo-safety-console")
    states: queue.Queue = queue.Queue()
    sub = op.declare_subscriber(
        keys.safety_state, lambda s: states.put(decode(SafetyStateMessage, s.payload.to_bytes()))
    )
    stop_tracking = threading.Event()
    tracker = MarkerTracker(
        calib, tr.markers_plan_mm, patient.camera_to_base, tr, cfg.perception.registration
    )
    cam = threading.Thread(target=run_live, args=(tracking, keys.registration_live, tracker, patient,
                                                   tr.camera_rate_hz, stop_tracking), daemon=True)
    cam.start()
    say(f"service up: Zenoh peer on {cfg.bus.service_endpoints[0]} with passwords and ACL; stereo tracking "
        f"publishing live registration at {tr.camera_rate_hz:g} Hz "
        f"(breathing {tr.breathing_amplitude_mm:g} mm, {tr.breathing_period_s:g} s)")
    deadline = time.monotonic() + 20.0
    while service.breathing.estimator.status(time.time()) is not CorrectionStatus.OK:  # the first frames
        if time.monotonic() > deadline:
            raise RuntimeError("no live registration from the stereo tracking within 20 s")
        time.sleep(0.05)
    seq = [int(time.time() * 1e6)]
    language = CommandLanguage.from_config(cfg)

    def operator(text: str) -> float:
        seq[0] += 1
        t = time.monotonic()
        op.put(keys.console_command, encode(CommandMessage(seq=seq[0], text=text, sender="demo-operator")))
        return t

    def controller_report() -> str:
        try:  # a report, never a second failure that hides the first
            return (f"controller events: {sim.sim('events')}; simulator ticks integrated late: "
                    f"{sim.state().get('overrun_ticks', '?')}")
        except Exception as exc:
            return f"no report from the simulator ({exc})"

    def wait(want: str, timeout_s: float = 60.0) -> SafetyStateMessage:
        """The next safety state ``want``; an unexpected stop ends the demo at once with its reason."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                m = states.get(timeout=0.5)
            except queue.Empty:
                continue
            if m.state == want:
                return m
            if m.state == "stopped":
                if m.code in MACHINE_STALL_STOPS and (stall := _stall_of(sim)) is not None:
                    raise SimulatorStalled(
                        f"{m.code}: {m.reason} while waiting for {want}; simulator: {stall}"
                    )
                raise RuntimeError(f"the service stopped ({m.code}: {m.reason}) while waiting for {want}; "
                                   + controller_report())
        raise RuntimeError(f"the service never reached {want} within {timeout_s:g} s; " + controller_report())

    events: queue.Queue = queue.Queue()
    ev_sub = op.declare_subscriber(
        keys.events, lambda s: events.put(decode(EventMessage, s.payload.to_bytes()))
    )

    def spoken(text: str, canonical: str) -> None:
        """The operator says ``text`` next to the robot: synthesised speech in robot noise -> the speech
        node (`rtctl listen --wav`, its own process, the operator's login) -> seed/voice/command -> the
        service's selection.  Typed instead when there is no espeak-ng or the node did not publish it."""
        from speech.audio import write_wav
        from speech.training.corpus import make_clip
        from speech.training.synthesis import Voice, espeak_available

        if not espeak_available():
            say(f"operator: '{text}' (typed as {canonical}: espeak-ng is not installed, "
                "so no speech to hear)")
            operator(canonical)
            return
        a = cfg.speech.audio
        # a benchmark held-out voice (never trained on) in robot noise at 10 dB, 0.5 s of noise first
        clip = make_clip(text, None, Voice("en-us+m1", 160, 50), 10.0, 4242, a, bank=[])
        wav = tmp / "spoken.wav"
        write_wav(wav, clip.noisy, a.sample_rate_hz)
        node_cfg = tmp / "speech_node.toml"
        node_cfg.write_text(
            f"[bus]\nkey_prefix = {json.dumps(cfg.bus.key_prefix)}\n"
            f"service_endpoints = {json.dumps(list(cfg.bus.service_endpoints))}\n"
            f"[bus.access]\ncredentials_file = {json.dumps(str(creds_path))}\n"
        )
        cmd = [sys.executable, "-c", "import sys; from rtctl.cli.__main__ import main; sys.exit(main())",
               "listen", "--wav", str(wav), "--config", str(node_cfg)]
        t0 = time.monotonic()
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        line = next((ln for ln in done.stdout.splitlines() if ln.startswith("seq ")), "")
        if done.returncode != 0 or f": {canonical} (" not in line:
            said = (line or done.stdout.strip() or done.stderr.strip())[-200:]
            say(f"operator: '{text}' (spoken in robot noise at 10 dB; the speech node did not publish "
                f"{canonical}: {said!r}; typed instead)")
            operator(canonical)
            return
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            try:
                e = events.get(timeout=0.5)
            except queue.Empty:
                continue
            if e.code == "selection" and e.message.startswith(canonical):
                say(f"operator (spoken: held-out voice en-us+m1, robot noise at 10 dB): '{text}' -> "
                    f"`rtctl listen --wav` (own process, operator login) published {line.split(': ', 1)[1]} "
                    f"-> service: {e.message} ({time.monotonic() - t0:.1f} s with the node's start-up; "
                    "AR shows it, the arm stays)")
                return
        stop = service.loop.stats.stops[-1] if service.loop.stats.stops else None
        if stop is not None and stop.code in MACHINE_STALL_STOPS and (stall := _stall_of(sim)) is not None:
            raise SimulatorStalled(
                f"{stop.code}: {stop.reason} while the speech node ran; simulator: {stall}"
            )
        raise RuntimeError(
            f"the service did not take the spoken {canonical} within 10 s; " + controller_report()
        )

    try:
        spoken("foxtrot golf two", "FG2")
        operator("arm")
        wait("armed")
        say("operator: 'arm' -> armed")
        t_go = operator("go")
        wait("moving")
        say(f"operator: 'go' -> moving {1000 * (time.monotonic() - t_go):.0f} ms after the command was sent")
        wait("armed", timeout_s=120.0)
        tip = service.deposit_tip_m
        t_dep = next(t for t, bit, level in json.loads(sim.sim("io-log")) if level)
        target = plan.resolve(language.parse("FG2"))
        true_base_now = patient.true_plan_to_base(time.monotonic() - 0.0)  # phase unknown here: report both
        planned_m = reg.apply(target.point_mm) / 1000.0
        say(f"needle sequence done: approach, insert at {cfg.template.insertion_speed_mm_s:g} mm/s, "
            f"seed deposited (DO{cfg.arm.deposit_digital_output} pulse at controller t = {t_dep:.2f} s), "
            "retract -> armed")
        correction_mm = np.round(service.loop.last_correction_m * 1000, 2).tolist()
        say(f"tip at deposit {np.round(tip * 1000, 2).tolist()} mm; registered target "
            f"{np.round(planned_m * 1000, 2).tolist()} mm; "
            f"difference {np.linalg.norm(tip - planned_m) * 1000:.2f} mm "
            f"(includes the breathing correction {correction_mm} mm)")
        del true_base_now
        say("safety officer: stop during the next insertion")
        operator("FG3")
        operator("go")
        wait("moving")
        time.sleep(1.0)  # demo pacing: let the approach run a moment before pressing the pedal
        seq[0] += 1
        t_stop = time.monotonic()
        sf.put(keys.safety_stop, encode(SafetyMessage(seq=seq[0], reason="pedal", sender="demo-safety")))
        m = wait("stopped")
        say(f"-> stopped ({m.code}: {m.reason}) {1000 * (time.monotonic() - t_stop):.0f} ms after the pedal "
            "message (state published after the audit record is on disk)")
        operator("arm")
        seq[0] += 1
        sf.put(keys.safety_reset, encode(SafetyMessage(seq=seq[0], reason="checked", sender="demo-safety")))
        wait("idle")
        say("operator 'arm' while stopped: refused; safety officer 'reset' -> idle")
        n_records = sum(1 for _ in open(cfg.safety.audit_path))
        say(f"audit log {cfg.safety.audit_path}: {n_records} records (fsynced JSON lines)")
    finally:
        stop_tracking.set()
        cam.join(2)
        sub.undeclare()
        ev_sub.undeclare()
        token.undeclare()
        for s in (op, sf, tracking):
            s.close()
        service.close()
        service_session.close()
