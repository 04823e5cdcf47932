"""Template geometry, plan-file validation and target resolution."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import CONFIG_DIR, load_config
from rtctl.protocol.language import Command, CommandKind, CommandLanguage
from rtctl.protocol.plan import Plan, PlanError, Template, TemplateSettings, load_plan

DEMO_PLAN = CONFIG_DIR / "plans" / "demo_plan.toml"
GEOM_ATOL_MM = 1e-9


def _plan(paths, **template):
    return Plan.from_dict({"name": "t", "paths": paths}, Template(TemplateSettings(**template)))


def test_hole_grid_follows_pitch_and_plate_pose():
    settings = TemplateSettings(
        origin_mm=[10.0, -20.0, 5.0],
        column_direction=[0.0, 1.0, 0.0],
        row_direction=[0.0, 0.0, -2.0],  # not unit: normalised
        needle_direction=[-1.0, 0.0, 0.0],
        hole_pitch_mm=5.0,
    )
    template = Template(settings)
    np.testing.assert_allclose(template.hole("A", "A").entry_mm, [10.0, -20.0, 5.0], atol=GEOM_ATOL_MM)
    # column C = 2 pitches along +y, row D = 3 pitches along -z
    np.testing.assert_allclose(template.hole("C", "D").entry_mm, [10.0, -10.0, -10.0], atol=GEOM_ATOL_MM)
    np.testing.assert_allclose(template.needle_axis, [-1.0, 0.0, 0.0])
    assert len(template.holes()) == 13 * 13
    assert template.hole_named("cd").name == "CD"
    with pytest.raises(PlanError) as err:
        template.hole("N", "A")  # 13 columns: A..M
    assert err.value.code == "hole_not_on_template"
    with pytest.raises(PlanError) as err:
        template.hole_named("A1")
    assert err.value.code == "bad_hole_name"


def test_demo_plan_loads_and_every_target_command_resolves():
    config = load_config()
    plan = load_plan(DEMO_PLAN, config.template)
    language = CommandLanguage.from_config(config)
    assert len(plan.targets()) > 10
    for target in plan.targets():
        command = language.parse(target.name)
        resolved = plan.resolve(command)
        assert resolved.name == target.name
        # the target lies on the hole's needle line at its planned depth
        offset = resolved.point_mm - resolved.entry_mm
        np.testing.assert_allclose(offset, resolved.depth_mm * resolved.axis, atol=GEOM_ATOL_MM)
        assert resolved.depth_mm > config.template.thickness_mm


def test_resolve_fg2_gives_point_and_axis():
    plan = _plan([{"hole": "FG", "depths_mm": [50.0, 57.5]}])
    target = plan.resolve(Command(CommandKind.TARGET, column="F", row="G", depth=2))
    # F = column index 5, G = row index 6, pitch 5 mm, needle +z from the origin plate
    np.testing.assert_allclose(target.point_mm, [25.0, 30.0, 57.5], atol=GEOM_ATOL_MM)
    np.testing.assert_allclose(target.axis, [0.0, 0.0, 1.0])
    assert target.name == "FG2" and target.depth_index == 2


@pytest.mark.parametrize(
    "command, code",
    [
        (Command(CommandKind.TARGET, column="A", row="A", depth=1), "no_path_at_hole"),
        (Command(CommandKind.TARGET, column="F", row="G", depth=3), "depth_not_planned"),
        (Command(CommandKind.TARGET, column="Z", row="A", depth=1), "hole_not_on_template"),
        (Command(CommandKind.GO), "not_a_target"),
    ],
)
def test_unknown_hole_or_depth_refused_with_reason(command, code):
    plan = _plan([{"hole": "FG", "depths_mm": [50.0, 57.5]}])
    with pytest.raises(PlanError) as err:
        plan.resolve(command)
    assert err.value.code == code
    assert len(str(err.value)) > 10


@pytest.mark.parametrize(
    "paths, fragment",
    [
        ([{"hole": "ZZ", "depths_mm": [50.0]}], "not on the template"),
        ([{"hole": "AB", "depths_mm": [50.0]}, {"hole": "ab", "depths_mm": [60.0]}], "planned twice"),
        ([{"hole": "AB", "depths_mm": [60.0, 50.0]}], "must increase"),
        ([{"hole": "AB", "depths_mm": [10.0, 50.0]}], "inside the 20.0 mm plate"),
        ([{"hole": "AB", "depths_mm": [50.0, 300.0]}], "max_target_depth_mm"),
        ([{"hole": "AB", "depths_mm": [30.0 + 5 * i for i in range(10)]}], "1..9"),
        ([{"hole": "AB", "depths_mm": [float("nan")]}], "finite"),
        ([{"hole": "A", "depths_mm": [50.0]}], "pattern"),
        ([{"hole": "AB", "depths_mm": [50.0], "deepth": 1}], "Extra inputs"),
        ([], "at least 1"),
    ],
)
def test_invalid_plans_refused_naming_the_problem(paths, fragment):
    with pytest.raises(PlanError) as err:
        _plan(paths)
    assert err.value.code == "invalid_plan"
    assert fragment in str(err.value)


def test_plan_file_errors(tmp_path):
    template = Template(TemplateSettings())
    with pytest.raises(PlanError) as err:
        Plan.load(tmp_path / "missing.toml", template)
    assert err.value.code == "plan_not_found"
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[[paths]\n")
    with pytest.raises(PlanError) as err:
        Plan.load(bad, template)
    assert err.value.code == "invalid_plan" and "TOML" in str(err.value)


def test_template_settings_refuse_non_perpendicular_needle():
    from rtctl.config import ConfigError

    with pytest.raises(ConfigError) as err:
        load_config(overrides={"template": {"needle_direction": [0.0, 0.1, 1.0]}})
    assert "perpendicular" in str(err.value)
    with pytest.raises(ConfigError):
        load_config(overrides={"template": {"origin_mm": [0.0, float("nan"), 0.0]}})
