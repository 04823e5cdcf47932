"""`rtctl ar`: serve the AR scene on Zenoh (seed/ar/scene) and the browser view on localhost.

Organs come from an `rtctl images` output directory (--scene-dir) or, by
default, from the phantom run through the imaging pipeline; the needle paths
from the plan file of [perception.ar] plan.  Open the printed URL in a browser:
it shows the organs, the template, the paths and targets, and live the selected
target (seed/plan/active), the needle/TCP (seed/robot/state) and the safety
state (seed/safety/state).

  rtctl images phantom --out out/ && rtctl ar --scene-dir out/
  rtctl ar --listen tcp/127.0.0.1:7447        # other nodes connect here
  rtctl ar --host 0.0.0.0 --https             # a headset on the LAN: WebXR needs https
  rtctl ar --host 0.0.0.0 --cert site.pem --key site.key

On a headset, open the printed https URL and press "Enter AR (headset)": the
scene appears 0.6 m ahead; select (trigger, pinch, air tap) on a surface or
along the ray to place the anchor, thumbsticks nudge it.  ?xr=emulate runs
the vendored IWER headset emulator instead (desktop, tests).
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
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--host", help="address to serve on (default [perception.ar] host; 0.0.0.0 = LAN)")
    parser.add_argument(
        "--https", action="store_true", help="serve https/wss (self-signed unless --cert/--key)"
    )
    parser.add_argument("--cert", metavar="PEM", help="TLS certificate (chain) PEM; implies --https")
    parser.add_argument("--key", metavar="PEM", help="TLS private key PEM, with --cert")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="Zenoh connect endpoint (repeatable)"
    )
    parser.add_argument(
        "--credentials", metavar="FILE", help="credentials file (default [bus.access]); logs in as headset"
    )


def _tls(ar):
    """The TLS context of [perception.ar] (None = plain http); prints where the certificate is."""
    if not ar.https:
        return None
    from pathlib import Path

    from perception.ar.tls import TlsError, default_names, fingerprint_sha256, self_signed, server_context

    if ar.tls_cert:
        if not ar.tls_key:
            raise TlsError("a certificate needs its key: give --key (or [perception.ar] tls_key)")
        cert, key = Path(ar.tls_cert), Path(ar.tls_key)
        how = "certificate"
    else:
        names = default_names(ar.host)
        cert, key = self_signed(Path(ar.tls_dir).expanduser(), names)
        how = f"self-signed certificate for {', '.join(names)}"
    ctx = server_context(cert, key)
    sys.stdout.write(f"https: {how} {cert}\n  SHA-256 {fingerprint_sha256(cert)}\n")
    return ctx


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from perception.ar.bridge import ArBridge
    from perception.ar.scene import SceneError, ScenePublisher, scene_from_config
    from perception.ar.tls import TlsError
    from perception.imaging.io import ImageError
    from rtctl.config import ConfigError, load_config
    from rtctl.protocol.bus import AccessError, Keys, Role, open_session
    from rtctl.protocol.plan import PlanError
    from safety.access import credentials_for

    overrides: dict = {}
    if args.scene_dir:
        overrides["scene_dir"] = args.scene_dir
    if args.plan:
        overrides["plan"] = args.plan
    if args.port is not None:
        overrides["http_port"] = args.port
    if args.host:
        overrides["host"] = args.host
    if args.https or args.cert:
        overrides["https"] = True
    if args.cert:
        overrides["tls_cert"] = args.cert
    if args.key:
        overrides["tls_key"] = args.key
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
    try:
        ssl_context = _tls(ar)
    except (TlsError, OSError) as exc:
        sys.stderr.write(f"rtctl ar: {exc}\n")
        return 2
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
        bridge = ArBridge(
            session, keys, ar.host, ar.http_port, ar.robot_state_forward_hz, ssl_context=ssl_context
        )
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
