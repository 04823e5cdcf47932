"""`rtctl bench ar`: from a published selection (seed/plan/active) to the browser view showing it.

A scene publisher, the bridge and headless Chromium run on this machine; a
second Zenoh peer publishes selections.  The page reports, for every
selection, the wall-clock time at which it had drawn it (its pixels read
back: a sync point) and the time at which the browser had handed its next frame
to the compositor (a task queued from the next animation-frame callback);
latency = that time - the selection's ``time_s`` (one clock, one machine).
Baselines in the same process and with the same peers: Zenoh put -> Python
subscriber, and Zenoh put -> bridge -> a Python WebSocket client.
Target: <= 50 ms p95 (the paper's AR system took 0.25 s).

``--xr``: the page runs its immersive-ar mode in the vendored IWER emulator
(a Meta Quest 3 profile, mono); each selection is acknowledged after the XR
frame that drew it, with the selected target's pixel read back from that
frame (a sync point, and the proof that the frame shows it): latency =
that time - ``time_s``.  The XR frame rate over the run is reported too.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--selections", type=int, default=200, help="selections published (default 200)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="selection rate (default 10 Hz)")
    parser.add_argument("--warmup", type=int, default=10, help="selections not counted (default 10)")
    parser.add_argument("--config", metavar="FILE", help="TOML override of config/default.toml")
    parser.add_argument("--screenshot", metavar="PNG", help="save the view at the end")
    parser.add_argument("--xr", action="store_true", help="immersive-ar mode in the IWER headset emulator")
    parser.add_argument(
        "--window", default="1280x800", metavar="WxH", help="browser window, px (the emulator's framebuffer)"
    )
    parser.add_argument(
        "--chromium-flag",
        action="append",
        default=[],
        metavar="FLAG",
        help="extra chromium flag (repeatable), e.g. --chromium-flag=--disable-gpu-vsync",
    )


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(args: argparse.Namespace) -> int:
    import json
    import platform
    import threading
    import time

    import zenoh

    from perception.ar.bridge import ArBridge
    from perception.ar.browser import HeadlessChromium
    from perception.ar.scene import ScenePublisher, scene_from_config
    from rtctl.bus import Keys, zenoh_config
    from rtctl.config import CONFIG_DIR, load_config
    from rtctl.messages import PlanActiveMessage, encode
    from rtctl.plan import Plan, Template
    from rtctl.report import print_table, summarize, write_json

    cfg = load_config(args.config)
    t = time.perf_counter()
    doc = scene_from_config(cfg)
    scene_build_s = time.perf_counter() - t
    scene_bytes = len(json.dumps(doc))
    template = Template(cfg.template)
    plan = Plan.load(CONFIG_DIR.parent / cfg.perception.ar.plan, template) if cfg.perception.ar.plan else None
    targets = plan.targets() if plan else []
    if not targets:
        sys.stdout.write("rtctl bench ar: the configured plan has no targets to select\n")
        return 2

    keys = Keys(cfg.bus.key_prefix)
    ep = f"tcp/127.0.0.1:{_free_port()}"
    period = 1.0 / args.rate_hz
    acks: dict[float, tuple[float, float]] = {}
    ack_event = threading.Event()

    def on_ack(a: dict) -> None:
        if args.xr and a.get("mode") != "xr":
            return  # drawn by the desktop path before the session began
        if a.get("topic") == "plan_active" and isinstance(a.get("time_s"), (int, float)):
            acks[float(a["time_s"])] = (
                float(a["shown_s"]),
                float(a.get("frame_s", "nan")),
                float(a.get("received_s", "nan")),
            )
            ack_event.set()

    def selection(k: int) -> PlanActiveMessage:
        tg = targets[k % len(targets)]
        return PlanActiveMessage(
            time_s=time.time(),
            hole=tg.hole.name,
            depth_index=tg.depth_index,
            target_mm=tg.point_mm.tolist(),
            needle_axis=tg.axis.tolist(),
        )

    results: dict = {}
    with (
        zenoh.open(zenoh_config(cfg.bus, listen=[ep])) as s1,
        zenoh.open(zenoh_config(cfg.bus, connect=[ep])) as s2,
    ):
        pub = ScenePublisher(s1, keys, doc)
        # baseline 1: Zenoh put -> subscriber on the bridge's peer
        zlat: list[float] = []
        got = threading.Event()

        def on_z(sample) -> None:
            zlat.append(time.time() - json.loads(bytes(sample.payload.to_bytes()))["time_s"])
            got.set()

        zsub = s1.declare_subscriber(keys.plan_active, on_z)
        while not got.wait(0.05):  # until the subscription has reached the publishing peer
            s2.put(keys.plan_active, encode(selection(0)))
        zlat.clear()
        for k in range(args.selections):
            got.clear()
            s2.put(keys.plan_active, encode(selection(k)))
            got.wait(1.0)
            time.sleep(period)  # pacing of the publisher, not synchronisation
        zsub.undeclare()

        bridge = ArBridge(
            s1, keys, cfg.perception.ar.host, 0, cfg.perception.ar.robot_state_forward_hz, on_ack=on_ack
        )
        bridge.start()
        try:
            # baseline 2: Zenoh -> bridge -> Python WebSocket client
            from websockets.sync.client import connect

            wlat: list[float] = []
            with connect(f"ws://127.0.0.1:{bridge.port}/ws", open_timeout=10, max_size=None) as ws:
                json.loads(ws.recv(timeout=30))  # the scene
                warm = False
                while not warm:
                    s2.put(keys.plan_active, encode(selection(0)))
                    try:
                        warm = json.loads(ws.recv(timeout=0.1))["topic"] == "plan_active"
                    except TimeoutError:
                        pass
                for k in range(args.selections):
                    s2.put(keys.plan_active, encode(sel := selection(k)))
                    while True:
                        env = json.loads(ws.recv(timeout=5))
                        if env["topic"] == "plan_active" and env["data"]["time_s"] == sel.time_s:
                            wlat.append(time.time() - sel.time_s)
                            break
                    time.sleep(period)

            # the browser
            t = time.perf_counter()
            url = bridge.url + ("?xr=emulate" if args.xr else "")
            try:
                width, height = (int(v) for v in args.window.lower().split("x"))
            except ValueError:
                sys.stdout.write(f"rtctl bench ar: --window must be WxH in pixels, got {args.window!r}\n")
                return 2
            with HeadlessChromium(url, width=width, height=height, extra_flags=args.chromium_flag) as browser:
                browser.wait_for("window.arState && window.arState.sceneLoaded", 120.0)
                page_load_s = time.perf_counter() - t
                if args.xr:
                    browser.wait_for("window.arState.xr && window.arState.xr.supported", 60.0)
                    browser.call(
                        "Runtime.evaluate",
                        {"expression": "window.arXr.enter()", "awaitPromise": True, "userGesture": True},
                        timeout_s=60.0,
                    )
                    browser.wait_for("window.arState.xr.active && window.arState.xr.frames >= 3", 60.0)
                    xr_frames0, xr_t0 = browser.evaluate("window.arState.xr.frames"), time.monotonic()
                else:
                    browser.wait_for("window.arState.frames >= 1", 60.0)
                sent: list[float] = []
                for k in range(args.warmup + args.selections):
                    ack_event.clear()
                    sel = selection(k)
                    s2.put(keys.plan_active, encode(sel))
                    if k >= args.warmup:
                        sent.append(sel.time_s)
                    ack_event.wait(1.0)
                    time.sleep(period)
                fps = browser.evaluate("window.arState.frames")
                xr_fps = None
                if args.xr:
                    xr_fps = (browser.evaluate("window.arState.xr.frames") - xr_frames0) / (
                        time.monotonic() - xr_t0
                    )
                    xr_last = browser.evaluate("window.arState.xr.lastFrame")
                if args.screenshot:
                    browser.screenshot(args.screenshot)
            deadline = time.monotonic() + 2.0
            while len([s for s in sent if s in acks]) < len(sent) and time.monotonic() < deadline:
                ack_event.wait(0.05)
            blat = [acks[s][0] - s for s in sent if s in acks]
            flat = [acks[s][1] - s for s in sent if s in acks]
            rlat = [acks[s][2] - s for s in sent if s in acks]
        finally:
            bridge.stop()
            pub.close()

    import os

    load_1min = os.getloadavg()[0]  # the machine is shared: say how busy it was
    pct = (50, 95, 99)
    z, w, b, f = summarize(zlat, pct), summarize(wlat, pct), summarize(blat, pct), summarize(flat, pct)
    rcv = summarize(rlat, pct)
    results = {
        "benchmark": "ar",
        "machine": platform.machine(),
        "note": "shared 2-core machine; software WebGL",
        "selections": args.selections,
        "rate_hz": args.rate_hz,
        "chromium_flags": args.chromium_flag,
        "window": args.window,
        "scene_build_s": scene_build_s,
        "scene_json_bytes": scene_bytes,
        "page_load_to_scene_s": page_load_s,
        "zenoh_ms": {k: v * 1000 if k != "n" else v for k, v in z.items()},
        "zenoh_websocket_ms": {k: v * 1000 if k != "n" else v for k, v in w.items()},
        "browser_shown_ms": {k: v * 1000 if k != "n" else v for k, v in b.items()},
        "browser_next_frame_ms": {k: v * 1000 if k != "n" else v for k, v in f.items()},
        "browser_received_ms": {k: v * 1000 if k != "n" else v for k, v in rcv.items()},
        "lost_acks": len(sent) - len(blat),
        "ratio_browser_over_zenoh_p50": b["p50"] / z["p50"] if z["n"] else float("nan"),
        "page_draws": fps,
        "xr": args.xr,
        "xr_frames_per_s": xr_fps,
        "xr_last_frame": xr_last if args.xr else None,
        "load_average_1min": load_1min,
    }
    rows = []
    shown = (
        [("Zenoh -> bridge -> headset (IWER): XR frame drawn (pixels read back)", b)]
        if args.xr
        else [
            ("Zenoh -> bridge -> browser: drawn (pixels read back)", b),
            ("... -> browser: next frame to compositor", f),
        ]
    )
    received = ("Zenoh -> bridge -> page's WebSocket handler", rcv)
    for name, s in (
        ("Zenoh put -> subscriber", z),
        ("Zenoh -> bridge -> WebSocket client", w),
        received,
        *shown,
    ):
        rows.append([name, s["n"], s["p50"] * 1000, s["p95"] * 1000, s["p99"] * 1000, s["max"] * 1000])
    print_table(
        f"published selection -> shown (ms), {args.selections} at {args.rate_hz:g} Hz, shared 2-core machine",
        ["path", "n", "p50 ms", "p95 ms", "p99 ms", "max ms"],
        rows,
    )
    print_table(
        "context",
        ["quantity", "value"],
        [
            [
                f"target: {'XR frame' if args.xr else 'browser'} p95 <= 50 ms (drawn)",
                "met" if b["p95"] * 1000 <= 50 else "NOT met",
            ],
            *(
                [["XR frames per s during the run", xr_fps]]
                if args.xr
                else [
                    [
                        "target: browser p95 <= 50 ms (next frame)",
                        "met" if f["p95"] * 1000 <= 50 else "NOT met",
                    ]
                ]
            ),
            ["paper's AR system", "250 ms"],
            ["browser / Zenoh p50 ratio", results["ratio_browser_over_zenoh_p50"]],
            ["lost acks", results["lost_acks"]],
            ["scene build s (phantom -> meshes -> JSON)", scene_build_s],
            ["scene JSON MB", scene_bytes / 1e6],
            ["page load -> scene shown s", page_load_s],
            ["load average (1 min, 2 cores) at the end", load_1min],
        ],
    )
    write_json(args.json, results)
    return 0
