"""`rtctl router`: the Zenoh router of a several-machine deployment (README "Several machines").

Every node, the service included, connects here (``[bus.router]
endpoints``); the router checks each node's user/password against the
credentials file and applies the per-user ACL (``safety.access``), so a
node's role holds across hosts although the service sees only the router.
"""

from __future__ import annotations

import argparse
import math


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--credentials", metavar="FILE", help="role credentials (default [bus.access])")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="listen here (default [bus.router] listen)"
    )
    parser.add_argument(
        "--seconds", type=float, default=math.inf, help="run this long, then stop (default: until Ctrl-C)"
    )


def run(args: argparse.Namespace) -> int:
    import signal
    import sys
    import threading

    from rtctl.config import ConfigError, load_config
    from rtctl.protocol.bus import AccessError
    from rtctl.rt_threads import ZENOH_THREAD_PREFIXES, NamedThreadPromoter
    from safety.access import credentials_for, open_router, router_listen

    try:
        cfg = load_config(args.config)
        creds = credentials_for(cfg, args.credentials)
        listen = args.listen or router_listen(cfg.bus)
        if not listen:
            raise AccessError("no endpoint to listen on: set [bus.router] endpoints (or listen), or --listen")
    except (ConfigError, AccessError) as exc:
        print(f"rtctl router: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_router(cfg.bus, creds, listen=listen)
    except Exception as exc:  # zenoh's ZError: an endpoint that cannot be bound
        print(f"rtctl router: cannot open the router on {listen}: {exc}", file=sys.stderr)
        return 1
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    # every stop crosses the router: its threads ahead of normal-priority work on the router host;
    # Zenoh starts rx/tx threads as links come up, so look again while running
    promoter = NamedThreadPromoter(ZENOH_THREAD_PREFIXES, cfg.bus.realtime_priority, "zenoh")
    promoter.scan()
    access = "user/password and per-user ACL" if cfg.bus.access.enabled else "NO access control"
    print(f"rtctl router: up on {listen}, Zenoh id {cfg.bus.router.zid}, {access}", flush=True)
    deadline = None if math.isinf(args.seconds) else args.seconds
    waited = 0.0
    while not done.wait(1.0):
        promoter.scan()
        waited += 1.0
        if deadline is not None and waited >= deadline:
            break
    session.close()
    return 0
