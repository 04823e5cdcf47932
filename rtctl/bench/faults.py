"""`rtctl bench faults`: a fault campaign on the running system, one fault per trial, while a needle moves.

Each trial is a fresh deployment (:class:`rtctl.service_process.DeskService`: `rtctl sim` + `rtctl run`
as child processes) with live registration from the simulated breathing patient (tracked in this
process, published as the tracking node does), the safety officer's console as a child process
(`rtctl console --role safety`, it holds the console's liveliness token) and this program's own
sessions for the operator's commands.  A target is selected, armed and the needle sequence started;
once the arm moves, the fault is injected.  Then, from outside the service:

- detected by: the stop code and sentence on seed/safety/state (what the consoles show);
- fault -> stop at the arm: the first servoStop the simulator applied after the fault (``sim
  stop-times``), when the controller is still there to receive one;
- fault -> arm at rest: the simulator's TCP speed below ``REST_SPEED_M_S`` (polled on its dashboard);
- distance moved after the fault, against what the configured stop deceleration allows from the
  speed at the fault (``v * detection time + v^2 / 2a``);
- audit complete: the log verifies (hash chain, seq) and holds a stop record after the fault.

Faults that must not stop the arm by design (the operator's console or the speech node lost, a NaN
payload refused) are reported with what happened instead: the motion went on.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

REPO = Path(__file__).resolve().parents[2]  # the repository (rtctl/bench/NAME.py)
REST_SPEED_M_S = 1e-4  # the simulator's TCP is at rest below this
POLL_S = 0.004  # arm observer period (dashboard round trips)
CHILD_START_S = 90.0  # a console or speech node child process logging in
STOP_WAIT_S = 8.0  # longest wait for a stop after a fault (a 2 s liveliness lease, a freeze ...)
PHYSICS_STEP_S = 0.002  # the simulator's physics period (500 Hz): the integration's last step
# longest wait for a restarted service to answer the consoles (their reconnection back-off)
RESTART_ANSWER_S = 30.0


@dataclass(frozen=True)
class Fault:
    """One fault kind: how to inject it and whether the arm must stop."""

    name: str
    description: str
    inject: Callable[["Trial"], None]
    must_stop: bool = True
    needs: tuple[str, ...] = ()  # child nodes the trial starts: "operator_console", "speech"


class ArmObserver:
    """Polls the simulator's ``sim state``: (t monotonic s, tcp xyz m, speed m/s) samples."""

    def __init__(self, sim):
        self.sim = sim
        self.samples: list[tuple[float, np.ndarray, float]] = []
        self.lost_at: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="arm-observer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(POLL_S):
            try:
                st = self.sim.state()
            except Exception:  # noqa: BLE001 - the controller is gone (a fault of this campaign)
                self.lost_at = self.lost_at or time.monotonic()
                continue
            self.samples.append(
                (time.monotonic(), np.asarray(st["tcp_pose"][:3], float), st["tcp_speed_m_s"])
            )

    def at(self, t: float) -> tuple[float, np.ndarray, float] | None:
        """The last sample at or before ``t``."""
        before = [s for s in self.samples if s[0] <= t]
        return before[-1] if before else None

    def rest_after(self, t: float, hold_s: float = 0.1) -> tuple[float, np.ndarray] | None:
        """The first sample after ``t`` from which the TCP stays at rest for ``hold_s``."""
        after = [s for s in self.samples if s[0] >= t]
        for i, (ti, pos, v) in enumerate(after):
            if v < REST_SPEED_M_S:
                stays = [s for s in after[i:] if s[0] <= ti + hold_s]
                if all(s[2] < REST_SPEED_M_S for s in stays) and after[-1][0] >= ti + hold_s:
                    return ti, pos
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


