"""`rtctl run`: the control service (gateway, supervisor, control loop) until Ctrl-C or ``--seconds``."""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--plan", metavar="FILE", help="implant plan TOML (default [service] plan_file)")
    parser.add_argument("--registration", metavar="FILE",
                        help="accepted registration JSON from `rtctl register --json`")
    parser.add_argument("--credentials", metavar="FILE", help="role credentials (default [bus.access])")
    parser.add_argument(
        "--seconds", type=float, default=math.inf, help="run this long, then stop (default: until Ctrl-C)"
    )


def run(args: argparse.Namespace) -> int:
    from rtctl.arm import ArmError, abandoned_interfaces
    from rtctl.cli.session import SETUP_ERRORS, load_node
    from rtctl.service import Service
    from rtctl.targeting import Targeting

    try:
        node = load_node(args.config, args.credentials)
        cfg = node.config
        targeting = Targeting.from_files(cfg, args.plan, args.registration)
    except (*SETUP_ERRORS, ValueError, OSError) as exc:
        print(f"rtctl run: {exc}", file=sys.stderr)
        return 2
    # before anything is opened: a SIGTERM during start-up still ends in a clean shutdown (the audit log's
    # service_stop), so that the next start does not take it for a kill
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    session = node.open_service()
    service = Service(cfg, targeting, session)
    try:
        service.start()
    except ArmError as exc:
        print(f"rtctl run: {exc}", file=sys.stderr)
        service.supervision.close()
        session.close()
        return 1
    print(f"rtctl run: service up on {cfg.bus.service_endpoints}, arm {cfg.arm.host}; "
          f"plan {'loaded' if targeting.plan else 'none'}, registration "
          f"{'accepted' if targeting.registration else 'none'}", flush=True)
    done.wait(None if math.isinf(args.seconds) else args.seconds)
    service.close()
    session.close()
    if abandoned_interfaces():
        # ur-rtde aborts in the destructor of an interface whose controller vanished: end without them
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0
