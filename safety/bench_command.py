"""`rtctl bench command`: Zenoh put of go (other process) -> first servoL towards the goal.

Same trials as `rtctl bench stop` (:mod:`safety.bench_stop`); this reports the go half.
"""

from __future__ import annotations

import argparse

from safety.bench_stop import add_arguments as _add_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from safety.bench_stop import measure, report

    return report("command", measure(args.trials, args.config, args.flood_s), args.json)
