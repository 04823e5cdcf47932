"""The config loader: defaults, override files, and bad values refused with key, value and range."""

from __future__ import annotations

import re
import tomllib

import pytest

from rtctl.config import DEFAULT_CONFIG, SHIPPED_CONFIGS, Config, ConfigError, load_config


def _error(overrides=None, file=None) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(file, overrides=overrides)
    return str(info.value)


def test_default_file_loads_and_matches_the_models():
    cfg = load_config()
    assert isinstance(cfg, Config)
    assert cfg.loop.rate_hz == 500.0
    assert cfg.arm.rtde_port == 30004 and cfg.arm.dashboard_port == 29999
    assert cfg.simulator.script_port == 30003
    assert 0.03 <= cfg.servo.lookahead_s <= 0.2


# (section, key, bad value, text of the allowed range that must be named)
BAD_VALUES = [
    ("loop", "rate_hz", 1000.0, "<= 500.0"),
    ("loop", "rate_hz", 5.0, ">= 10.0"),
    ("loop", "max_consecutive_overruns", 0, ">= 1"),
    ("loop", "max_state_age_s", 5.0, "<= 2.0"),
    ("limits", "max_speed_m_s", 0.0, "> 0.0"),
    ("limits", "max_accel_m_s2", 50.0, "<= 10.0"),
    ("limits", "max_jerk_m_s3", -1.0, "> 0.0"),
    ("limits", "max_rot_speed_rad_s", 4.0, "<= 3.14"),
    ("servo", "lookahead_s", 0.5, "<= 0.2"),
    ("servo", "lookahead_s", 0.01, ">= 0.03"),
    ("servo", "gain", 50.0, ">= 100.0"),
    ("workspace", "z_max_m", 2.0, "<= 1.2"),
    ("stop", "deceleration_m_s2", 20.0, "<= 10.0"),
    ("simulator", "output_rate_hz", 1000.0, "<= 500.0"),
    ("simulator", "unlock_delay_s", -1.0, ">= 0.0"),
    ("simulator", "max_tcp_speed_m_s", 0.0, "> 0.0"),
    ("arm", "rtde_port", 70000, "<= 65535"),
    ("arm", "watchdog_min_frequency_hz", 0.5, ">= 1.0"),
]


@pytest.mark.parametrize(
    "section,key,value,bound", BAD_VALUES, ids=[f"{s}.{k}={v}" for s, k, v, _ in BAD_VALUES]
)
def test_out_of_range_value_names_key_value_and_range(section, key, value, bound):
    msg = _error({section: {key: value}})
    line = next(ln for ln in msg.splitlines() if f"{section}.{key}" in ln)
    assert f"{section}.{key} = {value!r}" in line
    assert bound in line
    assert "allowed" in line


def test_every_bad_value_is_reported_at_once():
    msg = _error({"servo": {"lookahead_s": 0.5, "gain": 50.0}, "loop": {"rate_hz": 1e4}})
    for key in ("servo.lookahead_s", "servo.gain", "loop.rate_hz"):
        assert key in msg


def test_wrong_type_names_key_and_value():
    msg = _error({"loop": {"rate_hz": "fast"}})
    assert "loop.rate_hz = 'fast'" in msg
    assert "valid number" in msg


@pytest.mark.parametrize(
    "overrides,key",
    [
        ({"loop": {"rate_hzz": 500.0}}, "loop.rate_hzz"),
        ({"limits": {"max_speed": 0.1}}, "limits.max_speed"),
        ({"nosuchsection": {"a": 1}}, "nosuchsection"),
    ],
)
def test_unknown_keys_are_refused(overrides, key):
    msg = _error(overrides)
    assert f"{key}: unknown key" in msg


def test_workspace_box_must_be_ordered():
    msg = _error({"workspace": {"x_min_m": 0.5, "x_max_m": 0.1}})
    assert "x_min_m (0.5) must be below x_max_m (0.1)" in msg


def test_home_joints_must_be_finite():
    msg = _error({"simulator": {"home_q_rad": [float("nan")] * 6}})
    assert "home_q_rad" in msg and "finite" in msg
    msg = _error({"simulator": {"home_q_rad": [0.0] * 5}})
    assert "simulator.home_q_rad" in msg


def test_override_file_changes_only_the_keys_it_names(tmp_path):
    f = tmp_path / "o.toml"
    f.write_text("[limits]\nmax_speed_m_s = 0.05\n\n[servo]\ngain = 500.0\n")
    base = load_config()
    cfg = load_config(f)
    assert cfg.limits.max_speed_m_s == 0.05
    assert cfg.servo.gain == 500.0
    # untouched keys of the same sections keep the shipped values
    assert cfg.limits.max_accel_m_s2 == base.limits.max_accel_m_s2
    assert cfg.servo.lookahead_s == base.servo.lookahead_s
    assert cfg.loop == base.loop


def test_dict_overrides_apply_on_top_of_the_file(tmp_path):
    f = tmp_path / "o.toml"
    f.write_text("[limits]\nmax_speed_m_s = 0.05\n")
    cfg = load_config(f, overrides={"limits": {"max_speed_m_s": 0.07}})
    assert cfg.limits.max_speed_m_s == 0.07


