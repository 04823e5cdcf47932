"""Hold a PM QoS CPU wake-up latency request while the control loop runs.

Why: the loop sleeps ~1.8 ms of every 2 ms period.  An idle CPU then enters
its idle state, and waking it costs wake-up latency on top of the timer.  On
this project's machines (Firecracker VMs, cpuidle driver ``haltpoll`` with
guest polling disabled) a halted vCPU took 80 us at the median and up to
3.7 ms to wake (measured: a SCHED_FIFO thread sleeping 2 ms periods, 5000
periods, wake latency p50 79 / p99 574 us, 15 wakes over 1 ms).  With a 0 us
request the idle governor polls instead of halting: p50 24 / p99 54 us, 5
wakes over 1 ms (all ~2.1 ms stalls on a 100 ms grid that no guest setting
changes).  This is the standard real-time setting (cyclictest does the same,
LinuxCNC and ROS 2 real-time guides ask for it): the kernel's PM QoS
interface, ``/dev/cpu_dma_latency``, takes a 32-bit microsecond value and
holds it for as long as the file stays open.

The price is power: idle CPUs spin instead of halting.  ``[loop]
cpu_wake_latency_us = -1`` leaves the system's default.
"""

from __future__ import annotations

import logging
import os
import struct

log = logging.getLogger(__name__)

PM_QOS_DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """A context manager (or open/close pair) for one PM QoS latency request.

    Parameters
    ----------
    latency_us : int
        the largest acceptable CPU wake-up latency in microseconds; -1 makes no request.
    device : str or None
        the PM QoS device; None: :data:`PM_QOS_DEVICE` (read at construction, so tests can patch it).
    """

    def __init__(self, latency_us: int, device: str | None = None):
        if latency_us < -1:
            raise ValueError(f"latency_us must be >= -1, got {latency_us}")
        self.latency_us = int(latency_us)
        self.device = device or PM_QOS_DEVICE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """True while the request is in force."""
        return self._fd is not None

    def open(self) -> bool:
        """Make the request; False (with a warning) when the device is absent or not writable."""
        if self.latency_us < 0 or self._fd is not None:
            return self._fd is not None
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
        log.info("CPU wake-up latency held at %d us while the loop runs", self.latency_us)
        return True

    def close(self) -> None:
        """Withdraw the request (the kernel drops it when the file closes)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> "CpuLatencyRequest":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
