"""Pacer with a fake clock: fixed grid, overruns counted and skipped, never bunched, streaks."""

from __future__ import annotations

import pytest

from rtctl.pacer import Pacer

PERIOD_S = 0.002
CLOCK_EXACT_S = 1e-12  # s: the fake clock adds the pacer's own numbers, round-off only


class FakeClock:
    """A clock that only moves when the test (work) or the pacer (sleep) moves it."""

    def __init__(self, t0: float = 100.0):
        self.t = t0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        assert seconds > 0, "the pacer must never sleep a non-positive time"
        self.sleeps.append(seconds)
        self.t += seconds

    def work(self, seconds: float) -> None:
        self.t += seconds


def _pacer(clock: FakeClock) -> Pacer:
    p = Pacer(PERIOD_S, clock=clock, sleep=clock.sleep)
    p.start()
    return p


def _on_grid(t: float, t0: float) -> bool:
    k = (t - t0) / PERIOD_S
    return abs(k - round(k)) < 1e-6


def test_on_time_cycles_sleep_only_the_rest_of_the_period():
    clock = FakeClock()
    t0 = clock()
    p = _pacer(clock)
    for i in range(1, 11):
        clock.work(0.0005)
        assert p.wait() is True
        assert clock() == pytest.approx(t0 + i * PERIOD_S, abs=CLOCK_EXACT_S)  # woke at the deadline
    assert clock.sleeps == pytest.approx([PERIOD_S - 0.0005] * 10, abs=CLOCK_EXACT_S)
    assert p.stats.cycles == 10 and p.stats.overruns == 0 and p.stats.skipped == 0


def test_overrun_is_counted_and_missed_wakeups_are_skipped_not_bunched():
    clock = FakeClock()
    t0 = clock()
    p = _pacer(clock)
    clock.work(2.5 * PERIOD_S)  # this cycle's work runs 2.5 periods
    assert p.wait() is False
    assert p.stats.overruns == 1
    # deadlines 1 and 2 passed while working: both skipped; the next wake-up is grid point 3
    assert p.stats.skipped == 2
    assert clock() == pytest.approx(t0 + 3 * PERIOD_S, abs=CLOCK_EXACT_S)
    assert _on_grid(clock(), t0)
    # never bunched: the following cycles are a full period apart again
    wakes = []
    for _ in range(5):
        clock.work(0.0001)
        assert p.wait() is True
        wakes.append(clock())
    gaps = [b - a for a, b in zip([t0 + 3 * PERIOD_S] + wakes, wakes, strict=False)]
    assert gaps == pytest.approx([PERIOD_S] * 5, abs=CLOCK_EXACT_S)


def test_overrun_of_exactly_past_the_deadline_skips_one():
    clock = FakeClock()
    p = _pacer(clock)
    clock.work(PERIOD_S * 1.01)
    assert p.wait() is False
    assert p.stats.skipped == 1
    assert all(s < PERIOD_S for s in clock.sleeps)  # sleeps only to the next grid point


def test_wakeups_stay_on_the_grid_under_random_overruns():
    import random

    rng = random.Random(7)
    clock = FakeClock()
    t0 = clock()
    p = _pacer(clock)
    for _ in range(500):
        clock.work(rng.choice([0.0002, 0.0015, 0.003, 0.0071]))
        p.wait()
        assert _on_grid(clock(), t0)
        assert p.deadline == pytest.approx(clock(), abs=CLOCK_EXACT_S)
    s = p.stats
    assert s.cycles == 500
    assert 0 < s.overruns < 500
    # every grid point was either a cycle's wake-up or counted as skipped
    n_grid = round((clock() - t0) / PERIOD_S)
    assert s.cycles + s.skipped == n_grid


def test_consecutive_overrun_streaks_are_tracked_and_reset():
    clock = FakeClock()
    p = _pacer(clock)
    for _ in range(4):
        clock.work(1.5 * PERIOD_S)
        p.wait()
    assert p.stats.consecutive_overruns == 4
    clock.work(0.0001)
    assert p.wait() is True
    assert p.stats.consecutive_overruns == 0
    for _ in range(2):
        clock.work(1.5 * PERIOD_S)
        p.wait()
    assert p.stats.consecutive_overruns == 2
    assert p.stats.max_consecutive_overruns == 4
    assert p.stats.overruns == 6


def test_restart_resets_the_schedule_to_now():
    clock = FakeClock()
    p = _pacer(clock)
    clock.work(10.0)  # a long pause (e.g. before the loop runs again)
    assert p.start() == clock()
    clock.work(0.0001)
    assert p.wait() is True  # no burst of catch-up cycles after a restart
    assert p.stats.overruns == 0


@pytest.mark.parametrize("bad", [0.0, -0.002, float("nan")])
def test_period_must_be_positive(bad):
    with pytest.raises(ValueError, match="period_s"):
        Pacer(bad)
