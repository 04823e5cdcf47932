"""The `rtctl` command line: one entry point, subcommands found from a table.

Each subcommand lives in its own module of this package, which defines
``add_arguments(parser)`` and ``run(args) -> int``.  Only the module of the
subcommand named on the command line is imported: ``rtctl --help`` lists the
table without importing any of them (importing every module pulled in scipy,
SimpleITK and the speech front end, seconds of start-up for a help text).
Command modules still keep heavy imports (torch, ur-rtde, zenoh) inside
``run``, so ``rtctl NAME --help`` stays fast too.

A subcommand that needs optional dependencies (:data:`NEEDS`) checks for them before it runs: without
them it prints one sentence naming the extra to install and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import logging
import sys

from rtctl.protocol.extras import MissingExtra, require_extra

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("rtctl.cli.demo", "run the embedded simulator and a scripted session that shows what exists"),
    "sim": ("rtctl.cli.sim", "run the UR e-series controller simulator (dashboard, RTDE, script ports)"),
    "bench": ("rtctl.bench", "run a benchmark: prints a table, writes JSON with --json FILE"),
    "config": ("rtctl.cli.config", "validate and print the effective configuration"),
    "run": ("rtctl.cli.run", "run the control service (gateway, supervisor, control loop)"),
    "console": ("rtctl.cli.console", "interactive operator or safety console on Zenoh"),
    "send": ("rtctl.cli.send", "send one command on Zenoh as a role"),
    "audit": ("rtctl.cli.audit", "verify or show an audit log (append-only JSON lines)"),
    "credentials": ("rtctl.cli.credentials", "write fresh Zenoh credentials per role, or show the ACL"),
    "router": ("rtctl.cli.router", "Zenoh router of a several-machine deployment (passwords, per-user ACL)"),
    "register": ("rtctl.cli.register", "compute a plan-to-robot registration"),
    "images": ("rtctl.cli.images", "MRI volume -> denoise -> segment -> organ meshes"),
    "calibrate": ("rtctl.cli.calibrate", "stereo calibration (chessboard/ChArUco); --check a rig"),
    "track": ("rtctl.cli.track", "stereo marker tracking (cameras, recordings, simulated)"),
    "ar": ("rtctl.cli.ar", "AR scene on Zenoh and the browser 3D view on localhost"),
    "listen": ("rtctl.cli.listen", "speech node: audio -> denoise -> recognise -> commands on Zenoh"),
    "recognize": ("rtctl.cli.recognize", "recognise one WAV file and print the command (or the rejection)"),
    "train-denoiser": ("rtctl.cli.train", "build training data, train the denoising networks, write weights"),
}
# name -> the extras (rtctl/protocol/extras.py) it needs beyond the core; `rtctl bench` names its own
NEEDS: dict[str, tuple[str, ...]] = {
    "demo": ("camera",),  # the simulated patient's markers are rendered; without speech, commands are typed
    "images": ("imaging",),
    "calibrate": ("camera",),
    "track": ("camera",),
    "ar": ("ar",),
    "listen": ("speech",),
    "recognize": ("speech",),
    "train-denoiser": ("speech",),
}


def selected_command(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is not an option), or None."""
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def build_parser(selected: str | None = None, rest: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand listed and only ``selected``'s arguments added.

    Listing a subcommand costs nothing; adding its arguments imports its module.  A module
    whose ``add_arguments`` takes ``argv`` (``rtctl bench``: subcommands of its own) gets
    ``rest``, the words after its name, to import only the one they name.
    """
    parser = argparse.ArgumentParser(prog="rtctl", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module, _name=name)  # a command's own arguments may take `command`
        if name == selected:
            add_arguments = importlib.import_module(module).add_arguments
            if "argv" in inspect.signature(add_arguments).parameters:
                add_arguments(p, argv=rest or [])
            else:
                add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    selected = selected_command(argv)
    rest = argv[argv.index(selected) + 1 :] if selected else []
    parser = build_parser(selected, rest)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    if not args.command:
        parser.print_help()
        return 2
    try:
        require_extra(f"rtctl {args._name}", *NEEDS.get(args._name, ()))
    except MissingExtra as exc:
        print(exc, file=sys.stderr)
        return 2
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
