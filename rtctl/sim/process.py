"""Run `rtctl sim` as a separate process and talk to its dashboard.

Used by the demo, the benchmarks and the integration tests: the simulator
gets its own interpreter (its 500 Hz physics must not share a GIL with the
control loop under test) and its own loopback address, because ur-rtde 1.6.5
only speaks to the UR ports.
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

UR_PORTS = (29999, 30003, 30004)


def _ports_free(host: str) -> bool:
    for port in UR_PORTS:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind((host, port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def free_loopback_host(rng: random.Random | None = None) -> str:
    """A 127.x.y.z address whose UR ports are free (never 127.0.0.1, which users' tools may hold)."""
    rng = rng or random.Random()
    for _ in range(200):
        host = f"127.0.{rng.randint(2, 254)}.{rng.randint(2, 254)}"
        if _ports_free(host):
            return host
    raise RuntimeError("no free loopback address with the UR ports (29999, 30003, 30004) found")


def _die_with_parent_hook():
    """Linux: a preexec_fn that makes the kernel SIGTERM the simulator when its parent dies.

    Without this a parent that crashes (e.g. ur-rtde aborting in a test) leaves the simulator
    running for ever, holding its loopback address and a share of the CPU.  (The kernel ties
    this to the thread that started the child: start simulators from a long-lived thread.)
    libc is resolved here, in the parent: between fork and exec the child only calls prctl.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes
        import signal

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    sigterm = int(signal.SIGTERM)
    return lambda: prctl(1, sigterm)  # 1 = PR_SET_PDEATHSIG


def dashboard(host: str, line: str, timeout_s: float = 5.0) -> str:
    """Send one dashboard line and return the reply line."""
    with socket.create_connection((host, 29999), timeout=timeout_s) as s:
        f = s.makefile("rwb", buffering=0)
        f.readline()  # greeting
        f.write((line + "\n").encode())
        return f.readline().decode().strip()


class SimulatorProcess:
    """`rtctl sim --host HOST` in a child process; stops itself when the parent's test ends.

    Parameters
    ----------
    host : loopback address to bind (default: a free one)
    config : optional override TOML file
    """

    def __init__(self, host: str | None = None, config: str | None = None):
        self.host = host or free_loopback_host()
        self.config = config
        self.proc: subprocess.Popen | None = None
        self._dir = tempfile.TemporaryDirectory(prefix="rtctl-sim-")
        self.log_path = Path(self._dir.name) / "sim.log"

    def start(self, timeout_s: float = 30.0) -> "SimulatorProcess":
        ready = Path(self._dir.name) / "ready.json"
        cmd = [sys.executable, "-m", "rtctl.cli", "sim", "--host", self.host, "--ready-file", str(ready)]
        if self.config:
            cmd += ["--config", self.config]
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            cmd, stdout=self._log, stderr=subprocess.STDOUT, env=dict(os.environ),
            preexec_fn=_die_with_parent_hook(),
        )
        deadline = time.monotonic() + timeout_s
        while not ready.exists():  # the child writes this file atomically once its servers listen
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"simulator exited with {self.proc.returncode}: {self.log_path.read_text()}"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"simulator not listening within {timeout_s} s")
            time.sleep(0.02)
        json.loads(ready.read_text())
        return self

    def command(self, line: str) -> str:
        """A dashboard line (e.g. ``sim state``)."""
        return dashboard(self.host, line)

    def sim(self, line: str) -> str:
        """A simulator command (``sim `` prefix added)."""
        return self.command("sim " + line)

    def state(self) -> dict:
        return json.loads(self.sim("state"))

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if getattr(self, "_log", None):
            self._log.close()

    def __enter__(self) -> "SimulatorProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        self._dir.cleanup()
