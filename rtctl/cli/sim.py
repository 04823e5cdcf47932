"""`rtctl sim`: run the controller simulator until interrupted (Ctrl-C / SIGTERM)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--host", help="bind address (default from [simulator], 127.0.0.1)")
    parser.add_argument("--port-offset", type=int, default=0, metavar="N",
                        help="add N to every port (ur-rtde 1.6.5 only speaks to the UR ports: to run "
                        "several simulators for it, use --host 127.0.0.2, 127.0.0.3, ... instead)")
    parser.add_argument(
        "--ready-file", metavar="FILE", help="write the bound ports as JSON here once listening"
    )


def run(args: argparse.Namespace) -> int:
    import json

    from rtctl.config import ConfigError, load_config
    from rtctl.sim.controller import ControllerSimulator

    try:
        cfg = load_config(args.config)
        if args.host:
            cfg.simulator.host = args.host
    except (ConfigError, ValueError) as exc:
        print(f"rtctl sim: {exc}", file=sys.stderr)
        return 2
    sim = ControllerSimulator(cfg.simulator, port_offset=args.port_offset)
    try:
        sim.start()
    except OSError as exc:
        print(f"rtctl sim: {exc}", file=sys.stderr)
        return 1
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    ports = {
        "host": sim.host, "dashboard": sim.dashboard_port, "rtde": sim.rtde_port, "script": sim.script_port
    }
    if args.ready_file:
        with open(args.ready_file + ".tmp", "w") as fh:
            json.dump(ports, fh)
        import os

        os.replace(args.ready_file + ".tmp", args.ready_file)  # atomic: readers never see half a file
    print(f"rtctl sim: UR e-series controller simulator listening on {json.dumps(ports)}", flush=True)
    done.wait()
    sim.stop()
    return 0
