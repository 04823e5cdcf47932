"""Needle sequence: approach on the axis, insertion, deposit, retraction; no lateral motion inside."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.registration import register
from rtctl.config import ArmSettings
from rtctl.needle import NeedleCorridor, NeedleError, StepKind, check_sequence, needle_rotvec, plan_sequence
from rtctl.protocol.plan import Plan, Template, TemplateSettings

POS_ATOL_M = 1e-9  # pure geometry, m
REGISTERED_POS_ATOL_M = 1e-7  # through a registration (mm -> m, a rotation): 0.1 um
AXIS_ATOL = 1e-9  # unit axis components (dimensionless)
AXIS_EXACT = 1e-12  # unit axis components where no registration is applied (dimensionless)
TEMPLATE = TemplateSettings(standoff_mm=12.0, insertion_speed_mm_s=4.0, retraction_speed_mm_s=8.0)
ARM = ArmSettings(deposit_digital_output=3, deposit_pulse_s=0.25)


def _target(hole="FG", depth=2):
    plan = Plan.from_dict(
        {"name": "t", "paths": [{"hole": hole, "depths_mm": [50.0, 60.0]}]}, Template(TEMPLATE)
    )
    return plan.paths[hole].target(depth)


def _registration():
    rng = np.random.default_rng(1)
    rotation = Rotation.from_euler("zyx", [120, -5, 178], degrees=True).as_matrix()
    translation = np.array([-150.0, -420.0, 300.0])
    markers = np.c_[rng.uniform(-40, 100, 9), 100 + rng.normal(0, 3, 9), rng.uniform(40, 180, 9)]
    return register(markers, markers @ rotation.T + translation, "kabsch"), rotation, translation


def test_sequence_in_plan_frame_has_the_four_steps():
    target = _target()
    seq = plan_sequence(target, TEMPLATE, ARM)
    kinds = [s.kind for s in seq.steps]
    assert kinds == [StepKind.APPROACH, StepKind.INSERT, StepKind.DEPOSIT, StepKind.RETRACT]
    # F G = (25, 30) mm on the plate at z = 0, needle +z, standoff 12 mm before the plate
    np.testing.assert_allclose(seq.standoff_m, [0.025, 0.030, -0.012], atol=POS_ATOL_M)
    np.testing.assert_allclose(seq.target_m, [0.025, 0.030, 0.060], atol=POS_ATOL_M)
    insert = seq.step(StepKind.INSERT)
    assert insert.speed_m_s == pytest.approx(0.004)
    assert insert.duration_s == pytest.approx(0.072 / 0.004)
    deposit = seq.step(StepKind.DEPOSIT)
    assert deposit.digital_output == 3 and deposit.pulse_s == 0.25
    np.testing.assert_allclose(deposit.start_m, seq.target_m)
    retract = seq.step(StepKind.RETRACT)
    assert retract.speed_m_s == pytest.approx(0.008)
    np.testing.assert_allclose(retract.end_m, seq.standoff_m, atol=POS_ATOL_M)
    # tool z is the needle axis in every step
    for s in seq.steps:
        tool_z = Rotation.from_rotvec(s.rotvec).as_matrix()[:, 2]
        np.testing.assert_allclose(tool_z, [0, 0, 1], atol=AXIS_EXACT)


def test_sequence_through_registration_lands_on_the_mapped_target():
    reg, rotation, translation = _registration()
    target = _target()
    seq = plan_sequence(target, TEMPLATE, ARM, reg, start_m=[-0.2, -0.3, 0.4])
    expected_target_m = (rotation @ target.point_mm + translation) / 1000.0
    np.testing.assert_allclose(seq.target_m, expected_target_m, atol=REGISTERED_POS_ATOL_M)
    axis_base = rotation @ target.axis
    tool_z = Rotation.from_rotvec(seq.step(StepKind.INSERT).rotvec).as_matrix()[:, 2]
    np.testing.assert_allclose(tool_z, axis_base, atol=AXIS_ATOL)
    insert = seq.step(StepKind.INSERT)
    direction = (insert.end_m - insert.start_m) / insert.length_m
    np.testing.assert_allclose(direction, axis_base, atol=AXIS_ATOL)  # insertion is purely axial
    assert seq.step(StepKind.APPROACH).speed_m_s is None
    assert len(seq.step(StepKind.APPROACH).end_pose) == 6


def test_reflected_registration_refused():
    reg, _, _ = _registration()
    mirrored = dataclasses.replace(reg, rotation=reg.rotation @ np.diag([1.0, 1.0, -1.0]))
    assert mirrored.is_reflection
    with pytest.raises(NeedleError) as err:
        plan_sequence(_target(), TEMPLATE, ARM, mirrored)
    assert err.value.code == "reflected_registration"


def test_start_inside_refused():
    with pytest.raises(NeedleError) as err:
        plan_sequence(_target(), TEMPLATE, ARM, start_m=[0.025, 0.030, 0.010])
    assert err.value.code == "start_inserted"


@pytest.fixture
def corridor():
    axis = np.array([0.0, 0.0, 1.0])
    return NeedleCorridor(np.array([0.1, 0.2, 0.3]), axis, needle_rotvec(axis), lateral_tolerance_m=1e-4)


def test_axial_motion_inside_is_allowed(corridor):
    corridor.check_segment([0.1, 0.2, 0.29], [0.1, 0.2, 0.36])  # through the entry face, on the line
    corridor.check_segment([0.1, 0.2, 0.36], [0.1, 0.2, 0.31])  # partial retraction
    corridor.check_segment([0.1, 0.20005, 0.32], [0.1, 0.2, 0.33])  # 0.05 mm off: within 0.1 mm
    corridor.check_segment([0.0, 0.0, 0.1], [0.3, 0.1, 0.2])  # free space before the plate: anything goes


@pytest.mark.parametrize(
    "start, end",
    [
        ([0.1, 0.2, 0.32], [0.101, 0.2, 0.32]),  # jog sideways while inserted
        ([0.1, 0.2, 0.32], [0.1, 0.2005, 0.34]),  # diagonal: 0.5 mm off the line at the end
        ([0.105, 0.2, 0.29], [0.1, 0.2, 0.33]),  # entering from off the axis
        ([0.1, 0.2, 0.33], [0.09, 0.2, 0.29]),  # leaving sideways
    ],
)
def test_lateral_motion_inside_is_refused(corridor, start, end):
    with pytest.raises(NeedleError) as err:
        corridor.check_segment(start, end)
    assert err.value.code == "lateral_motion_inserted"
    assert "mm off the needle axis" in str(err.value)


def test_turning_the_needle_inside_is_refused(corridor):
    tilted = (Rotation.from_rotvec(corridor.rotvec) * Rotation.from_euler("x", 1.0, degrees=True)).as_rotvec()
    with pytest.raises(NeedleError) as err:
        corridor.check_segment([0.1, 0.2, 0.32], [0.1, 0.2, 0.33], corridor.rotvec, tilted)
    assert err.value.code == "lateral_motion_inserted" and "deg" in str(err.value)
    corridor.check_segment([0.1, 0.2, 0.2], [0.1, 0.2, 0.25], corridor.rotvec, tilted)  # outside: fine


def test_check_sequence_catches_a_tampered_step():
    seq = plan_sequence(_target(), TEMPLATE, ARM)
    insert = seq.step(StepKind.INSERT)
    bad = type(insert)(insert.kind, insert.start_m, insert.end_m + np.array([0.001, 0.0, 0.0]), insert.rotvec)
    tampered = type(seq)(seq.target_name, seq.target_m, seq.standoff_m, seq.corridor, (seq.steps[0], bad))
    with pytest.raises(NeedleError):
        check_sequence(tampered)
    check_sequence(seq)


def test_shifted_corridor_follows_breathing(corridor):
    shift = np.array([0.002, -0.001, 0.0])
    moved = corridor.shifted(shift)
    moved.check_segment(np.array([0.1, 0.2, 0.32]) + shift, np.array([0.1, 0.2, 0.34]) + shift)
    with pytest.raises(NeedleError):
        corridor.check_segment(np.array([0.1, 0.2, 0.32]) + shift, np.array([0.1, 0.2, 0.34]) + shift)


def test_non_finite_segment_refused(corridor):
    with pytest.raises(NeedleError) as err:
        corridor.check_segment([0.1, np.nan, 0.3], [0.1, 0.2, 0.3])
    assert err.value.code == "not_finite"
