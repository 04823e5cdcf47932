"""README stays true: its ur-rtde script runs against the simulator."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from rtctl.sim.process import SimulatorProcess

README = Path(__file__).resolve().parents[2] / "README.md"


def _script() -> str:
    text = README.read_text()
    m = re.search(r"<!-- readme-ur-rtde-script -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README lost its ur-rtde script block"
    return m.group(1)


def test_readme_script_is_ten_lines():
    lines = [ln for ln in _script().splitlines() if ln.strip()]
    assert len(lines) <= 10


@pytest.mark.integration
def test_readme_script_moves_the_simulated_arm():
    with SimulatorProcess() as sim:
        before = sim.state()["tcp_pose"]
        script = _script().replace('"127.0.0.2"', repr(sim.host))
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        after = sim.state()
        assert abs(after["tcp_pose"][2] - before[2] - 0.02) < 0.0005  # m: moveL arrives within 0.5 mm
        assert after["digital_out"] & 1
        assert "TCP now" in proc.stdout
