"""`rtctl register --teach` on the simulator: hand-guided touches, "mark", accept, JSON out."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtctl.config_file import write_toml
from safety.audit import AuditLog, AuditWriter, read_records, verify_file

REPO = Path(__file__).resolve().parents[2]
TRUE_ROTVEC = np.array([0.1, -0.2, 0.3])  # rad: the simulated patient's plan -> base
TRUE_T_MM = np.array([300.0, -150.0, 250.0])


@pytest.mark.integration
def test_teach_mode_registration_recovers_the_true_transform(sim, sim_override, tmp_path):
    from scipy.spatial.transform import Rotation

    from rtctl.config import load_config

    markers = np.array([[-40, -30, 0], [45, -35, 5], [-35, 40, 10], [40, 45, -5], [0, 0, 25.0]])
    plan_csv = tmp_path / "markers.csv"
    np.savetxt(plan_csv, markers, delimiter=",", header="x_mm,y_mm,z_mm", comments="")
    cfg_path = write_toml(
        tmp_path / "teach.toml",
        {
            **load_config(sim_override).model_dump(include={"loop"}),
            "arm": {"host": sim.host, "watchdog_min_frequency_hz": 3.0},
            "safety": {"audit_path": str(tmp_path / "audit.jsonl")},
        },
    )
    out = tmp_path / "reg.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rtctl.cli", "register", "--teach", "--markers", str(plan_csv),
         "--out", str(out), "--config", str(cfg_path)],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    rot = Rotation.from_rotvec(TRUE_ROTVEC)
    try:
        for k, v in enumerate(markers):
            line = ""
            while "touch marker" not in line:  # the prompt for marker k
                line = proc.stdout.readline()
                assert line, "rtctl register ended early"
            goal_m = (rot.apply(v) + TRUE_T_MM) / 1000.0
            assert sim.sim("guide " + " ".join(f"{c:.6f}" for c in goal_m)).startswith("ok")
            deadline = time.monotonic() + 15.0
            while True:  # the hand arrives: the simulator reports the TCP there and at rest
                st = sim.state()
                if np.linalg.norm(np.array(st["tcp_pose"][:3]) - goal_m) < 0.002 and st["tcp_speed_m_s"] == 0:
                    break
                assert time.monotonic() < deadline, f"marker {k + 1} not reached"
                time.sleep(0.02)
            proc.stdin.write("mark\n")
            proc.stdin.flush()
        line = ""
        while "accept or reject" not in line:
            line = proc.stdout.readline()
            assert line, "no FRE shown"
        proc.stdin.write("accept\n")
        proc.stdin.flush()
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    reg = json.loads(out.read_text())
    got = Rotation.from_matrix(reg["rotation"])
    assert (got.inv() * rot).magnitude() < np.radians(0.5)  # rad: touch noise 0.1 mm on a 90 mm layout
    assert np.linalg.norm(np.array(reg["translation_mm"]) - TRUE_T_MM) < 1.0  # mm
    assert reg["fre_mm"] < 0.5
    assert sim.state()["mode"] != "teach"  # freedrive ended
    # the session is in the audit log, one record a step, on an intact chain
    assert verify_file(tmp_path / "audit.jsonl").ok
    records = list(read_records(tmp_path / "audit.jsonl"))
    codes = [r["code"] for r in records]
    assert codes == ["teach_start", *["teach_marker"] * len(markers), "registration_computed",
                     "registration_accepted", "teach_end"], codes
    touched = [r["details"]["tip_mm"] for r in records if r["code"] == "teach_marker"]
    expected_mm = Rotation.from_rotvec(TRUE_ROTVEC).apply(markers) + TRUE_T_MM
    assert np.abs(np.array(touched) - expected_mm).max() < 2.0  # mm: the simulator's guide tolerance
    assert records[-2]["details"]["fre_mm"] == reg["fre_mm"]
    assert records[-1]["details"]["accepted"] is True


@pytest.mark.integration
def test_a_controller_that_does_not_enter_teach_mode_aborts_with_the_reason(
    sim, sim_override, monkeypatch, tmp_path
):
    from rtctl.arm import ArmAdapter
    from rtctl.config import load_config
    from rtctl.teach import TeachAborted, acquire_registration

    cfg = load_config(sim_override)
    cfg.arm.host = sim.host
    # as ur-rtde answers when the controller never reports the command done
    monkeypatch.setattr(ArmAdapter, "teach_mode", lambda self, enabled: False)
    asked: list[str] = []
    markers = np.array([[-40, -30, 0], [45, -35, 5], [-35, 40, 10.0]])
    audit = AuditWriter(AuditLog(tmp_path / "audit.jsonl"))
    with pytest.raises(TeachAborted, match="did not enter teach mode.*script running True"):
        acquire_registration(cfg, markers, markers, read_line=lambda: asked.append("read") or None,
                             write=asked.append, audit=audit)
    audit.close()
    assert "read" not in asked  # no prompt for a touch that could not be guided
    assert sim.state()["mode"] != "teach"
    records = list(read_records(tmp_path / "audit.jsonl"))
    assert [r["code"] for r in records] == ["teach_start", "teach_end"]
    assert records[-1]["details"]["accepted"] is False
    assert "did not enter teach mode" in records[-1]["message"]
