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
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--screenshot", metavar="PNG", help="save the view at the end")
    parser.add_argument("--xr", action="store_true", help="immersive-ar mode in the IWER headset emulator")
    parser.add_argument(
        "--xr-framebuffer-scale",
        type=float,
        metavar="F",
        help="XR framebuffer scale (0 < F <= 1); default the page's (0.5 on software WebGL, else 1)",
    )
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
    import os
    import platform
    import threading
    import time

    import zenoh

    from perception.ar.bridge import ArBridge
    from perception.ar.browser import HeadlessChromium
    from perception.ar.scene import ScenePublisher, scene_from_config
    from rtctl.bench.report import print_table, summarize, write_json
    from rtctl.config import CONFIG_DIR, load_config
    from rtctl.protocol.bus import Keys, zenoh_config
    from rtctl.protocol.messages import PlanActiveMessage, encode
    from rtctl.protocol.plan import Plan, Template

    if args.xr_framebuffer_scale is not None and not 0.0 < args.xr_framebuffer_scale <= 1.0:
        sys.stdout.write(
            f"rtctl bench ar: --xr-framebuffer-scale must be in (0, 1], got {args.xr_framebuffer_scale}\n"
        )
        return 2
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
    acks: dict[tuple[str, float], dict] = {}  # (mode, selection time_s) -> the page's ack
    ack_event = threading.Event()

    def on_ack(a: dict) -> None:
        if a.get("topic") == "plan_active" and isinstance(a.get("time_s"), (int, float)):
            acks[(a.get("mode") or "desktop", float(a["time_s"]))] = a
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
            query = ["xr=emulate"] if args.xr else []
            if args.xr_framebuffer_scale is not None:
                query.append(f"xrscale={args.xr_framebuffer_scale:g}")
            url = bridge.url + ("?" + "&".join(query) if query else "")
            try:
                width, height = (int(v) for v in args.window.lower().split("x"))
            except ValueError:
                sys.stdout.write(f"rtctl bench ar: --window must be WxH in pixels, got {args.window!r}\n")
                return 2
            # a Python WebSocket client on the bridge while the browser runs: the transport baseline under the
            # same load (the browser's rasteriser shares the two cores)
            side_lat: dict[float, float] = {}
            side_stop = threading.Event()

            def side_client() -> None:
                try:
                    with connect(f"ws://127.0.0.1:{bridge.port}/ws", open_timeout=30, max_size=None) as sws:
                        while not side_stop.is_set():
                            try:
                                env = json.loads(sws.recv(timeout=0.2))
                            except TimeoutError:
                                continue
                            if env.get("topic") == "plan_active":
                                side_lat[float(env["data"]["time_s"])] = time.time() - env["data"]["time_s"]
                except Exception as exc:  # reported as n = 0 in the table
                    sys.stdout.write(f"rtctl bench ar: side WebSocket client stopped: {exc}\n")

            side = threading.Thread(target=side_client, name="bench-ar-ws", daemon=True)
            side.start()

            def measure(first_k: int) -> list[float]:
                sent: list[float] = []
                for k in range(first_k, first_k + args.warmup + args.selections):
                    ack_event.clear()
                    sel = selection(k)
                    s2.put(keys.plan_active, encode(sel))
                    if k >= first_k + args.warmup:
                        sent.append(sel.time_s)
                    ack_event.wait(1.0)
                    time.sleep(period)  # pacing of the publisher, not synchronisation
                return sent

            load_start = os.getloadavg()
            sent_by_mode: dict[str, list[float]] = {}
            with HeadlessChromium(url, width=width, height=height, extra_flags=args.chromium_flag) as browser:
                browser.wait_for("window.arState && window.arState.sceneLoaded", 120.0)
                page_load_s = time.perf_counter() - t
                browser.wait_for("window.arState.frames >= 1", 60.0)
                # the desktop view first, in the same page and run: the baseline of the XR figures
                sent_by_mode["desktop"] = measure(0)
                fps = browser.evaluate("window.arState.frames")
                xr_fps = None
                if args.xr:
                    browser.wait_for("window.arState.xr && window.arState.xr.supported", 60.0)
                    browser.call(
                        "Runtime.evaluate",
                        {"expression": "window.arXr.enter()", "awaitPromise": True, "userGesture": True},
                        timeout_s=60.0,
                    )
                    browser.wait_for("window.arState.xr.active && window.arState.xr.frames >= 3", 60.0)
                    xr_frames0, xr_t0 = browser.evaluate("window.arState.xr.frames"), time.monotonic()
                    sent_by_mode["xr"] = measure(args.warmup + args.selections)
                    xr_fps = (browser.evaluate("window.arState.xr.frames") - xr_frames0) / (
                        time.monotonic() - xr_t0
                    )
                    xr_last = browser.evaluate("window.arState.xr.lastFrame")
                    xr_framebuffer = browser.evaluate("window.arState.xr.framebuffer")
                if args.screenshot:
                    browser.screenshot(args.screenshot)
            load_end = os.getloadavg()
            every = [(m, s) for m, ss in sent_by_mode.items() for s in ss]
            deadline = time.monotonic() + 2.0
            while sum(k in acks for k in every) < len(every) and time.monotonic() < deadline:
                ack_event.wait(0.05)
            side_stop.set()
            side.join(5.0)
        finally:
            bridge.stop()
            pub.close()

    pct = (50, 95, 99)

    def ms(samples) -> dict:
        return {k: v * 1000 if k != "n" else v for k, v in summarize(samples, pct).items()}

    def hop(mode: str, a: str, b: str) -> list[float]:
        out = []
        for s_ in sent_by_mode.get(mode, []):
            ack = acks.get((mode, s_))
            if ack is not None:
                t_a = s_ if a == "time_s" else ack.get(a)
                t_b = ack.get(b)
                if isinstance(t_a, (int, float)) and isinstance(t_b, (int, float)):
                    out.append(t_b - t_a)
        return out

    main_mode = "xr" if args.xr else "desktop"
    z, w = ms(zlat), ms(wlat)
    b = ms(hop(main_mode, "time_s", "shown_s"))
    side_ms = ms([side_lat[s_] for ss in sent_by_mode.values() for s_ in ss if s_ in side_lat])
    hops = {
        "publish -> bridge callback": ms(hop(main_mode, "time_s", "bridge_s")),
        "bridge callback -> page handler": ms(hop(main_mode, "bridge_s", "received_s")),
    }
    if args.xr:
        hops["page handler -> XR frame start"] = ms(hop("xr", "received_s", "frame_start_s"))
        hops["XR frame start -> drawn (pixels read back)"] = ms(hop("xr", "frame_start_s", "shown_s"))
    else:
        hops["page handler -> drawn (pixels read back)"] = ms(hop("desktop", "received_s", "shown_s"))
    desktop = {
        "shown_ms": ms(hop("desktop", "time_s", "shown_s")),
        "next_frame_ms": ms(hop("desktop", "time_s", "frame_s")),
        "received_ms": ms(hop("desktop", "time_s", "received_s")),
    }
    lost = len(sent_by_mode.get(main_mode, [])) - b["n"]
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
        "zenoh_ms": z,
        "zenoh_websocket_ms": w,
        "zenoh_websocket_during_browser_ms": side_ms,
        "browser_shown_ms": b,
        "browser_next_frame_ms": desktop["next_frame_ms"],
        "browser_received_ms": ms(hop(main_mode, "time_s", "received_s")),
        "desktop": desktop,
        "hops_ms": hops,
        "lost_acks": lost,
        "ratio_browser_over_zenoh_p50": b["p50"] / z["p50"] if z["n"] else float("nan"),
        "page_draws": fps,
        "xr": args.xr,
        "xr_frames_per_s": xr_fps,
        "xr_last_frame": xr_last if args.xr else None,
        "xr_framebuffer_px": xr_framebuffer if args.xr else None,
        "load_average_1min": load_end[0],
        "load_average_1min_at_browser_start": load_start[0],
    }
    rows = []
    d = desktop
    shown = [
        ("Zenoh -> bridge -> desktop view: drawn (pixels read back)", d["shown_ms"]),
        ("... desktop view: next frame to compositor", d["next_frame_ms"]),
    ]
    if args.xr:
        shown.append(("Zenoh -> bridge -> headset (IWER): XR frame drawn (pixels read back)", b))
    for name, s_ in (
        ("Zenoh put -> subscriber", z),
        ("Zenoh -> bridge -> WebSocket client (before the browser)", w),
        ("Zenoh -> bridge -> WebSocket client (while the browser runs)", side_ms),
        *shown,
    ):
        rows.append([name, s_["n"], s_["p50"], s_["p95"], s_["p99"], s_["max"]])
    print_table(
        f"published selection -> shown (ms), {args.selections} at {args.rate_hz:g} Hz per view, "
        "shared 2-core machine",
        ["path", "n", "p50 ms", "p95 ms", "p99 ms", "max ms"],
        rows,
    )
    print_table(
        f"where the time goes ({'XR' if args.xr else 'desktop'} selections; one clock, one machine)",
        ["hop", "n", "p50 ms", "p95 ms", "p99 ms", "max ms"],
        [[name, s_["n"], s_["p50"], s_["p95"], s_["p99"], s_["max"]] for name, s_ in hops.items()],
    )
    print_table(
        "context",
        ["quantity", "value"],
        [
            [
                f"target: {'XR frame' if args.xr else 'browser'} p95 <= 50 ms (drawn)",
                "met" if b["p95"] <= 50 else "NOT met",
            ],
            *(
                [
                    ["XR frames per s during the run", xr_fps],
                    ["XR framebuffer px", " x ".join(map(str, xr_framebuffer or []))],
                ]
                if args.xr
                else []
            ),
            [
                "desktop view p95 drawn / next frame ms",
                f"{d['shown_ms']['p95']:.1f} / {d['next_frame_ms']['p95']:.1f}",
            ],
            ["paper's AR system", "250 ms"],
            ["browser / Zenoh p50 ratio", results["ratio_browser_over_zenoh_p50"]],
            ["lost acks", results["lost_acks"]],
            ["scene build s (phantom -> meshes -> JSON)", scene_build_s],
            ["scene JSON MB", scene_bytes / 1e6],
            ["page load -> scene shown s", page_load_s],
            [
                "load average (1 min, 2 cores) at browser start / end",
                f"{load_start[0]:.2f} / {load_end[0]:.2f}",
            ],
        ],
    )
    write_json(args.json, results)
    return 0
