"""Shared fixtures of the safety tests: a supervisor with a recording halt and recorder."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from safety.machine import SafetyEvent, SafetyState, SafetySupervisor, SupervisorInputs
from safety.settings import SafetySettings


@dataclass
class Rig:
    supervisor: SafetySupervisor
    halts: list = field(default_factory=list)
    records: list = field(default_factory=list)

    def kinds(self, kind: str) -> list[tuple]:
        return [r for r in self.records if r[0] == kind]


def ready_inputs() -> SupervisorInputs:
    """Everything a guard can ask for holds."""
    return SupervisorInputs(
        arm_connected=True,
        arm_running=True,
        registration_valid=True,
        safety_console_alive=True,
        motion_finished=True,
        target_selected=True,
        target_reachable=True,
        input_times_s={"robot_state": 0.0, "registration": 0.0},
    )


def make_rig(**settings) -> Rig:
    rig = Rig(supervisor=None)  # type: ignore[arg-type]
    rig.supervisor = SafetySupervisor(
        SafetySettings(**settings),
        halt=rig.halts.append,
        record=lambda kind, code, message, details: rig.records.append((kind, code, message, details)),
        clock=lambda: 100.0,
    )
    return rig


def drive_to(rig: Rig, state: SafetyState) -> None:
    """Bring a fresh supervisor into ``state`` along the table, then forget the records."""
    from rtctl.protocol.bus import Role
    from safety.machine import StopReason

    s, i = rig.supervisor, ready_inputs()
    if state in (SafetyState.ARMED, SafetyState.MOVING):
        assert s.request(SafetyEvent.ARM, i, role=Role.OPERATOR).accepted
    if state is SafetyState.MOVING:
        assert s.request(SafetyEvent.GO, i, role=Role.OPERATOR).accepted
    if state is SafetyState.STOPPED:
        s.stop(StopReason("test", "test stop", "test"))
    assert s.state is state
    rig.halts.clear()
    rig.records.clear()


@pytest.fixture(name="make_rig")
def _make_rig_fixture():
    return make_rig


@pytest.fixture(name="drive_to")
def _drive_to_fixture():
    return drive_to


@pytest.fixture(name="ready")
def _ready_fixture():
    return ready_inputs
