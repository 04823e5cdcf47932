"""Running a benchmark of the running service as a user would (`rtctl bench NAME ... --json FILE`).

A plain module imported by the benchmark tests next to it, not a conftest.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (rootdir conftest)

from rtctl.config_file import write_toml

REPO = Path(__file__).resolve().parents[3]


def run_bench(
    name: str, args: list[str], tmp_path: Path, timeout_s: float
) -> tuple[dict, subprocess.CompletedProcess]:
    """Run `rtctl bench NAME ARGS` with the loaded-machine tolerances; its JSON and the finished process."""
    override = write_toml(tmp_path / "loaded.toml", SIM_TEST_OVERRIDE)
    out = tmp_path / f"{name}.json"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtctl.cli",
            "bench",
            name,
            *args,
            "--config",
            str(override),
            "--json",
            str(out),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert out.exists(), run.stdout + run.stderr
    return json.loads(out.read_text()), run