def test_bad_value_in_override_file_names_the_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[servo]\nlookahead_s = 0.9\n")
    msg = _error(file=f)
    assert str(f) in msg
    assert "servo.lookahead_s = 0.9" in msg and "<= 0.2" in msg


def test_malformed_toml_is_refused_with_path(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[loop\nrate_hz = 500\n")
    msg = _error(file=f)
    assert "is not valid TOML" in msg and str(f) in msg


def test_missing_override_file_is_named(tmp_path):
    msg = _error(file=tmp_path / "absent.toml")
    assert "config file not found" in msg and "absent.toml" in msg


def test_assignment_is_validated_too():
    cfg = load_config()
    with pytest.raises(ValueError, match="rate_hz"):
        cfg.loop.rate_hz = 1e6
    assert cfg.loop.rate_hz == 500.0  # a refused assignment changes nothing


def test_every_shipped_number_has_a_unit_in_its_name():
    """Keys of the motion core's sections carry a unit suffix (or are counts / names / flags)."""
    units = re.compile(r"_(hz|s|us|m|mm|m_s|m_s2|m_s3|rad|rad_s|rad_s2|rad_s3|1_s)$")
    unitless = {
        "dashboard_port",
        "rtde_port",
        "script_port",
        "gain",
        "max_consecutive_overruns",
        "cpu_affinity",
        "realtime_priority",
        "deposit_digital_output",
        "upper_range_registers",
        "pin_service_threads",
        "host",
        "controller_version",
        "serial_number",
    }
    cfg = load_config()
    for section in ("arm", "simulator", "loop", "limits", "servo", "workspace", "stop"):
        for key in getattr(cfg, section).model_dump():
            assert key in unitless or units.search(key), f"[{section}] {key} has no unit in its name"
    assert DEFAULT_CONFIG.exists()


def _leaf_keys(table: dict, prefix: tuple = ()) -> set[tuple]:
    keys = set()
    for k, v in table.items():
        if isinstance(v, dict) and v:
            keys |= _leaf_keys(v, (*prefix, k))
        else:  # a value, or an empty table value such as label_structures = {}
            keys.add((*prefix, k))
    return keys


def test_shipped_files_hold_disjoint_keys_so_their_order_decides_no_value():
    files = {p.name: _leaf_keys(tomllib.loads(p.read_text())) for p in SHIPPED_CONFIGS}
    names = list(files)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            both = {".".join(k) for k in files[a] & files[b]}
            assert not both, f"{a} and {b} both set {sorted(both)}"


def test_runtime_file_holds_no_simulator_or_training_section():
    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    assert "simulator" not in data
    assert "training" not in data["speech"]
    assert not any(k.startswith("phantom_") for k in data["perception"]["imaging"])
    assert not any(k.startswith(("sim_", "breathing_")) for k in data["perception"]["tracking"])


def test_simulator_and_training_files_reach_the_config():
    """Keys only the split files hold are loaded (a missing layer would leave the model's default)."""
    for path in SHIPPED_CONFIGS[1:]:
        assert path.exists(), path
    cfg = load_config()
    assert cfg.simulator.cpu_affinity == 0 and cfg.simulator.realtime_priority == 70
    assert cfg.perception.tracking.breathing_amplitude_mm == 4.0
    assert cfg.speech.training.recognizer_steps == 8500


def test_override_file_sets_a_simulator_and_a_training_key(tmp_path):
    f = tmp_path / "o.toml"
    f.write_text("[simulator]\nunlock_delay_s = 1.0\n\n[speech.training.real]\nsteps = 10\n")
    cfg = load_config(f)
    assert cfg.simulator.unlock_delay_s == 1.0 and cfg.speech.training.real.steps == 10
    assert cfg.simulator.rtde_port == load_config().simulator.rtde_port


@pytest.mark.parametrize("path", SHIPPED_CONFIGS, ids=lambda p: p.name)
def test_shipped_lines_fit_and_every_key_has_its_comment(path):
    """Lines of at most 110 columns; every key (a multi-line array: its last line) has a comment."""
    lines = path.read_text().splitlines()
    assert all(len(ln) <= 110 for ln in lines), [i + 1 for i, ln in enumerate(lines) if len(ln) > 110]
    entry, depth, start = "", 0, 0
    for number, line in enumerate(lines, 1):
        code = line.split("#", 1)[0]
        if depth == 0:
            if not re.match(r"^[A-Za-z_][A-Za-z0-9_]* *=", line):
                continue
            entry, start = "", number
        entry += line + "\n"
        depth += code.count("[") - code.count("]")
        if depth == 0:
            assert "#" in entry, f"{path.name}:{start}: key without a comment"


EXAMPLE_CONFIGS = sorted((DEFAULT_CONFIG.parent / "examples").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLE_CONFIGS, ids=lambda p: p.name)
def test_every_example_override_loads(path):
    """The files README and NOTES tell engineers to load over the shipped ones validate as they are."""
    load_config(path)
