"""Fixtures shared by every test package: small and generic.

- ``sim_override``: the override file the simulator tests use (``sim_tolerances.SIM_TEST_OVERRIDE``).
- ``sim``: a fresh `rtctl sim` child process on its own loopback address (function scope:
  for tests that break it); ``shared_sim``: one per test module (for tests that leave it usable).
- ``config_for``: a helper ``config_for(sim, **sections)``, the config a client of ``sim`` loads.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (this conftest's folder)

from rtctl.config_file import write_toml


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
