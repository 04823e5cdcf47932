"""The immersive-ar mode in headless Chromium with the vendored IWER headset emulator.

Entering the session; the organs, plate, paths in the XR frame; a selection published on Zenoh drawn
in the next XR frames (its target's pixel read back from the frame); the needle placed through the
registration; the head-locked status (state, selection, STOP); anchor placement and nudging; leaving
the session gives the desktop view back.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytestmark = pytest.mark.integration

zenoh = pytest.importorskip("zenoh")

from perception.ar.bridge import ArBridge  # noqa: E402
from perception.ar.browser import BrowserError, HeadlessChromium, find_chromium  # noqa: E402
from perception.ar.scene import ScenePublisher, build_scene, image_to_plan  # noqa: E402
from perception.imaging.phantom import make_phantom  # noqa: E402
from perception.imaging.pipeline import process_volume  # noqa: E402
from perception.settings import ArSettings, ImagingSettings  # noqa: E402
from rtctl.config import CONFIG_DIR  # noqa: E402
from rtctl.protocol.bus import (  # noqa: E402
    BusSettings,  # noqa: E402
    Keys,
    zenoh_config,
)
from rtctl.protocol.messages import (  # noqa: E402
    PlanActiveMessage,
    RegistrationLiveMessage,
    RobotStateMessage,
    SafetyStateMessage,
    encode,
)
from rtctl.protocol.plan import Plan, Template, TemplateSettings  # noqa: E402

PAGE_TIMEOUT_S = 60.0  # chromium start and software WebGL on a loaded 2-core machine
GREEN = np.array([0x40, 0xFF, 0x70])  # the selected target's colour (app.js)
COLOUR_ATOL = 40

if find_chromium() is None:
    pytest.skip("chromium not installed", allow_module_level=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _until(browser, put, expression, timeout_s=20.0):
    """Put until the page shows it (the first puts can precede the bridge's subscription)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        put()
        try:
            return browser.wait_for(expression, timeout_s=0.5)
        except BrowserError:
            continue
    raise AssertionError(f"page never showed: {expression}")


@pytest.fixture(scope="module")
def scene_doc():
    ph = make_phantom(rows=96, columns=96, slices=24, pixel_mm=3.3, slice_mm=3.75, seed=2)
    surfaces = process_volume(ph.image, ImagingSettings(max_faces_per_structure=3000)).surfaces
    template = Template(TemplateSettings())
    plan = Plan.load(CONFIG_DIR / "plans" / "demo_plan.toml", template)
    return build_scene(surfaces, template, plan, image_to_plan(ArSettings()), None, 3000), plan


def test_xr_session_shows_scene_selection_needle_and_status(scene_doc):
    doc, plan = scene_doc
    bus, keys = BusSettings(), Keys("seed")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    acks: list = []
    with zenoh.open(zenoh_config(bus, listen=[ep])) as s1, zenoh.open(zenoh_config(bus, connect=[ep])) as s2:
        pub = ScenePublisher(s1, keys, doc)
        bridge = ArBridge(s1, keys, port=0, on_ack=acks.append)
        bridge.start()
        try:
            with HeadlessChromium(bridge.url + "?xr=emulate", width=960, height=540) as browser:
                st = browser.wait_for(
                    "window.arState && window.arState.sceneLoaded && window.arState.xr && "
                    "window.arState.xr.ready && window.arState",
                    PAGE_TIMEOUT_S,
                )
                assert st["xrEmulated"] and not st["errors"]
                browser.wait_for("window.arState.xr.supported", 20.0)
                assert browser.evaluate("document.getElementById('enter-ar').hidden") is False
                r = browser.call(
                    "Runtime.evaluate",
                    {"expression": "window.arXr.enter()", "awaitPromise": True, "userGesture": True},
                    timeout_s=PAGE_TIMEOUT_S,
                )
                assert r["result"]["value"] is True
                xr = browser.wait_for(
                    "window.arState.xr.active && window.arState.xr.frames >= 3 && window.arState.xr",
                    PAGE_TIMEOUT_S,
                )
                frame = xr["lastFrame"]
                # the scene is in the XR frame: every organ, and their triangles drawn
                assert frame["meshes"] == ["prostate", "bladder", "rectum", "femur", "pubic_bone"]
                assert frame["triangles"] > sum(m["n_faces"] for m in doc["meshes"])
                assert xr["placement"] == "organs" and xr["anchor"] is None  # until the user places it
                assert frame["hud"]["selection"] == "none"

                # a selection over Zenoh: drawn in the next XR frames, its target's pixel green
                target = plan.paths["FG"].target(2)
                sel = PlanActiveMessage(
                    time_s=time.time(),
                    hole="FG",
                    depth_index=2,
                    target_mm=target.point_mm.tolist(),
                    needle_axis=target.axis.tolist(),
                )
                s2.put(keys.plan_active, encode(sel))
                shown = browser.wait_for(
                    "window.arState.xr.lastFrame.selection === 'FG2' && window.arState.xr.lastFrame", 20.0
                )
                n_first = shown["n"]
                browser.evaluate("window.arState.xr.probe = true")
                probed = browser.wait_for(
                    f"window.arState.xr.lastFrame.n > {n_first} && window.arState.xr.lastFrame.targetPixel "
                    "&& window.arState.xr.lastFrame",
                    20.0,
                )
                assert probed["selection"] == "FG2" and probed["hud"]["selection"] == "FG2"
                assert all(abs(c) <= 1.0 for c in probed["targetNdc"][:2])  # the target is in view
                assert np.all(np.abs(np.array(probed["targetPixel"][:3]) - GREEN) < COLOUR_ATOL)
                deadline = time.monotonic() + 20.0
                while not any(a.get("mode") == "xr" for a in acks) and time.monotonic() < deadline:
                    browser.evaluate("window.arState.xr.frames")  # paces the wait on the page's frames
                xr_acks = [a for a in acks if a.get("mode") == "xr"]
                assert xr_acks and xr_acks[0]["name"] == "FG2" and xr_acks[0]["shown_s"] >= sel.time_s
                assert xr_acks[0]["xr_frame"] >= n_first

                # the registration places the scene (anchor = robot base) and the needle through it
                rot = Rotation.from_euler("z", 30, degrees=True).as_matrix()
                trans = np.array([400.0, -100.0, 200.0])
                reg = RegistrationLiveMessage(
                    time_s=time.time(),
                    rotation=rot.tolist(),
                    translation_mm=trans.tolist(),
                    fre_mm=0.3,
                    markers_used=6,
                )
                _until(
                    browser,
                    lambda: s2.put(keys.registration_live, encode(reg)),
                    "window.arState.xr.placement === 'registration'",
                )
                tcp_plan = target.point_mm - 30.0 * target.axis
                tcp_base_m = (rot @ tcp_plan + trans) / 1000.0
                s2.put(
                    keys.robot_state,
                    encode(RobotStateMessage(time_s=time.time(), tcp_pose=[*tcp_base_m.tolist(), 0, 0, 0])),
                )
                browser.wait_for("window.arState.xr.lastFrame.needle === true", 20.0)
                np.testing.assert_allclose(browser.evaluate("window.arState.tcpPlanMm"), tcp_plan, atol=0.01)

                # status in the headset: the stop is shown
                s2.put(
                    keys.safety_state,
                    encode(SafetyStateMessage(state="stopped", reason="stop", since_s=time.time())),
                )
                hud = browser.wait_for(
                    "window.arState.xr.lastFrame.hud && window.arState.xr.lastFrame.hud.stop && "
                    "window.arState.xr.lastFrame.hud",
                    20.0,
                )
                assert hud["safety"] == "stopped"

                # the user places the anchor, and nudges it
                browser.evaluate("window.arXr.place({position: [0.1, -0.2, -0.7], yaw_deg: 15})")
                browser.wait_for("window.arState.xr.anchor === 'manual'", 20.0)
                browser.evaluate("window.arXr.nudge({x_mm: 5, yaw_deg: 2})")
                nudge = browser.evaluate("window.arState.xr.nudge")
                assert nudge["x_mm"] == 5 and nudge["yaw_deg"] == 2

                # leaving the session gives the desktop view back, with the objects in place
                browser.call("Runtime.evaluate", {"expression": "window.arXr.exit()", "awaitPromise": True})
                browser.wait_for("window.arState.xr.active === false", 20.0)
                f0 = browser.evaluate("window.arState.frames")
                s2.put(keys.plan_active, encode(sel.model_copy(update={"time_s": time.time()})))
                browser.wait_for(f"window.arState.frames > {f0}", 20.0)
                assert browser.evaluate(
                    "window.arApp.groups.organs.parent === window.arApp.groups.staticScene && "
                    "window.arApp.groups.needle.parent === window.arApp.groups.liveScene"
                )
        finally:
            bridge.stop()
            pub.close()


def test_page_without_emulation_offers_no_ar_where_webxr_is_missing(scene_doc):
    """Plain headless Chromium over http: no immersive-ar, the button stays hidden, the view works."""
    doc, _plan = scene_doc
    bus, keys = BusSettings(), Keys("seed")
    with zenoh.open(zenoh_config(bus, listen=[f"tcp/127.0.0.1:{_free_port()}"])) as s1:
        pub = ScenePublisher(s1, keys, doc)
        bridge = ArBridge(s1, keys, port=0)
        bridge.start()
        try:
            with HeadlessChromium(bridge.url, width=800, height=500) as browser:
                browser.wait_for(
                    "window.arState && window.arState.sceneLoaded && window.arState.xr", PAGE_TIMEOUT_S
                )
                browser.wait_for("window.arState.frames >= 1", PAGE_TIMEOUT_S)
                assert browser.evaluate("window.arState.xr.supported") is False
                assert browser.evaluate("document.getElementById('enter-ar').hidden") is True
                assert not browser.evaluate("window.arState.xrEmulated")
        finally:
            bridge.stop()
            pub.close()
