"""`rtctl bench deploy`: the stop latency across the router is measured and written (short form)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rtctl.netns_lab import unavailable_reason

REPO = Path(__file__).resolve().parents[2]
_REASON = unavailable_reason()
pytestmark = [pytest.mark.integration, pytest.mark.skipif(_REASON is not None, reason=str(_REASON))]


@pytest.mark.timeout(600)
def test_bench_deploy_measures_stops_across_the_router(tmp_path):
    out = tmp_path / "deploy.json"
    before = _namespaces()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtctl.cli",
            "bench",
            "deploy",
            "--trials",
            "8",
            "--no-loopback",
            "--json",
            str(out),
        ],
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=540,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    data = json.loads(out.read_text())
    router = data["runs"]["router"]
    samples = router["samples_ms"]
    assert (
        router["trials"] == len(samples) >= 6
    )  # a trial may fail on the loaded machine: counted, not hidden
    assert all(0.0 < s < 1000.0 for s in samples)
    assert sorted(samples)[-2] <= router["latency_ms"]["p99"] <= max(samples)
    assert router["other"]["topology"]["router"] == "tcp/169.254.77.1:7447"
    assert "across the router: p99" in r.stdout and "loopback" not in data["runs"]
    assert _namespaces() - before == set()  # the lab is gone: none of its namespaces is left behind


def _namespaces() -> set[str]:
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {ln.split()[0] for ln in listed.splitlines() if ln.startswith("rtl")}