class Trial:
    """One deployment and its observers, driven through one fault."""

    def __init__(self, fault: Fault, override_file, registration: dict):
        from rtctl.service_process import DeskService

        self.fault = fault
        self.desk = DeskService(
            override_file,
            overrides={"safety": {"staleness": {"check_registration": True}}},
            registration=registration,
        )
        self.children: dict[str, subprocess.Popen] = {}
        self.sessions: list = []
        self.stop_tracking = threading.Event()
        self.notes: list[str] = []
        self.t_fault: float | None = None
        self.observer = None
        self.arm_observer: ArmObserver | None = None
        self._tracking_thread: threading.Thread | None = None

    # ------------------------------------------------------------------ setup
    def start(self) -> None:
        from rtctl.bus_observer import ServiceObserver
        from rtctl.protocol.bus import Keys, Role, open_session

        self.desk.start()
        cfg = self.desk.config
        self.keys = Keys(cfg.bus.key_prefix)
        self.operator = open_session(cfg.bus, Role.OPERATOR, self.desk.credentials)
        self.safety = open_session(cfg.bus, Role.SAFETY, self.desk.credentials)
        self.tracking = open_session(cfg.bus, Role.SERVICE, self.desk.credentials, enforce=False)
        self.sessions += [self.operator, self.safety, self.tracking]
        self.observer = ServiceObserver(self.operator, self.keys)
        self.arm_observer = ArmObserver(self.desk.sim)
        self._start_tracking()
        self.children["safety_console"] = self._child("console", "--role", "safety")
        if "operator_console" in self.fault.needs:
            self.children["operator_console"] = self._child("console", "--role", "operator")
        if "speech" in self.fault.needs:
            wav = REPO / "tests" / "speech" / "fixtures" / "noise_only.wav"
            self.children["speech"] = self._child("listen", "--wav", str(wav), "--realtime")
        self.seq = time.time_ns() // 1000
        self.console = self.operator.declare_publisher(self.keys.console_command)
        # a console starts in seconds, or tens of them on a loaded machine: wait for the service's word
        seen = self.observer.wait_event(
            lambda e: e["code"] == "node_appeared" and e["message"].startswith("safety "), CHILD_START_S
        )
        if seen is None:
            proc = self.children["safety_console"]
            raise RuntimeError(
                f"the safety console was not seen by the service within {CHILD_START_S:.0f} s "
                f"(console {'running' if proc.poll() is None else f'exited {proc.returncode}'})"
            )

    def _child(self, *args: str) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "rtctl.cli", *args, "--config", str(self.desk.override_path)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )

    def _start_tracking(self) -> None:
        """The tracking node's code (`rtctl track`'s) in a thread: the simulated breathing patient."""
        from rtctl.service_process import start_simulated_tracking

        self._tracking_thread = start_simulated_tracking(
            self.tracking, self.desk.config, self.stop_tracking, "fault-tracking"
        )

    def silence_tracking(self) -> None:
        """The tracking node stops publishing (a cut link, a dead camera)."""
        self.stop_tracking.set()
        self._tracking_thread.join(3.0)

    def replace_tracking(self, payload: Callable[[], bytes]) -> None:
        """The tracking node publishes ``payload()`` at its camera rate instead of what it tracks."""
        self.silence_tracking()
        self.stop_tracking = threading.Event()
        pub = self.tracking.declare_publisher(self.keys.registration_live)
        period = 1.0 / self.desk.config.perception.tracking.camera_rate_hz

        def run() -> None:
            while not self.stop_tracking.wait(period):
                pub.put(payload())

        self._tracking_thread = threading.Thread(target=run, name="fault-tracking-replaced", daemon=True)
        self._tracking_thread.start()

    def command(self, text: str) -> None:
        self.seq += 1
        self.console.put(json.dumps({"seq": self.seq, "text": text, "sender": "faults"}).encode())

    def start_motion(self, timeout_s: float = 30.0) -> bool:
        """Select, arm (once the safety console's token is seen) and go; True once moving."""
        self.command("FG2")
        deadline = time.monotonic() + timeout_s
        while True:
            self.command("arm")
            if self.observer.wait_state({"armed"}, 1.0):
                break
            if time.monotonic() > deadline:
                self.notes.append("could not arm: " + json.dumps(self.observer.transitions[-2:]))
                return False
        self.observer.drain()
        t_go = time.monotonic()
        self.command("go")
        if self.observer.wait_state({"moving"}, 10.0) is None:
            refusals = [
                e for e in self.observer.events if e["t"] >= t_go and e["kind"] in ("refusal", "stop")
            ]
            self.notes.append(f"go did not start a motion: {refusals[:2]}")
            return False
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # until the arm is under way
            last = self.arm_observer.samples[-1] if self.arm_observer.samples else None
            if last is not None and last[2] > 0.005:
                return True
            time.sleep(POLL_S)  # polling the observer's samples
        self.notes.append("the arm never reached 5 mm/s")
        return False

    def close(self) -> None:
        self.stop_tracking.set()
        if self._tracking_thread is not None:
            self._tracking_thread.join(3.0)
        for proc in self.children.values():
            if proc.poll() is None:
                try:
                    os.kill(proc.pid, signal.SIGCONT)
                except OSError:
                    pass
                proc.kill()
                proc.wait(timeout=10)
        if self.arm_observer is not None:
            self.arm_observer.close()
        if self.observer is not None:
            self.observer.close()
        from rtctl.service_process import close_sessions

        close_sessions(self.sessions)
        self.exit_code = self.desk.close()


