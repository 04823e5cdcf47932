"""Fixtures shared by every test package: small and generic.

- :func:`write_toml` (from :mod:`rtctl.config_file`): write a config override file.
- ``sim_override``: the override file the simulator tests use (see :data:`SIM_TEST_OVERRIDE`).
- ``sim``: a fresh `rtctl sim` child process on its own loopback address (function scope:
  for tests that break it); ``shared_sim``: one per test module (for tests that leave it usable).
- ``config_for``: a helper ``config_for(sim, **sections)``, the config a client of ``sim`` loads.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from rtctl.config_file import write_toml  # noqa: F401 - tests import it from here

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


@pytest.fixture(scope="session")
def sim_override(tmp_path_factory) -> Path:
    """Override TOML for simulator tests (both the `rtctl sim` child and the clients load it)."""
    return write_toml(tmp_path_factory.mktemp("sim-config") / "sim-test.toml", SIM_TEST_OVERRIDE)


def _config_for(sim, override: Path | None = None, **sections):
    """Config of a client of ``sim``: the test override, ``[arm] host`` = the sim's address, ``sections``.

    ``sections`` are ``{key: value}`` dicts per section, e.g. ``limits={"max_speed_m_s": 0.05}``.
    """
    from rtctl.config import load_config

    overrides: dict[str, dict] = {k: dict(v) for k, v in sections.items()}
    overrides.setdefault("arm", {})["host"] = sim.host
    return load_config(
        override if override is not None else getattr(sim, "config", None), overrides=overrides
    )


@pytest.fixture
def config_for():
    """The helper ``config_for(sim, **sections)``: the config a client of ``sim`` loads."""
    return _config_for


def _start_sim(config: Path):
    from rtctl.sim.process import SimulatorProcess

    proc = SimulatorProcess(config=str(config))
    proc.start()
    return proc


@pytest.fixture
def sim(sim_override) -> Iterator:
    """A fresh simulator child process (for tests that break it); stopped after the test."""
    proc = _start_sim(sim_override)
    try:
        yield proc
    finally:
        proc.__exit__(None, None, None)


@pytest.fixture(scope="module")
def shared_sim(sim_override) -> Iterator:
    """One simulator per test module, for tests that leave it usable."""
    proc = _start_sim(sim_override)
    try:
        yield proc
    finally:
        proc.__exit__(None, None, None)
