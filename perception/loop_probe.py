"""The control loop's side of live registration, as ``rtctl run`` does it, for tests and the benchmark.

The service (rtctl/service.py) decodes ``seed/registration/live`` on a Zenoh
thread, posts the sample to the loop thread, turns it into the displacement
from the accepted registration (``live_displacement_mm``), feeds the
:class:`perception.breathing.BreathingEstimator`, and each cycle adds the
estimator's correction through a rate ramp (``rtctl.service.CorrectionRamp``)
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

    def __init__(self, session, key: str, reference, breathing, rate_hz: float = 500.0, manual: bool = False):
        from perception.breathing import BreathingEstimator
        from rtctl.service import CorrectionRamp

        self.reference = (np.asarray(reference[0], float), np.asarray(reference[1], float))
        self.estimator = BreathingEstimator(breathing)
        self.ramp = CorrectionRamp(breathing.max_rate_mm_s / 1000.0)
        self.period_s = 1.0 / rate_hz
        self.record = ProbeRecord()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self.received = threading.Semaphore(0)
        self._sub = session.declare_subscriber(key, self._on_sample)
        self._thread = None
        self._held: list = []  # manual mode: received, not yet due
        self._virtual_s: float | None = None
        if not manual:
            self._thread = threading.Thread(target=self._loop, name="loop-probe", daemon=True)
            self._thread.start()

    def _on_sample(self, sample) -> None:
        from rtctl.messages import MessageError, RegistrationLiveMessage, decode

        now = time.time()
        try:
            msg = decode(RegistrationLiveMessage, bytes(sample.payload.to_bytes()))
        except MessageError:
            self.record.refused += 1
            return
        self._inbox.put((msg, now))

    def _use(self, msg, arrived: float, now: float) -> None:
        """One sample into the filter, as the service's loop-thread callback does."""
        from perception.breathing import live_displacement_mm

        r = self.record
        disp = live_displacement_mm(*self.reference, msg.rotation, msg.translation_mm)
        res = self.estimator.update(msg.time_s, disp)
        r.sample_capture_s.append(msg.time_s)
        r.sample_arrival_s.append(arrived)
        r.sample_used_s.append(now)
        r.sample_accepted.append(res.accepted)

    def _cycle(self, now: float) -> None:
        """One loop cycle's correction: fresh estimator output through the ramp, else ramp to zero."""
        r = self.record
        corr = self.estimator.correction(now)
        want = corr.offset_m if corr.fresh else np.zeros(3)  # the service's rule: only fresh data corrects
        out = self.ramp.update(want, self.period_s)
        r.tick_s.append(now)
        r.offset_mm.append(np.asarray(out, float) * 1000.0)
        r.status.append(corr.status.value)

    def _loop(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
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
        r = self.record
        ok = np.asarray(r.sample_accepted, bool)
        return (np.asarray(r.sample_used_s) - np.asarray(r.sample_capture_s))[ok] if ok.any() else np.zeros(0)

    def residuals(self, true_displacement_mm, latency_s: float, skip_first_s: float = 1.0):
        """(uncorrected (n,), corrected (n,)) error norms, mm, over cycles whose correction was fresh.

        ``true_displacement_mm(wall_s)`` is the truth where the needle is when the cycle's target is
        reached, ``latency_s`` after the cycle (the estimator predicts that far ahead).
        """
        r = self.record
        t = np.asarray(r.tick_s)
        ok = np.asarray([s == "ok" for s in r.status]) & (t >= (t[0] + skip_first_s if len(t) else 0))
        if not ok.any():
            return np.zeros(0), np.zeros(0)
        truth = np.array([true_displacement_mm(x + latency_s) for x in t[ok]])
        off = np.asarray(r.offset_mm)[ok]
        return np.linalg.norm(truth, axis=1), np.linalg.norm(truth - off, axis=1)


def rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan
