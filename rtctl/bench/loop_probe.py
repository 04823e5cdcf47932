"""The control loop's side of live registration, as ``rtctl run`` does it, for tests and the benchmark.

The service (rtctl/service.py) decodes ``seed/registration/live`` on a Zenoh
thread, posts the sample to the loop thread, turns it into the displacement
from the accepted registration (``live_displacement_mm``), feeds its
:class:`perception.breathing.BreathingCompensation`, and each cycle adds that
compensation's output (the estimator's correction through the one rate ramp)
while a needle sequence runs.  :class:`LoopProbe` does the same steps with
the same classes in a thread ticking at the loop rate, without an arm, and
records when each sample was first used by a cycle: the end of the
capture -> correction latency.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from rtctl.protocol.bus import zenoh_config
from rtctl.protocol.messages import MessageError, RegistrationLiveMessage, decode


@dataclass
class ProbeRecord:
    sample_capture_s: list = field(default_factory=list)  # message time_s (capture) of each sample
    sample_arrival_s: list = field(default_factory=list)  # wall clock at the subscriber
    sample_used_s: list = field(default_factory=list)  # wall clock of the cycle that fed it to the filter
    sample_accepted: list = field(default_factory=list)
    tick_s: list = field(default_factory=list)  # cycle wall clock
    offset_mm: list = field(default_factory=list)  # (3,) correction the cycle added (after the ramp)
    status: list = field(default_factory=list)
    refused: int = 0  # undecodable messages


class LoopProbe:
    """Subscribe to live registrations and run the breathing correction at ``rate_hz``.

    Parameters
    ----------
    session : zenoh.Session
    key : the live-registration key
    reference : (rotation (3, 3), translation_mm (3,)) of the accepted registration
    breathing : BreathingSettings
    rate_hz : loop rate (the service's is 500 Hz)
    """

    def __init__(
        self,
        session,
        key: str,
        reference,
        breathing,
        rate_hz: float = 500.0,
        manual: bool = False,
        realtime_priority: int = 0,
        zenoh_priority: int = 0,
    ):
        from perception.breathing import BreathingCompensation

        self.reference = (np.asarray(reference[0], float), np.asarray(reference[1], float))
        self.period_s = 1.0 / rate_hz
        self.compensation = BreathingCompensation(breathing, self.period_s)
        self.record = ProbeRecord()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self.received = threading.Semaphore(0)
        self.refusal = threading.Event()  # set at the first undecodable message (a link warm-up)
        self._sub = session.declare_subscriber(key, self._on_sample)
        self._thread = None
        self._held: list = []  # manual mode: received, not yet due
        # as the service: the loop thread at SCHED_FIFO, the Zenoh threads below it (best effort)
        self._priority = int(realtime_priority)
        self._zenoh_priority = int(zenoh_priority)
        self._virtual_s: float | None = None
        if not manual:
            self._thread = threading.Thread(target=self._loop, name="loop-probe", daemon=True)
            self._thread.start()

    def _on_sample(self, sample) -> None:
        now = time.time()
        try:
            msg = decode(RegistrationLiveMessage, bytes(sample.payload.to_bytes()))
        except MessageError:
            self.record.refused += 1
            self.refusal.set()
            return
        self._inbox.put((msg, now))

    def _use(self, msg, arrived: float, now: float) -> None:
        """One sample into the filter, as the service's loop-thread callback does."""
        from perception.breathing import live_displacement_mm

        r = self.record
        disp = live_displacement_mm(*self.reference, msg.rotation, msg.translation_mm)
        res = self.compensation.add_sample(msg.time_s, disp)
        r.sample_capture_s.append(msg.time_s)
        r.sample_arrival_s.append(arrived)
        r.sample_used_s.append(now)
        r.sample_accepted.append(res.accepted)

    def _cycle(self, now: float) -> None:
        """One loop cycle's correction, as the service's (fresh estimator output through the ramp)."""
        r = self.record
        out_m = self.compensation.cycle(now)
        r.tick_s.append(now)
        r.offset_mm.append(np.asarray(out_m, float) * 1000.0)
        r.status.append(self.compensation.last.status.value)

    def _loop(self) -> None:
        import os

        from rtctl.rt_threads import ZENOH_THREAD_PREFIXES, NamedThreadPromoter

        if self._priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._priority))
            except (OSError, AttributeError):
                pass  # no CAP_SYS_NICE: normal priority, as an unprivileged service would run
        promoter = NamedThreadPromoter(ZENOH_THREAD_PREFIXES, self._zenoh_priority, "zenoh")
        n = 0
        nxt = time.monotonic()
        while not self._stop.is_set():
            n += 1
            if n % 500 == 1:  # Zenoh starts its rx threads when a link comes up: look again once a second
                promoter.scan()
            nxt += self.period_s
            delay = nxt - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            if delay < -10 * self.period_s:  # fell far behind (loaded machine): no burst of late cycles
                nxt = time.monotonic()
            now = time.time()
            while True:
                try:
                    msg, arrived = self._inbox.get_nowait()
                except queue.Empty:
                    break
                self._use(msg, arrived, now)
                self.received.release()
            self._cycle(now)

    # ------------------------------------------------------------------ manual (virtual-time) mode
    def take(self, timeout_s: float):
        """Manual mode: the next received message and its arrival wall time, or None after ``timeout_s``."""
        try:
            return self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def hold(self, msg, arrived: float, due_s: float) -> None:
        """Manual mode: feed ``msg`` to the filter at the first cycle at or after virtual time ``due_s``."""
        self._held.append((due_s, msg, arrived))
        self._held.sort(key=lambda h: h[0])

    def advance(self, to_s: float) -> None:
        """Manual mode: run the loop's cycles in virtual time up to ``to_s``, feeding held samples when due.

        The cycles are the loop's (period ``1 / rate_hz``); what is virtual is only the clock, so the
        filter and the ramp see the timing the real loop would see whatever the machine's load.
        """
        if self._virtual_s is None:
            self._virtual_s = to_s if not self._held else min(to_s, self._held[0][0])
        while self._virtual_s + self.period_s <= to_s + 1e-12:
            self._virtual_s += self.period_s
            now = self._virtual_s
            while self._held and self._held[0][0] <= now:
                _due, msg, arrived = self._held.pop(0)
                self._use(msg, arrived, now)
            self._cycle(now)

    def wait_samples(self, n: int, timeout_s: float) -> bool:
        """True when ``n`` samples have been used by the loop within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        for _ in range(n):
            left = deadline - time.monotonic()
            if left <= 0 or not self.received.acquire(timeout=left):
                return False
        return True

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self._sub.undeclare()

    # ------------------------------------------------------------------ figures
    def latencies_s(self) -> np.ndarray:
        """Capture -> first loop cycle using the sample, per accepted sample (s)."""
        return latencies_s(self.record)

    def residuals(self, true_displacement_mm, latency_s: float, skip_first_s: float = 1.0):
        """See :func:`residuals`."""
        return residuals(self.record, true_displacement_mm, latency_s, skip_first_s)


def latencies_s(r: ProbeRecord) -> np.ndarray:
    """Capture -> first loop cycle using the sample, per accepted sample (s)."""
    ok = np.asarray(r.sample_accepted, bool)
    return (np.asarray(r.sample_used_s) - np.asarray(r.sample_capture_s))[ok] if ok.any() else np.zeros(0)


def residuals(r: ProbeRecord, true_displacement_mm, latency_s: float, skip_first_s: float = 1.0):
    """(uncorrected (n,), corrected (n,)) error norms, mm, over cycles whose correction was fresh.

    ``true_displacement_mm(wall_s)`` is the truth where the needle is when the cycle's target is
    reached, ``latency_s`` after the cycle (the estimator predicts that far ahead).
    """
    t = np.asarray(r.tick_s)
    ok = np.asarray([s == "ok" for s in r.status]) & (t >= (t[0] + skip_first_s if len(t) else 0))
    if not ok.any():
        return np.zeros(0), np.zeros(0)
    truth = np.array([true_displacement_mm(x + latency_s) for x in t[ok]])
    off = np.asarray(r.offset_mm)[ok]
    return np.linalg.norm(truth, axis=1), np.linalg.norm(truth - off, axis=1)


# ---------------------------------------------------------------------- in its own process
def _probe_main(
    conn, bus, endpoint: str, key: str, reference, breathing, rate_hz: float, priority: int
) -> None:
    """Child process: listen on ``endpoint``, run a LoopProbe, send its record once told how many come."""
    import zenoh

    with zenoh.open(zenoh_config(bus, listen=[endpoint])) as session:
        probe = LoopProbe(
            session,
            key,
            reference,
            breathing,
            rate_hz,
            realtime_priority=priority,
            zenoh_priority=bus.realtime_priority,
        )
        conn.send("ready")
        # the tracker's session routes to this subscriber only once the link is up: until then its
        # samples wait (0.4-0.6 s measured at start); it sends undecodable warm-ups until one lands here
        if probe.refusal.wait(30.0):
            probe.record.refused = 0
            conn.send("linked")
        expected = conn.recv()  # the number of samples published, once the tracker is done
        arrived = probe.wait_samples(int(expected), 10.0)
        probe.close()
        conn.send((arrived, probe.record))


class ProbeProcess:
    """A :class:`LoopProbe` in a child process, listening on ``endpoint``: the loop's side of the path runs
    apart from the tracker, as the service does (no interpreter lock shared with the tracking node), its
    loop thread at SCHED_FIFO ``priority`` (the service's [loop] realtime_priority) when permitted.

    ``finish(published)`` waits for that many samples to be used, ends the child and returns
    ``(all arrived, ProbeRecord)``; both processes stamp with the same wall clock.
    """

    def __init__(
        self, bus, endpoint: str, key: str, reference, breathing, rate_hz: float = 500.0, priority: int = 0
    ):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # no forked copy of this process's Zenoh runtime and threads
        self._conn, child = ctx.Pipe()
        ref = (np.asarray(reference[0], float), np.asarray(reference[1], float))
        self._proc = ctx.Process(
            target=_probe_main,
            args=(child, bus, endpoint, key, ref, breathing, rate_hz, priority),
            name="loop-probe",
            daemon=True,
        )
        self._proc.start()
        deadline = time.monotonic() + 60.0
        while not self._conn.poll(0.2):
            if not self._proc.is_alive() or time.monotonic() > deadline:
                code = self._proc.exitcode
                self.close()
                raise RuntimeError(
                    f"the loop probe process ended at start (exit code {code})"
                    if code is not None
                    else "the loop probe process did not start within 60 s"
                )
        if self._conn.recv() != "ready":
            self.close()
            raise RuntimeError("the loop probe process did not report ready")

    def wait_linked(self, put, timeout_s: float = 30.0) -> None:
        """Call ``put(payload)`` (the tracker's session) with a warm-up until the probe has received one."""
        deadline = time.monotonic() + timeout_s
        while True:
            put(b"link warm-up")
            if self._conn.poll(0.02):
                msg = self._conn.recv()
                if msg == "linked":
                    return
                raise RuntimeError(f"the loop probe process sent {msg!r} instead of 'linked'")
            if time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"no link to the loop probe process within {timeout_s:.0f} s")

    def finish(self, published: int, timeout_s: float = 30.0) -> tuple[bool, ProbeRecord]:
        self._conn.send(int(published))
        if not self._conn.poll(timeout_s):
            self.close()
            raise RuntimeError(f"the loop probe process sent no record within {timeout_s:.0f} s")
        arrived, record = self._conn.recv()
        self._proc.join(10.0)
        return arrived, record

    def close(self) -> None:
        """End the child (by its PID) if it is still running."""
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)


def rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan
