"""`rtctl ar`: serve the AR scene on Zenoh (seed/ar/scene) and the browser view on localhost.

Organs come from an `rtctl images` output directory (--scene-dir) or, by
default, from the phantom run through the imaging pipeline; the needle paths
from the plan file of [perception.ar] plan.  Open the printed URL in a browser:
it shows the organs, the template, the paths and targets, and live the selected
target (seed/plan/active), the needle/TCP (seed/robot/state) and the safety
state (seed/safety/state).

  rtctl images phantom --out out/ && rtctl ar --scene-dir out/
  rtctl ar --listen tcp/127.0.0.1:7447        # other nodes connect here
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument(
        "--scene-dir", metavar="DIR", help="output directory of `rtctl images` (default: phantom)"
    )
    parser.add_argument("--plan", metavar="FILE", help="plan TOML (default: [perception.ar] plan)")
    parser.add_argument("--port", type=int, help="HTTP/WebSocket port (default: [perception.ar] http_port)")
    parser.add_argument("--config", metavar="FILE", help="TOML override of config/default.toml")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="Zenoh connect endpoint (repeatable)"
    )
    parser.add_argument(
        "--credentials", metavar="FILE", help="credentials file (default [bus.access]); logs in as headset"
    )


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from perception.ar.bridge import ArBridge
    from perception.ar.scene import SceneError, ScenePublisher, scene_from_config
    from perception.imaging.io import ImageError
    from rtctl.bus import Keys
    from rtctl.config import ConfigError, load_config
    from rtctl.plan import PlanError
    from safety.access import AccessError, credentials_for, open_session
    from safety.machine import Role

    overrides: dict = {}
    if args.scene_dir:
        overrides["scene_dir"] = args.scene_dir
    if args.plan:
        overrides["plan"] = args.plan
    if args.port is not None:
        overrides["http_port"] = args.port
    try:
        cfg = load_config(args.config, overrides={"perception": {"ar": overrides}} if overrides else None)
        sys.stdout.write("building the scene ...\n")
        sys.stdout.flush()
        doc = scene_from_config(cfg)
        # the headset user may serve the AR scene and read everything, nothing else (safety.access)
        creds = credentials_for(cfg, args.credentials)
        if creds is not None and creds.headset is None:
            raise AccessError(
                f"{cfg.bus.access.credentials_file} has no [headset] user for the AR bridge; "
                "make a new file with `rtctl credentials --force` and copy it to every host"
            )
    except (ConfigError, SceneError, PlanError, ImageError, ValueError, AccessError) as exc:
        sys.stderr.write(f"rtctl ar: {exc}\n")
        return 2
    ar = cfg.perception.ar
    keys = Keys(cfg.bus.key_prefix)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(
        cfg.bus,
        Role.OPERATOR,  # only its liveliness keys would follow the role; the login is the headset user's
        creds,
        enforce=False,
        listen=args.listen,
        connect=args.connect,
        user=creds.headset if creds is not None else None,
    )
    with session:
        publisher = ScenePublisher(session, keys, doc)
        bridge = ArBridge(session, keys, ar.host, ar.http_port, ar.robot_state_forward_hz)
        try:
            bridge.start()
        except RuntimeError as exc:
            publisher.close()
            sys.stderr.write(f"rtctl ar: {exc}\n")
            return 1
        n_meshes, n_paths = len(doc["meshes"]), len(doc["paths"])
        sys.stdout.write(f"AR scene on {keys.ar_scene}: {n_meshes} meshes, {n_paths} paths\n")
        sys.stdout.write(f"browser view: {bridge.url}  (Ctrl-C to stop)\n")
        sys.stdout.flush()
        stop.wait()
        bridge.stop()
        publisher.close()
    return 0
