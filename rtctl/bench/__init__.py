"""`rtctl bench NAME`: benchmarks are programs, not tests.

Each benchmark module defines ``add_arguments(parser)`` and ``run(args) -> int``
and reports through :mod:`rtctl.bench.report` (a printed table plus JSON with
``--json FILE``).  Heavy imports stay inside ``run``; only the module of the
benchmark named on the command line is imported to build its arguments.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from rtctl.protocol.extras import MissingExtra, require_extra

# name -> (module, one-line help)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "loop": ("rtctl.bench.loop", "500 Hz servoL loop against the simulator in another process, idle, loaded"),
    "stop": ("rtctl.bench.stop", "stop latency: Zenoh stop message -> servoStop at the arm"),
    "deploy": ("rtctl.bench.deploy", "stop latency across a Zenoh router, the hosts in network namespaces"),
    "command": ("rtctl.bench.command", "go latency: Zenoh go message -> first servoL towards the goal"),
    "refusals": (
        "rtctl.bench.refusals", "interpreter time per refused hostile message (gateway, audit, events)"
    ),
    "fuzz": ("rtctl.bench.fuzz", "hostile payloads on every command key against the running service"),
    "soak": ("rtctl.bench.soak", "random valid procedures with voice, breathing and tracking for N minutes"),
    "faults": ("rtctl.bench.faults", "fault campaign on the running system while a needle moves"),
    "registration": ("rtctl.bench.registration", "registration accuracy (FRE/TRE) of the methods"),
    "targeting": ("rtctl.bench.registration", "the same program as `bench registration`"),
    "images": ("rtctl.bench.images", "MRI phantom -> meshes, Dice, stereo calibration, triangulation"),
    "ar": ("rtctl.bench.ar", "published selection -> browser AR view latency"),
    "speech": ("rtctl.bench.voice", "voice command accuracy, rejection, latency per SNR, engine, front end"),
    "decode": ("rtctl.bench.decode", "neural decode time; phrase scoring by the CTC trie against ctc_loss"),
    "voice": ("rtctl.bench.voice", "the same program as `bench speech`"),
    "tracking": ("rtctl.bench.tracking", "recorded stereo pairs -> markers -> registration -> loop"),
}
# name -> the extras (rtctl/protocol/extras.py) it needs beyond the core
NEEDS: dict[str, tuple[str, ...]] = {
    "faults": ("camera",),  # the simulated tracking node renders its patient
    "soak": ("camera", "speech"),  # ... and a speech node selects every --voice-every'th target
    "tracking": ("camera",),
    "images": ("imaging", "camera"),
    "ar": ("ar",),
    "speech": ("speech",),
    "voice": ("speech",),
    "decode": ("speech",),
}


def add_arguments(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> None:
    """Every benchmark listed; only the one named first in ``argv`` (the words after ``bench``) imported."""
    selected = next((word for word in argv or [] if not word.startswith("-")), None)
    sub = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, (module, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--json", metavar="FILE", help="write the measured figures as JSON to FILE")
        p.set_defaults(_bench_module=module)
        if name == selected:
            importlib.import_module(module).add_arguments(p)


def run(args: argparse.Namespace) -> int:
    from rtctl.config import ConfigError

    try:
        require_extra(f"rtctl bench {args.bench}", *NEEDS.get(args.bench, ()))
    except MissingExtra as exc:
        print(exc, file=sys.stderr)
        return 2
    try:
        return int(importlib.import_module(args._bench_module).run(args) or 0)
    except ConfigError as exc:  # a bad --config is the user's input: a sentence, not a traceback
        print(f"rtctl bench {args.bench}: {exc}")
        return 2
