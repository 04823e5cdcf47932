"""Hold a PM QoS CPU wake-up latency request while the control loop runs.

Why: the loop sleeps ~1.8 ms of every 2 ms period.  An idle CPU then enters
its idle state, and waking it costs wake-up latency on top of the timer.  On
this project's machines (Firecracker VMs, cpuidle driver ``haltpoll`` with
guest polling disabled) a halted vCPU took 80 us at the median and up to
3.9 ms to wake.  Measured with a SCHED_FIFO thread sleeping 7500 periods of
2 ms while another process kept one core busy (wake latency after the
deadline):

| request | p50 | p99 | max | wakes > 1.8 ms |
|---|---|---|---|---|
| none (halting idle) | 83 us | 557 us | 3.9 ms | 13 |
| system-wide 0 us (every idle CPU polls) | 62 us | 107 us | 4.0 ms | 8 |
| the loop's CPU only, loop pinned to it | 23 us | 54 us | 0.76 ms | 0 |

With every CPU polling, the VM used its whole CPU quota and the host paused
it for ~2.4 ms on a 100 ms grid; one polling CPU stays under it.  So when
the loop is pinned (``[loop] cpu_affinity``) the request is made for that
CPU only (sysfs ``power/pm_qos_resume_latency_us``), otherwise system-wide
(``/dev/cpu_dma_latency``, held while the file stays open).  This is the
usual real-time setting (cyclictest makes the system-wide request; LinuxCNC
and ROS 2 real-time guides ask for idle states to be limited).

The price is power: the polling CPU spins instead of halting.  The per-CPU
value is sysfs state, restored when the request closes.  A service killed
with SIGKILL cannot restore it, so the value found before the request is
also kept in a marker file (``/run/rtctl-pm-qos-cpuN``): the next request
finds the marker and restores that original value, not the leaked one.
``[loop] cpu_wake_latency_us = -1`` makes no request.
"""

from __future__ import annotations

import logging
import os
import struct

log = logging.getLogger(__name__)

PM_QOS_DEVICE = "/dev/cpu_dma_latency"
CPU_SYSFS = "/sys/devices/system/cpu"
STATE_DIR = "/run"  # tmpfs: a marker left by a killed run is gone after a reboot, like the sysfs value


def _sysfs_value(latency_us: int) -> str:
    # the sysfs file spells "no constraint" as 0 and "0 us" as "n/a" (Documentation/ABI sysfs-devices-power)
    return "n/a" if latency_us == 0 else str(latency_us)


class CpuLatencyRequest:
    """A context manager (or open/close pair) for one PM QoS latency request.

    Parameters
    ----------
    latency_us : int
        the largest acceptable CPU wake-up latency in microseconds; -1 makes no request.
    cpu : int or None
        the CPU the request is for (the loop's pinned CPU); None: every CPU.
    device : str or None
        the system-wide PM QoS device; None: :data:`PM_QOS_DEVICE` (read at construction, so
        tests can patch it).
    sysfs : str or None
        the CPU directory root; None: :data:`CPU_SYSFS`.
    state_dir : str or None
        where the marker with the CPU's original value lives; None: :data:`STATE_DIR`.
    system_wide_fallback : bool
        when the per-CPU request cannot be made, make one for every CPU instead (the loop); False:
        no request then (the simulator must not make the loop's CPU poll on its behalf).
    """

    def __init__(self, latency_us: int, cpu: int | None = None, device: str | None = None,
                 sysfs: str | None = None, state_dir: str | None = None, system_wide_fallback: bool = True):
        if latency_us < -1:
            raise ValueError(f"latency_us must be >= -1, got {latency_us}")
        self.latency_us = int(latency_us)
        self.cpu = cpu
        self.device = device or PM_QOS_DEVICE
        self.sysfs = sysfs or CPU_SYSFS
        self.state_dir = state_dir or STATE_DIR
        self.system_wide_fallback = bool(system_wide_fallback)
        self._fd: int | None = None
        self._restore: tuple[str, str, str] | None = None  # (sysfs path, value before, marker path)

    @property
    def held(self) -> bool:
        """True while the request is in force."""
        return self._fd is not None or self._restore is not None

    @property
    def scope(self) -> str:
        """Where the request applies: ``cpuN``, ``all`` or ``none``."""
        if self._restore is not None:
            return f"cpu{self.cpu}"
        return "all" if self._fd is not None else "none"

    def open(self) -> bool:
        """Make the request; False (with a warning) when neither interface is usable."""
        if self.latency_us < 0 or self.held:
            return self.held
        if self.cpu is not None and self._open_cpu(self.cpu):
            return True
        return self.system_wide_fallback and self._open_system_wide()

    def _open_cpu(self, cpu: int) -> bool:
        path = os.path.join(self.sysfs, f"cpu{cpu}", "power", "pm_qos_resume_latency_us")
        marker = os.path.join(self.state_dir, f"rtctl-pm-qos-cpu{cpu}")
        try:
            with open(path) as fh:
                before = fh.read().strip()
            try:  # a run killed while holding the request left its original value here
                with open(marker) as fh:
                    before = fh.read().strip() or before
                log.warning("a marker of another run (killed, or still running) holds CPU %d's original "
                            "wake-up latency %r: restoring that afterwards", cpu, before)
            except OSError:
                with open(marker, "w") as fh:
                    fh.write(before)
            with open(path, "w") as fh:
                fh.write(_sysfs_value(self.latency_us))
        except OSError as exc:
            log.info("no per-CPU wake-up latency request for CPU %d (%s); trying system-wide", cpu, exc)
            return False
        self._restore = (path, before, marker)
        log.info("CPU %d wake-up latency held at %d us", cpu, self.latency_us)
        return True

    def _open_system_wide(self) -> bool:
        try:
            fd = os.open(self.device, os.O_WRONLY)
        except OSError as exc:
            log.warning("no CPU wake-up latency request (%s: %s); idle CPUs may wake late", self.device, exc)
            return False
        try:
            os.write(fd, struct.pack("=i", self.latency_us))
        except OSError as exc:
            os.close(fd)
            log.warning("CPU wake-up latency request refused (%s: %s)", self.device, exc)
            return False
        self._fd = fd
        log.info("CPU wake-up latency held at %d us on every CPU", self.latency_us)
        return True

    def close(self) -> None:
        """Withdraw the request (restore the CPU's value; the kernel drops the device request on close)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
        restore, self._restore = self._restore, None
        if restore is not None:
            path, before, marker = restore
            try:
                with open(path, "w") as fh:
                    fh.write(before)
            except OSError as exc:
                log.warning("could not restore %s to %r: %s", path, before, exc)
                return  # keep the marker: the next request restores the original value
            try:
                os.remove(marker)
            except FileNotFoundError:
                pass

    def __enter__(self) -> "CpuLatencyRequest":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
