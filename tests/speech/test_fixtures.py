"""`rtctl recognize` on the committed WAV fixtures (tests/speech/fixtures, made by make_fixtures.py):
real synthesised speech and robot noise that needs no espeak-ng on the test machine."""

import argparse
import json
from pathlib import Path

import pytest

from rtctl.cli import recognize as recognize_cli

FIXTURES = Path(__file__).parent / "fixtures"


def _recognize(name, capsys, engine=None):
    ns = argparse.Namespace(wav=str(FIXTURES / name), json=True, front_end=None, engine=engine, config=None)
    status = recognize_cli.run(ns)
    return status, capsys.readouterr().out


@pytest.mark.parametrize(
    "name, command",
    [
        ("cm9_clean.wav", "CM9"),
        ("fg2_10db.wav", "FG2"),  # robot noise at 10 dB
        ("confirm_20db.wav", "go"),  # "confirm" is the written command go
        ("bd4_stereo_22k.wav", "BD4"),  # stereo 22.05 kHz: averaged and resampled to 16 kHz mono
    ],
)
def test_committed_commands_are_recognised(name, command, capsys):
    status, out = _recognize(name, capsys)
    result = json.loads(out)
    assert status == 0 and result["command"] == command and result["confidence"] >= 0.7, result


@pytest.mark.parametrize(
    "name, command",
    [
        ("cm9_clean.wav", "CM9"),
        ("fg2_10db.wav", "FG2"),
        # espeak-ng's "stop" in robot noise at 5 dB: the synthetic-voice engine hears it, the default
        # (trained on real speakers) does not (P(stop) below its threshold); on real speakers in robot
        # noise the default hears stop far more often (speech/NOTES.md)
        ("stop_5db.wav", "stop"),
        ("confirm_20db.wav", "go"),
    ],
)
def test_committed_commands_are_recognised_by_the_synthetic_voice_engine(name, command, capsys):
    status, out = _recognize(name, capsys, engine="neural")
    result = json.loads(out)
    assert status == 0 and result["command"] == command and result["confidence"] >= 0.7, result


@pytest.mark.parametrize("name", ["oog_clean.wav", "noise_only.wav"])
def test_committed_non_commands_are_rejected(name, capsys):
    status, out = _recognize(name, capsys)
    result = json.loads(out)
    assert status == 1 and result["command"] is None and result["reason"] != "accepted", result


def test_committed_truncated_file_is_a_named_error(capsys):
    status, out = _recognize("truncated.wav", capsys)
    assert status == 2 and "truncated.wav" in out and "truncated WAV file" in out
