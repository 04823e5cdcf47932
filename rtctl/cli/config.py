"""`rtctl config [--config FILE] [--section NAME]`: validate and print the effective configuration."""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--section", metavar="NAME", help="print only this section (e.g. loop)")


def run(args: argparse.Namespace) -> int:
    from rtctl.config import ConfigError, load_config

    try:
        cfg = load_config(args.config)  # Ruckig checks [limits] as part of loading
    except ConfigError as exc:
        print(f"rtctl config: {exc}", file=sys.stderr)
        return 2
    data = cfg.model_dump(mode="json")
    if args.section:
        if args.section not in data:
            print(f"rtctl config: no section {args.section!r}; sections: {', '.join(data)}", file=sys.stderr)
            return 2
        data = {args.section: data[args.section]}
    print(json.dumps(data, indent=2))
    return 0
