"""The simulator tests' tolerances for a loaded machine: a plain module, imported by tests and conftest.

Tests import it as ``from sim_tolerances import SIM_TEST_OVERRIDE`` (tests/ is on sys.path: pytest puts
the root conftest's folder there).  Not ``from conftest import``: several packages have a conftest and
that name finds whichever was imported first.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

LOADED_MACHINE_TOML = Path(__file__).resolve().parents[1] / "config" / "examples" / "loaded-machine.toml"


def flat_sections(table: dict, prefix: str = "") -> dict[str, dict]:
    """``{"safety": {"staleness": {...}}}`` -> ``{"safety.staleness": {...}}`` (write_toml's form)."""
    out: dict[str, dict] = {}
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    if prefix and scalars:
        out[prefix] = scalars
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(flat_sections(v, f"{prefix}.{k}" if prefix else k))
    return out


# Why these differ from config/default.toml: the tests run on a loaded 2-core machine next to other
# engineers' jobs (config/examples/loaded-machine.toml says why per key); the injected faults
# (freeze, latency) are made larger than these.
SIM_TEST_OVERRIDE: dict[str, dict] = flat_sections(tomllib.loads(LOADED_MACHINE_TOML.read_text()))
