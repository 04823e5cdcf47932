"""The command line: the help lists every subcommand without importing it; each subcommand still parses."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rtctl.bench import BENCHMARKS
from rtctl.cli.__main__ import COMMANDS, build_parser, selected_command

PARSER = "from rtctl.cli.__main__ import build_parser\n"
HEAVY_PREFIXES = ("scipy", "torch", "SimpleITK", "zenoh", "cv2", "rtde_control", "speech", "perception")


def _modules_after(code: str) -> list[str]:
    """Run ``code`` in a fresh interpreter and return the names in its sys.modules."""
    out = subprocess.run(
        [sys.executable, "-c", f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_top_level_help_imports_no_command_module():
    loaded = _modules_after(PARSER + "build_parser()")
    heavy = [m for m in loaded if m.split(".")[0] in HEAVY_PREFIXES]
    assert heavy == [], f"building the top-level parser imported {heavy[:10]}"


def test_bench_help_imports_no_benchmark_module():
    loaded = _modules_after(PARSER + "build_parser('bench', ['--help'])")
    benchmarks = sorted({module for module, _ in BENCHMARKS.values()} & set(loaded))
    assert benchmarks == []


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_builds_its_arguments(name):
    parser = build_parser(name, [])
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([name, "--help"])
    assert exc.value.code == 0


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_every_benchmark_builds_its_arguments(name, capsys):
    parser = build_parser("bench", [name, "--help"])
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["bench", name, "--help"])
    assert exc.value.code == 0
    assert "--json" in capsys.readouterr().out


def test_selected_command_skips_options_and_ignores_unknown_words():
    assert selected_command(["-v", "bench", "loop"]) == "bench"
    assert selected_command(["--help"]) is None
    assert selected_command(["nosuch", "x"]) is None


def test_recognize_help_imports_no_signal_processing_or_network():
    loaded = _modules_after(PARSER + "build_parser('recognize', ['--help'])")
    heavy = [m for m in loaded if m.split(".")[0] in ("scipy", "torch", "pocketsphinx")]
    assert heavy == [], f"building `rtctl recognize`'s parser imported {heavy[:10]}"
