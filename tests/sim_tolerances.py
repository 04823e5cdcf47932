"""The simulator tests' tolerances for a loaded machine: a plain module, imported by tests and conftest.

Tests import it as ``from sim_tolerances import SIM_TEST_OVERRIDE`` (tests/ is on sys.path: pytest puts
the root conftest's folder there).  Not ``from conftest import``: several packages have a conftest and
that name finds whichever was imported first.
"""

from __future__ import annotations

# Why these differ from config/default.toml: the tests run on a loaded 2-core machine next to
# other engineers' jobs, where a process can be descheduled for 100 ms (on this PREEMPT_NONE
# kernel even the simulator's SCHED_FIFO threads: README, "The controller simulator").  A larger
# state-age limit (the loop's, and the supervisor's robot_state staleness, which measures the same
# age) and a slower watchdog keep such stalls from being mistaken for faults; the injected faults
# (freeze, latency) are made larger than these.  unlock_delay_s is shortened so that protective
# stop recovery (5 s on a real controller) does not dominate the run time.
SIM_TEST_OVERRIDE: dict[str, dict] = {
    "loop": {"max_state_age_s": 0.3},
    "safety.staleness": {"robot_state_max_age_s": 0.3},
    "arm": {"watchdog_min_frequency_hz": 3.0, "connect_timeout_s": 2.0},
    "simulator": {"unlock_delay_s": 1.5},
}