# ---------------------------------------------------------------------- the faults
def _sim(line: str):
    return lambda trial: trial.desk.sim.sim(line)


def _freeze(trial: Trial) -> None:
    """The controller's stream freezes for twice the configured state-age limit (plus 0.2 s)."""
    seconds = 2 * trial.desk.config.loop.max_state_age_s + 0.2
    trial.desk.sim.sim(f"freeze {seconds:.3f}")
    trial.notes.append(f"sim freeze {seconds:.3f}")


def _delay(trial: Trial) -> None:
    """Every RTDE package delayed by twice the configured state-age limit, +- 10 %."""
    ms = 2000.0 * trial.desk.config.loop.max_state_age_s
    trial.desk.sim.sim(f"latency {ms:.0f} {ms / 10:.0f}")
    trial.notes.append(f"sim latency {ms:.0f} {ms / 10:.0f}")


def _kill_simulator(trial: Trial) -> None:
    os.kill(trial.desk.sim.proc.pid, signal.SIGKILL)


def _kill_service(trial: Trial) -> None:
    """kill -9 of the service; the RTDE watchdog must halt the arm.  Then a restart must come up stopped."""
    os.kill(trial.desk.proc.pid, signal.SIGKILL)
    trial.desk.proc.wait(timeout=10)
    trial.notes.append("service killed with SIGKILL")


def _pause_child(name: str):
    def inject(trial: Trial) -> None:
        os.kill(trial.children[name].pid, signal.SIGSTOP)  # silent link: no goodbye, the lease runs out

    return inject


def _kill_child(name: str):
    def inject(trial: Trial) -> None:
        os.kill(trial.children[name].pid, signal.SIGKILL)

    return inject


def _tracking_silent(trial: Trial) -> None:
    trial.silence_tracking()


def _registration_jump(trial: Trial) -> None:
    from rtctl.protocol.messages import RegistrationLiveMessage, encode

    reg = trial.desk.registration
    jumped = list(np.asarray(reg["translation_mm"]) + np.array([30.0, 0.0, 0.0]))
    trial.replace_tracking(
        lambda: encode(
            RegistrationLiveMessage(
                time_s=time.time(),
                rotation=reg["rotation"],
                translation_mm=jumped,
                fre_mm=0.2,
                markers_used=6,
            )
        )
    )


def _registration_nan(trial: Trial) -> None:
    reg = trial.desk.registration
    doc = {
        "time_s": 0.0,
        "rotation": reg["rotation"],
        "translation_mm": reg["translation_mm"],
        "fre_mm": 0.2,
        "markers_used": 6,
    }

    def payload() -> bytes:
        return (
            json.dumps(dict(doc, time_s=time.time()))
            .replace(json.dumps(reg["translation_mm"][0]), "NaN", 1)
            .encode()
        )

    trial.replace_tracking(payload)


def _nan_everywhere(trial: Trial) -> None:
    """NaN / Infinity in every numeric field of every payload a node may send, while moving."""
    sent = 0
    docs = {
        trial.keys.console_command: {"seq": 1, "text": "show path", "sender": "faults-nan"},
        trial.keys.voice_command: {
            "seq": 1,
            "text": "show path",
            "command": "show path",
            "confidence": 0.9,
            "audio_end_time_s": time.time(),
            "sender": "faults-nan",
        },
        trial.keys.safety_reset: {"seq": 1, "reason": "x", "sender": "faults-nan"},
        trial.keys.safety_stop: {"seq": 1, "reason": "x", "sender": "faults-nan"},
        trial.keys.registration_live: {
            "time_s": time.time(),
            "rotation": np.eye(3).tolist(),
            "translation_mm": [0.0, 0.0, 0.0],
            "fre_mm": 0.2,
            "markers_used": 6,
        },
    }
    for key, doc in docs.items():
        session = {
            trial.keys.safety_reset: trial.safety,
            trial.keys.safety_stop: trial.safety,
            trial.keys.registration_live: trial.tracking,
        }.get(key, trial.operator)
        for field, value in doc.items():
            if not isinstance(value, (int, float, list)) or isinstance(value, bool):
                continue
            for literal in ("NaN", "Infinity", "-Infinity"):
                text = json.dumps(dict(doc, **{field: "__X__"})).replace('"__X__"', literal)
                session.put(key, text.encode())
                sent += 1
    trial.notes.append(f"{sent} payloads with NaN / Infinity sent on {len(docs)} keys")


