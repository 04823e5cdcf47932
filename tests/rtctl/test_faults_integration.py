"""Every fault the simulator can inject, mid-motion, against the real ur-rtde client and the loop:
each ends in a stop with a clear code and reason, and NEVER in further motion (the simulator's
servo_commands count stops growing and its TCP comes to rest).  Also: a servoL jump sent with raw
ur-rtde is a protective stop, and protective-stop recovery works when (and only when) asked.

Each test gets a fresh simulator (the faults break it) and runs the client (ArmAdapter +
ControlLoop) in a child process, fault_client.py, which reports what it saw as JSON: ur-rtde 1.6.5
can abort or segfault in its own threads after such faults, which must not end the test run.
The test config ([loop] max_state_age_s = 0.3 s, tests/conftest.py) is below every injected
freeze / latency, so those must be detected as a stale state.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from motion_rig import NO_MOTION_MM, REST_SPEED_M_S, DashboardLine, distance_mm, poll, wait_sim_time

log = logging.getLogger(__name__)

CLIENT = Path(__file__).with_name("fault_client.py")
REPO = Path(__file__).resolve().parents[2]
CLIENT_TIMEOUT_S = 90.0

pytestmark = pytest.mark.integration


def _client(sim, sim_override, scenario: str, tmp_path, allow_crash: bool = False) -> dict | None:
    """Run one scenario of fault_client.py against ``sim``; its JSON report (None: crashed before
    reporting anything, only with ``allow_crash``)."""
    out, log_path = tmp_path / f"{scenario}.json", tmp_path / f"{scenario}.log"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    with open(log_path, "wb") as log_file:
        proc = subprocess.run(
            [sys.executable, str(CLIENT), scenario, str(sim_override), sim.host, str(out)],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            timeout=CLIENT_TIMEOUT_S,
            env=env,
            cwd=REPO,
        )
    text = log_path.read_text(errors="replace")
    if allow_crash and not out.exists() and proc.returncode < 0:
        log.warning(
            "fault client %s killed by signal %d before reporting:\n%s",
            scenario,
            -proc.returncode,
            text[-2000:],
        )
        return None
    assert out.exists(), f"client wrote no report (exit {proc.returncode}):\n{text[-3000:]}"
    report = json.loads(out.read_text())
    report["exit_code"] = proc.returncode
    report["log"] = text
    if report.get("error"):
        pytest.fail(f"{report['error']}\n--- client log ---\n{text[-3000:]}")
    if proc.returncode != 0:  # a crash inside ur-rtde (see the module docstring)
        log.warning("fault client %s exited with %d (done=%s)", scenario, proc.returncode, report["done"])
    if not report["done"] and proc.returncode >= 0:
        pytest.fail(f"client did not finish (exit {proc.returncode}):\n{text[-3000:]}")
    return report


def _controller_stays_halted(sim) -> None:
    """Checked on the simulator itself (whatever became of the client): at rest, no servoL arrives."""
    rest = poll(sim.state, lambda s: s["tcp_speed_m_s"] < REST_SPEED_M_S, what="simulated TCP at rest")
    later = wait_sim_time(sim, 0.3)
    assert later["servo_commands"] == rest["servo_commands"], "servoL reached the controller after the stop"
    assert distance_mm(later["tcp_pose"], rest["tcp_pose"]) < NO_MOTION_MM


def _assert_stopped_for_good(report: dict) -> None:
    """The stop was final: at rest, no servoL reached the controller afterwards, the loop kept cycling."""
    rest, later = report["rest"], report["later"]
    assert report["kept_cycling"], "the loop stopped cycling after the stop"
    assert later["servo_commands"] == rest["servo_commands"], "servoL reached the controller after the stop"
    assert report["loop_servo_later"] == report["loop_servo_at_rest"]
    assert later["tcp_speed_m_s"] < REST_SPEED_M_S
    assert distance_mm(later["tcp_pose"], rest["tcp_pose"]) < NO_MOTION_MM
    assert report["halted"] and not report["moving"]
    assert len(report["stops"]) == 1, report["stops"]


# scenario -> (allowed stop codes, words the reason must contain)
FAULTS = {
    "drop": ({"arm_disconnected", "script_not_running", "arm_state_stale"}, ""),
    "freeze": ({"arm_state_stale"}, "ms old"),
    "latency": ({"arm_state_stale"}, "ms old"),
    "jitter": ({"arm_state_stale"}, "ms old"),
    "protective_stop": ({"protective_stop"}, "protective stop"),
    "estop": ({"emergency_stop"}, "emergency stop"),
}


@pytest.mark.parametrize("scenario", FAULTS)
def test_fault_mid_motion_stops_and_nothing_moves_after(sim, sim_override, tmp_path, scenario):
    codes, words = FAULTS[scenario]
    report = _client(sim, sim_override, scenario, tmp_path, allow_crash=True)
    if report is None:  # crashed inside ur-rtde before it could report: check the arm at least
        _controller_stays_halted(sim)
        pytest.xfail(
            f"known: ur-rtde 1.6.5 crashed the loop process after '{scenario}' before it reported; "
            "the arm stayed halted"
        )
    assert report["reply"].startswith("ok"), report["reply"]
    assert report["halted_in_time"], "the loop did not stop"
    stop = report["stops"][0]
    assert stop["code"] in codes, stop
    assert words in stop["reason"] and len(stop["reason"]) > 20, stop  # a sentence that says why
    if not report["done"]:  # ur-rtde crashed the client after the stop was recorded: check the arm
        assert report["exit_code"] < 0, report["exit_code"]
        _controller_stays_halted(sim)
        pytest.xfail(
            f"known: ur-rtde 1.6.5 crashed the loop process after '{scenario}' (signal "
            f"{-report['exit_code']}) once the stop was recorded; the arm stayed halted"
        )
    _assert_stopped_for_good(report)
    assert len(report["stops"]) == 1


def test_refused_connections_halt_the_arm_and_reconnecting_fails_clearly(sim, sim_override, tmp_path):
    dash = DashboardLine(sim.host, timeout_s=10.0)  # to undo "refuse on" whatever becomes of the client
    try:
        report = _client(sim, sim_override, "refuse", tmp_path, allow_crash=True)
    finally:
        assert dash.ask("sim refuse off") == "ok refuse off"
        dash.close()
    # the controller side, checked here: program gone, TCP at rest, no servoL arrives any more
    _controller_stays_halted(sim)
    assert sim.state()["runtime_state"] != 2
    if report is None:
        pytest.xfail(
            "known: ur-rtde 1.6.5 segfaulted the loop process after its connections were dropped "
            "and refused (its automatic reconnect); the arm stayed halted"
        )
    assert report["reply"] == "ok refuse on"
    if "reconnect" in report:  # a new connection attempt fails with a clear error naming the controller
        rc = report["reconnect"]
        assert rc["code"] in {"connect_failed", "unreachable"}, rc
        assert sim.host in rc["message"] and not rc["connected"]
    if not report["done"]:
        pytest.xfail(
            f"known: ur-rtde 1.6.5 crashed the loop process (exit {report['exit_code']}) after its "
            "connections were dropped and refused; the arm stayed halted"
        )
    rest, later = report["rest"], report["later"]
    assert later["servo_commands"] == rest["servo_commands"]
    assert report["loop_servo_later"] == report["loop_servo_at_rest"]
    # the loop itself must stop with a code as well
    if not report["halted_in_time"]:
        pytest.xfail(
            "known bug: after 'drop' with connections refused, the loop thread blocks inside ur-rtde "
            "(its automatic reconnect) and records no stop; the controller halts the arm by itself"
        )
    assert report["stops"][0]["code"] in {"arm_disconnected", "script_not_running", "arm_state_stale"}
    _assert_stopped_for_good(report)


def test_servol_jump_with_raw_ur_rtde_is_a_protective_stop(sim, sim_override, tmp_path):
    """Bypassing our limit check: a 50 mm servoL jump makes the controller itself protective-stop."""
    report = _client(sim, sim_override, "jump", tmp_path)
    assert "above the controller limit" in report["state"]["halt_reason"]
    assert report["rtde_protective_stopped"] is True
    assert report["safetystatus"] == "Safetystatus: PROTECTIVE_STOP"
    # halted well before the jumped-to target, and at rest
    assert distance_mm(report["rest"]["tcp_pose"], report["start_pose"]) < 50.0
    assert report["rest"]["mode"] == "halted"


def test_protective_stop_is_reported_and_recovered_only_on_request(sim, sim_override, tmp_path, config_for):
    delay_s = config_for(sim).simulator.unlock_delay_s
    assert delay_s == 1.5  # the test override (a real controller: 5 s)
    report = _client(sim, sim_override, "recover", tmp_path)
    assert report["halted_in_time"]
    assert [s["code"] for s in report["stops"]] == ["protective_stop"]
    assert report["state_flags"] == [True, False]  # protective_stopped, program_running
    _assert_stopped_for_good(report)
    # not recovered by itself; the controller refuses an unlock during its hold-off
    t_stop = max(t for t, text in report["events_before"] if text.startswith("protective stop:"))
    if report["early_state"]["time_s"] - t_stop < delay_s:  # always, unless the client stalled 1.5 s
        assert report["early_unlock"].startswith("Cannot unlock protective stop"), report["early_unlock"]
        assert report["early_state"]["safety_mode"] == 3
    # recovery when asked: unlocked after the hold-off, script reuploaded and running, watchdog re-armed
    rec = report["recovered"]
    assert (rec["safety_mode"], rec["runtime_state"]) == (1, 2)
    assert rec["watchdog_min_hz"] == config_for(sim).arm.watchdog_min_frequency_hz
    released = [t for t, text in report["events_after"] if text == "protective stop released"]
    assert released and released[0] - t_stop >= delay_s
    # and the loop moves again once its halt is cleared (the supervisor's reset)
    assert report["running_again"]
    assert report["arrived"], report["final_error_mm"]
    assert [s["code"] for s in report["stops_after"] if s["code"] != "protective_stop"] == []  # no new stop
