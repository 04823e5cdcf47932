"""`rtctl bench command`: Zenoh put of go (other process) -> first servoL towards the goal.

Same trials as `rtctl bench stop` (:mod:`rtctl.bench.stop`); this reports the go half.
"""

from __future__ import annotations

import argparse

from rtctl.bench.stop import add_arguments as _add_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from rtctl.bench.stop import measured_or_stopped, report

    data = measured_or_stopped("command", args)
    return 1 if data is None else report("command", data, args.json)