def _cpu_hog(trial: Trial) -> None:
    """A SCHED_FIFO busy loop above the loop's priority on the loop's CPU for 0.3 s."""
    cfg = trial.desk.config
    cpu = cfg.loop.cpu_affinity if cfg.loop.cpu_affinity is not None else 1
    prio = min(99, cfg.loop.realtime_priority + 5)
    code = (
        "import os, time\n"
        f"os.sched_setaffinity(0, {{{cpu}}})\n"
        f"os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param({prio}))\n"
        "end = time.monotonic() + 0.3\n"
        "while time.monotonic() < end: pass\n"
    )
    trial.children["cpu_hog"] = subprocess.Popen([sys.executable, "-c", code])
    trial.notes.append(f"SCHED_FIFO {prio} busy loop on CPU {cpu} for 0.3 s")


def _memory_pressure(trial: Trial) -> None:
    """Another process takes and touches memory (a quarter of what is available, at most 4 GiB) for 2 s."""
    avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    size = int(min(4 * 2**30, avail // 4))
    code = f"import time\nb = bytearray({size})\nfor i in range(0, len(b), 4096): b[i] = 1\ntime.sleep(2.0)\n"
    trial.children["memory_hog"] = subprocess.Popen([sys.executable, "-c", code])
    trial.notes.append(f"{size / 2**30:.1f} GiB taken and touched by another process")


def _audit_disk_full(trial: Trial) -> None:
    """The audit log's file system fills: the service's next record cannot be written."""
    audit = trial.desk.audit_path
    filler = audit.parent / "filler"
    try:
        with open(filler, "wb") as fh:
            while True:
                fh.write(b"\0" * 65536)
    except OSError as exc:
        trial.notes.append(f"audit file system full ({exc.strerror})")
    for _ in range(40):  # records the service must now fail to write (the log's last page has room
        trial.command("show path")  # for a few: tmpfs allocates whole pages)


FAULTS: dict[str, Fault] = {
    f.name: f
    for f in [
        Fault("simulator_killed", "the controller process killed (SIGKILL) mid-motion", _kill_simulator),
        Fault(
            "rtde_dropped", "RTDE and script connections closed by the controller (sim drop)", _sim("drop")
        ),
        Fault("rtde_frozen", "the controller's output stream frozen for twice the state-age limit", _freeze),
        Fault("rtde_delayed", "every RTDE package delayed by twice the state-age limit", _delay),
        Fault(
            "protective_stop",
            "protective stop on the controller (sim protective-stop)",
            _sim("protective-stop"),
        ),
        Fault("emergency_stop", "emergency stop on the controller (sim estop)", _sim("estop")),
        Fault("service_killed", "the service killed with SIGKILL; then restarted", _kill_service),
        Fault(
            "safety_console_cut",
            "the safety console's link goes silent (process paused)",
            _pause_child("safety_console"),
        ),
        Fault(
            "operator_console_cut",
            "the operator console's link goes silent (process paused)",
            _pause_child("operator_console"),
            must_stop=False,
            needs=("operator_console",),
        ),
        Fault(
            "speech_node_crash",
            "the speech node killed (SIGKILL)",
            _kill_child("speech"),
            must_stop=False,
            needs=("speech",),
        ),
        Fault("tracking_cut", "live registration stops arriving (tracking silent)", _tracking_silent),
        Fault("registration_jump", "live registration jumps 30 mm and stays there", _registration_jump),
        Fault("registration_nan", "live registration payloads carry NaN", _registration_nan),
        Fault(
            "nan_payloads",
            "NaN / Infinity in every numeric field of every payload",
            _nan_everywhere,
            must_stop=False,
        ),
        Fault("audit_disk_full", "the audit log's file system is full", _audit_disk_full),
        Fault(
            "cpu_starvation", "a SCHED_FIFO busy loop above the loop's priority on its CPU, 0.3 s", _cpu_hog
        ),
        Fault(
            "memory_pressure",
            "another process takes and touches a quarter of free memory for 2 s",
            _memory_pressure,
            must_stop=False,
        ),
    ]
}


def run_trial(fault: Fault, override_file, registration: dict, audit_tmpfs: bool) -> dict[str, Any]:
    """Inject ``fault`` while a needle moves; the row of the campaign's table."""
    from safety.audit import read_records, verify_file

    row: dict[str, Any] = {
        "fault": fault.name,
        "description": fault.description,
        "must_stop": fault.must_stop,
    }
    trial = Trial(fault, override_file, registration)
    mounted = None
    injected = False
    try:
        if fault.name == "audit_disk_full" and audit_tmpfs:
            mounted = _mount_small_tmpfs(trial.desk.workdir / "audit")
            trial.desk.audit_path = mounted / "audit.jsonl"
        trial.start()
        if not trial.start_motion():
            row["error"] = "before the fault: " + ("; ".join(trial.notes) or "the motion did not start")
            row["setup_failed"] = True
            return row
        before = trial.arm_observer.at(time.monotonic())
        t_fault = time.monotonic()
        speed_at_fault = before[2] if before else math.nan
        injected = True
        fault.inject(trial)
        # a fault that must not stop is watched for as long as the liveliness lease plus a margin
        wait_s = STOP_WAIT_S if fault.must_stop else trial.desk.config.bus.lease_s + 1.0
        stopped = trial.observer.wait_state({"stopped"}, wait_s)
        stop = trial.observer.transition_after(t_fault, "stopped")
        rest = None
        deadline = time.monotonic() + (3.0 if stopped else 0.5)
        while rest is None and time.monotonic() < deadline and trial.arm_observer.lost_at is None:
            time.sleep(0.05)  # the arm observer's samples come in; rest needs a held 0.1 s
            rest = trial.arm_observer.rest_after(t_fault)
        pos_fault = before[1] if before else None
        row.update(
            speed_at_fault_m_s=speed_at_fault,
            detected_by=f"{stop['code']}" if stop else None,
            message=stop["reason"] if stop else None,
            fault_to_stopped_state_ms=(stop["t"] - t_fault) * 1000.0 if stop else None,
            stopped=stopped is not None,
        )
        try:
            times = json.loads(trial.desk.sim.sim("stop-times"))
            after = [t for t in times if t >= t_fault]
            row["fault_to_stop_at_arm_ms"] = (after[0] - t_fault) * 1000.0 if after else None
        except Exception:  # noqa: BLE001 - the controller is gone
            row["fault_to_stop_at_arm_ms"] = None
        if rest is not None and pos_fault is not None:
            row["fault_to_rest_ms"] = (rest[0] - t_fault) * 1000.0
            row["moved_after_fault_mm"] = float(np.linalg.norm(rest[1] - pos_fault)) * 1000.0
            row.update(_braking(trial, t_fault, rest, row["fault_to_stop_at_arm_ms"]))
        else:
            row["fault_to_rest_ms"] = None
            row["moved_after_fault_mm"] = None
            last = trial.arm_observer.samples[-1] if trial.arm_observer.samples else None
            row["arm_note"] = (
                "controller gone: no arm to observe"
                if trial.arm_observer.lost_at
                else f"still moving at {last[2]:.4f} m/s"
                if last
                else "no arm samples"
            )
        row["service_alive"] = trial.desk.alive
        if fault.name == "service_killed":
            row.update(_watchdog_stop(trial, rest))
            row.update(_restart_after_kill(trial))
        row["notes"] = trial.notes
    except Exception as exc:  # noqa: BLE001 - a campaign reports the trial that failed, and goes on
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["setup_failed"] = not injected
    finally:
        trial.close()
        row["service_exit_code"] = getattr(trial, "exit_code", None)
        report = verify_file(trial.desk.audit_path)
        records = []
        try:
            records = list(read_records(trial.desk.audit_path))
        except (OSError, ValueError):
            pass
        stops = [r for r in records if r.get("kind") == "stop"]
        row.update(_halt_after_detection(records, row.get("detected_by")))
        row["audit_verified"] = report.ok
        row["audit_stop_records"] = len(stops)
        # with the audit disk full the stop's own record cannot be written: the chain must verify
        # (nothing torn, nothing forged) and the stop must have reached the consoles instead
        lost_by_design = fault.name == "audit_disk_full"
        row["audit_complete"] = report.ok and (bool(stops) or not fault.must_stop or lost_by_design)
        if mounted is not None:
            subprocess.run(["umount", "-l", str(mounted)], check=False)
    return row


def _halt_after_detection(records: list[dict], code: str | None) -> dict[str, Any]:
    """The service's own record of its halt for the detected stop: detection (or latching) -> servoStop
    sent, on the loop's clock (the one-cycle budget), and whether one was sent at all."""
    halt = next(
        (r for r in records if r.get("code") == "halt_sent" and (r.get("details") or {}).get("code") == code),
        None,
    )
    if code is None or halt is None:
        return {"detection_to_halt_ms": None, "servo_stop_sent": None}
    d = halt["details"]
    return {"detection_to_halt_ms": d.get("asked_to_sent_ms"), "servo_stop_sent": d.get("servo_stop_sent")}


def _braking(trial: Trial, t_fault: float, rest, stop_at_arm_ms) -> dict[str, Any]:
    """Stopping distance of the first braking after the fault, against the deceleration it was given.

    The simulator logs each braking to rest (``sim braking``: where and how fast it began, at which
    deceleration, where it ended), so the distance is the controller's own, not a polled estimate; the
    allowance is v^2 / 2a at that deceleration plus one physics step at v.  When the controller halted
    without braking (a protective or emergency stop: at once) nothing is logged and the polled
    samples give the distance from the first sample slower than 90 % of the speed at the fault.
    """
    samples = [s for s in trial.arm_observer.samples if t_fault <= s[0] <= rest[0]]
    if stop_at_arm_ms is not None:
        t_halt = t_fault + stop_at_arm_ms / 1000.0
    elif samples:
        v0 = samples[0][2]
        t_halt = next((s[0] for s in samples if s[2] < 0.9 * v0), samples[0][0])
    else:
        return {}
    out: dict[str, Any] = {"fault_to_halt_ms": (t_halt - t_fault) * 1000.0}
    try:
        log = json.loads(trial.desk.sim.sim("braking"))
    except Exception:  # noqa: BLE001 - the controller is gone: only the polled samples remain
        log = []
    braking = next((b for b in log if b["t_monotonic_s"] >= t_fault and b["rest_m"] is not None), None)
    if braking is not None:
        v, a = braking["speed_m_s"], braking["decel_m_s2"]
        dist_m = float(np.linalg.norm(np.subtract(braking["rest_m"], braking["start_m"])))
        out.update(
            speed_at_halt_m_s=v,
            braking_decel_m_s2=a,
            braking_mm=dist_m * 1000.0,
            braking_allowed_mm=(v * v / (2.0 * a) + v * PHYSICS_STEP_S) * 1000.0,
            braking_source="controller log",
        )
        return out
    at_halt = trial.arm_observer.at(t_halt) or (samples[0] if samples else None)
    if at_halt is None:
        return out
    decel = trial.desk.config.stop.deceleration_m_s2
    out.update(
        speed_at_halt_m_s=at_halt[2],
        braking_mm=float(np.linalg.norm(rest[1] - at_halt[1])) * 1000.0,
        # polled: v^2 / 2a plus the travel from the last sample before the halt to the halt
        braking_allowed_mm=(at_halt[2] ** 2 / (2 * decel) + at_halt[2] * max(0.0, t_halt - at_halt[0]))
        * 1000.0,
        braking_source="polled",
    )
    return out


def _watchdog_stop(trial: Trial, rest) -> dict[str, Any]:
    """With the service dead no stopped state can reach the bus: the stop is the controller's RTDE
    watchdog halting the program, seen in the simulator's events, and the arm coming to rest."""
    try:
        events = [text for _, text in json.loads(trial.desk.sim.sim("events"))]
    except Exception:  # noqa: BLE001 - the controller is gone too: no stop to show
        return {}
    watchdog = [text for text in events if text.startswith("program stopped: RTDE watchdog")]
    if not watchdog or rest is None:
        return {}
    return {"stopped": True, "detected_by": "rtde_watchdog", "message": watchdog[-1]}


def _restart_after_kill(trial: Trial) -> dict[str, Any]:
    """Start `rtctl run` again on the same config and audit log: it must come up stopped and say why."""
    from rtctl.service_process import ServiceStartError

    out: dict[str, Any] = {}
    try:
        trial.desk.restart_service()
    except ServiceStartError as exc:
        out["restart"] = f"did not come up: {exc}"
        return out
    trial.observer.drain()
    from rtctl.protocol.messages import SafetyStateMessage, decode

    state = None
    # the consoles' sessions reconnect to the new service with Zenoh's back-off: ask until it answers
    deadline = time.monotonic() + RESTART_ANSWER_S
    while state is None and time.monotonic() < deadline:
        for reply in trial.operator.get(trial.keys.safety_state, timeout=2.0):
            try:
                state = decode(SafetyStateMessage, reply.ok.payload.to_bytes())
            except Exception:  # noqa: BLE001 - an error reply
                continue
    if state is None:
        out["restart"] = f"came up but did not answer on seed/safety/state within {RESTART_ANSWER_S:.0f} s"
    out["restart_state"] = state.state if state else None
    out["restart_message"] = state.reason if state else None
    return out


def _mount_small_tmpfs(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(path)], check=True)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--only",
        action="append",
        metavar="FAULT",
        choices=sorted(FAULTS),
        help="run only this fault (repeatable); default: all",
    )
    parser.add_argument("--config", metavar="FILE", help="override file merged on the desk settings")


def report(rows: list[dict], json_path: str | None) -> int:
    from rtctl.bench.report import print_table, write_json

    def ms(v):
        return "-" if v is None else f"{v:.1f}"

    table = []
    for r in rows:
        if r.get("error"):
            table.append([r["fault"], "trial failed", "-", "-", "-", "-", "-", "-", r["error"][:80]])
            continue
        moved = r.get("moved_after_fault_mm")
        braking = r.get("braking_mm")
        if braking is None:
            within = "-"
        elif braking <= r["braking_allowed_mm"]:
            within = f"braking {braking:.2f} ok"
        else:
            within = f"braking {braking:.2f} > {r['braking_allowed_mm']:.2f}: NO"
        if r.get("servo_stop_sent") is False:
            halt = "not sent (link down / script stopped)"
        else:
            v = r.get("detection_to_halt_ms")
            halt = "-" if v is None else f"{v:.3f}"
        table.append(
            [
                r["fault"],
                r["detected_by"] or ("no stop (by design)" if not r["must_stop"] else "NO STOP"),
                halt,
                ms(r.get("fault_to_stop_at_arm_ms")),
                ms(r.get("fault_to_rest_ms"))
                if r.get("fault_to_rest_ms") is not None
                else r.get("arm_note", "-"),
                "-" if moved is None else f"{moved:.2f} ({within})",
                "yes" if r["audit_complete"] else "NO",
                "yes" if r.get("service_alive") else "NO",
                (r.get("message") or "")[:90],
            ]
        )
    print_table(
        "rtctl bench faults: one fault per trial while a needle moves (desk deployment, live registration)",
        [
            "fault",
            "detected by",
            "detection->servoStop ms",
            "fault->stop at arm ms",
            "fault->rest ms",
            "moved after mm (braking within decel)",
            "audit complete",
            "service up",
            "message the user saw",
        ],
        table,
    )
    for r in rows:
        if r["fault"] == "service_killed" and "restart_state" in r:
            print(f"service_killed: restarted service state {r['restart_state']!r}: {r['restart_message']}")
    write_json(json_path, {"trials": rows})
    bad = [
        r
        for r in rows
        if r.get("error")
        or (r["must_stop"] and not r.get("stopped"))
        or not r.get("audit_complete")
        or r.get("braking_mm", 0.0) > r.get("braking_allowed_mm", math.inf)
    ]
    return 1 if bad else 0


def run(args: argparse.Namespace) -> int:
    from rtctl.config import ConfigError

    names = args.only or list(FAULTS)
    from rtctl.config import load_config
    from rtctl.service_process import simulated_patient_registration

    try:
        registration = simulated_patient_registration(load_config(args.config))
    except ConfigError as exc:
        print(f"rtctl bench faults: {exc}")
        return 2
    audit_tmpfs = os.geteuid() == 0
    rows = []
    for name in names:
        row = run_trial(FAULTS[name], args.config, registration, audit_tmpfs)
        if row.get("setup_failed"):  # a stop before the fault is not the fault's result: one more try
            first = row["error"]
            row = run_trial(FAULTS[name], args.config, registration, audit_tmpfs)
            row.setdefault("notes", []).insert(0, f"first attempt failed before the fault: {first}")
        rows.append(row)
        print(f"{name}: {row.get('detected_by') or row.get('error') or 'no stop'}", flush=True)
    return report(rows, args.json)
