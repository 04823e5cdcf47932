"""How long a SCHED_FIFO thread is held off its CPU by a normal-priority neighbour on that CPU.

``python tests/rtctl/fifo_stall_probe.py [SECONDS] [CPU]`` (root): a SCHED_FIFO 90 thread wakes every
1 ms on CPU (default 0) and spins for a fraction of each millisecond (0.5, 0.8, 0.97), first alone, then
with a normal-priority busy process pinned to the same CPU; prints, per case, the wake-ups more than
5 ms late, the longest and when they came.  Not a test: a measurement, run by hand (safety/NOTES.md).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time


def _probe(seconds: float, cpu: int, busy: float) -> list[tuple[float, float]]:
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
    late: list[tuple[float, float]] = []
    t0 = time.monotonic()
    nxt = t0
    while True:
        nxt += 0.001
        spin_until = time.monotonic() + busy * 0.001
        while time.monotonic() < spin_until:
            pass
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)
        now = time.monotonic()
        if now - nxt > 0.005:
            late.append((now - t0, (now - nxt) * 1000.0))
            nxt = now
        if now - t0 > seconds:
            return late


def _hog(cpu: int) -> None:
    os.sched_setaffinity(0, {cpu})
    while True:
        pass


def _case(seconds: float, cpu: int, busy: float, q) -> None:
    q.put(_probe(seconds, cpu, busy))


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 4.0
    cpu = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    ctx = mp.get_context("fork")
    for neighbour in (False, True):
        hog = ctx.Process(target=_hog, args=(cpu,), daemon=True) if neighbour else None
        if hog:
            hog.start()
        try:
            for busy in (0.5, 0.8, 0.97):
                q = ctx.Queue()
                p = ctx.Process(target=_case, args=(seconds, cpu, busy, q))
                p.start()
                late = q.get(timeout=seconds + 30)
                p.join(10)
                worst = max((ms for _, ms in late), default=0.0)
                at = ", ".join(f"{t:.2f} s" for t, _ in late[:6])
                print(f"neighbour={'busy' if neighbour else 'none':4s} fifo busy {busy:4.0%}: "  # noqa: T201
                      f"{len(late)} wake-ups > 5 ms late in {seconds:g} s, longest {worst:.1f} ms"
                      + (f" (at {at})" if late else ""), flush=True)
        finally:
            if hog:
                hog.terminate()
                hog.join(5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
