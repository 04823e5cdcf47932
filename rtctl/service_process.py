"""README's desk deployment as child processes: `rtctl sim` and `rtctl run`, for benchmarks that drive the
running service from outside (own Zenoh sessions, own observers), the way a user's programs would.

:class:`DeskService` makes fresh credentials, a registration from the example marker files, an override
file (config/examples/desk.toml with the arm at the simulator's loopback address, a free Zenoh port, the
audit log in a private folder, then the caller's override file and tables merged on it) and starts both
processes; ``close()`` ends them by PID.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

from rtctl.config_file import merge_tables, write_toml

REPO = Path(__file__).resolve().parents[1]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on at the moment (the kernel's choice)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class ServiceStartError(RuntimeError):
    """The simulator or the service did not come up; the message holds what they printed."""


class DeskService:
    """`rtctl sim` + `rtctl run` (README "Three terminals") in child processes.

    Parameters
    ----------
    override_file : path, optional
        an engineer's override TOML, merged on the desk settings (a user's ``--config FILE``).
    overrides : dict, optional
        ``{section: {key: value}}`` merged last (e.g. a wider state-age limit for a loaded machine).
    registration : dict, optional
        the accepted registration to start with (``Registration.to_dict()``); default: README's, from
        the example marker files through `rtctl register --from-files`.
    workdir : path, optional
        where credentials, registration, config and audit log go (default: a fresh temporary folder).
    """

    def __init__(
        self,
        override_file: str | Path | None = None,
        overrides: dict | None = None,
        registration: dict | None = None,
        workdir: str | Path | None = None,
    ):
        self.registration = registration
        self._tmp = None if workdir else tempfile.TemporaryDirectory(prefix="rtctl-desk-")
        self.workdir = Path(workdir or self._tmp.name)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.override_file = override_file
        self.overrides = overrides or {}
        self.audit_path = self.workdir / "audit.jsonl"
        self.override_path = self.workdir / "desk.toml"
        self.credentials_path = self.workdir / "credentials.toml"
        self.sim = None
        self.proc: subprocess.Popen | None = None
        self.output: list[str] = []  # the service's printed lines
        self._lines: queue.Queue[str | None] = queue.Queue()
        self.config = None
        self.credentials = None

    def _cli(self, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "rtctl.cli", *args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )

    def _write_override(self) -> None:
        """desk.toml + this deployment's addresses and files + the caller's overrides, as one file."""
        from rtctl.config import ConfigError

        desk = tomllib.loads((REPO / "config" / "examples" / "desk.toml").read_text())
        here = {
            "arm": {"host": self.sim.host},
            "bus": {
                "service_endpoints": [f"tcp/127.0.0.1:{free_tcp_port()}"],
                "access": {"credentials_file": str(self.credentials_path)},
            },
            "safety": {"audit_path": str(self.audit_path)},
        }
        sections = merge_tables(desk, here)
        if self.override_file is not None:
            try:
                sections = merge_tables(sections, tomllib.loads(Path(self.override_file).read_text()))
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
                raise ConfigError(f"override file {self.override_file}: {exc}") from None
        write_toml(self.override_path, merge_tables(sections, self.overrides))

    def _write_registration(self) -> None:
        if self.registration is not None:
            (self.workdir / "reg.json").write_text(json.dumps(self.registration))
            return
        reg = self._cli(
            "register",
            "--from-files",
            "config/plans/markers_plan.csv",
            "config/plans/markers_robot_demo.csv",
            "--json",
        )
        if reg.returncode != 0:
            self.close()
            raise ServiceStartError(f"rtctl register failed: {reg.stdout}{reg.stderr}")
        (self.workdir / "reg.json").write_text(reg.stdout)

    def start(self, timeout_s: float = 60.0) -> "DeskService":
        """Start the simulator and the service; raises ConfigError (bad override) or ServiceStartError."""
        from rtctl.config import load_config
        from rtctl.sim.process import SimulatorProcess
        from safety.access import generate_credentials, load_credentials

        self.sim = SimulatorProcess().start()
        generate_credentials(self.credentials_path)
        self.credentials = load_credentials(self.credentials_path)
        try:
            self._write_override()
            self.config = load_config(self.override_path)
        except Exception:
            self.close()
            raise
        self._write_registration()
        self._start_service(timeout_s)
        return self

    def _start_service(self, timeout_s: float) -> None:
        self._lines = queue.Queue()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rtctl.cli",
                "run",
                "--config",
                str(self.override_path),
                "--plan",
                "config/plans/demo_plan.toml",
                "--registration",
                str(self.workdir / "reg.json"),
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        threading.Thread(
            target=self._read_output, args=(self.proc, self._lines), name="desk-service-output", daemon=True
        ).start()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.close()
                raise ServiceStartError(f"no 'service up' from rtctl run within {timeout_s:.0f} s") from None
            if line is None:
                self.close()
                raise ServiceStartError("rtctl run exited at start:\n" + "".join(self.output))
            if "service up" in line:
                return

    def restart_service(self, timeout_s: float = 60.0) -> None:
        """Start `rtctl run` again (same config, plan, registration and audit log) after it ended."""
        if self.alive:
            raise ServiceStartError("the service is still running")
        self._start_service(timeout_s)

    def _read_output(self, proc: subprocess.Popen, lines: queue.Queue) -> None:
        """Collect one service process's printed lines; None at its end (each run has its own queue)."""
        assert proc.stdout is not None
        for line in proc.stdout:
            self.output.append(line)
            lines.put(line)
        lines.put(None)

    @property
    def alive(self) -> bool:
        """The service process is still running."""
        return self.proc is not None and self.proc.poll() is None

    def close(self) -> int | None:
        """End the service (SIGTERM, then SIGKILL after 20 s) and the simulator; the service's exit code."""
        code = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=10)
            code = self.proc.returncode
        if self.sim is not None:
            self.sim.stop()
        return code

    def __enter__(self) -> "DeskService":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
        if self._tmp is not None:
            self._tmp.cleanup()


def simulated_patient_registration(config) -> dict:
    """The registration exact teach-mode touches of the simulated patient's skin markers give.

    The simulated camera tracks the patient of [perception.tracking]; a service registered to the same
    patient sees a live displacement of the breathing alone (README's example marker files belong to
    another patient).
    """
    import numpy as np

    from perception.registration import register
    from perception.tracking import rigid

    tr = config.perception.tracking
    plan = np.asarray(tr.markers_plan_mm, dtype=float)
    to_base = rigid(tr.sim_plan_to_base_rotvec_rad, tr.sim_plan_to_base_translation_mm)
    robot = plan @ to_base[:3, :3].T + to_base[:3, 3]
    return register(plan, robot, settings=config.perception.registration).to_dict()


def start_simulated_tracking(session, config, stop, name: str = "simulated-tracking") -> threading.Thread:
    """The tracking node's code (`rtctl track --simulated`) in a thread of this process, until ``stop``.

    It renders the simulated breathing patient's markers, tracks them and publishes
    seed/registration/live on ``session`` (logged in as the tracking node) at the camera rate.
    """
    from perception.stereo import StereoCalibration
    from perception.synthetic.patient import SimulatedMarkers
    from perception.synthetic.rig import synthetic_rig
    from perception.tracking import MarkerTracker, run_live
    from rtctl.protocol.bus import Keys

    rig = synthetic_rig(config.perception.stereo)
    calib = StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))
    tr = config.perception.tracking
    camera = SimulatedMarkers(calib, tr)
    tracker = MarkerTracker(
        calib, tr.markers_plan_mm, camera.camera_to_base, tr, config.perception.registration
    )
    thread = threading.Thread(
        target=run_live,
        name=name,
        daemon=True,
        args=(
            session,
            Keys(config.bus.key_prefix).registration_live,
            tracker,
            camera,
            tr.camera_rate_hz,
            stop,
        ),
    )
    thread.start()
    return thread


def close_sessions(sessions) -> None:
    """Close the Zenoh sessions a benchmark opened; one that is already gone (a fault) is skipped."""
    for session in sessions:
        try:
            session.close()
        except Exception:  # noqa: BLE001 - closing what may already be gone
            pass
