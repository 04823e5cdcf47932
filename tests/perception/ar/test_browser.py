"""The browser AR view in headless Chromium: scene content, a published selection, the TCP, a screenshot."""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytestmark = pytest.mark.integration

zenoh = pytest.importorskip("zenoh")

from perception.ar.bridge import ArBridge  # noqa: E402
from perception.ar.browser import HeadlessChromium  # noqa: E402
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
TCP_ATOL_MM = 0.01
SELECTION_GREEN_BGR = (0x70, 0xFF, 0x40)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _republish_until(browser, put, expression, timeout_s=20.0):
    """Put until the page shows it: the first puts can precede the bridge's subscription reaching us."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        put()
        try:
            return browser.wait_for(expression, timeout_s=0.5)
        except Exception:
            continue
    raise AssertionError(f"page never showed: {expression}")


def test_browser_shows_scene_selection_tcp_and_safety(tmp_path):
    ph = make_phantom(rows=96, columns=96, slices=24, pixel_mm=3.3, slice_mm=3.75, seed=2)
    surfaces = process_volume(ph.image, ImagingSettings(max_faces_per_structure=3000)).surfaces
    template = Template(TemplateSettings())
    plan = Plan.load(CONFIG_DIR / "plans" / "demo_plan.toml", template)
    doc = build_scene(surfaces, template, plan, image_to_plan(ArSettings()), None, 3000)

    bus, keys = BusSettings(), Keys("seed")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    acks: list = []
    with zenoh.open(zenoh_config(bus, listen=[ep])) as s1, zenoh.open(zenoh_config(bus, connect=[ep])) as s2:
        pub = ScenePublisher(s1, keys, doc)
        bridge = ArBridge(s1, keys, port=0, on_ack=acks.append)
        bridge.start()
        try:
            with HeadlessChromium(bridge.url, width=1280, height=800) as browser:
                st = browser.wait_for(
                    "window.arState && window.arState.sceneLoaded && window.arState", PAGE_TIMEOUT_S
                )
                assert st["meshNames"] == ["prostate", "bladder", "rectum", "femur", "pubic_bone"]
                assert st["holes"] == 169 and st["paths"] == len(plan.paths)
                assert st["selection"] is None and not st["errors"]
                browser.wait_for("window.arState.frames >= 1", PAGE_TIMEOUT_S)  # WebGL has drawn the scene

                rot = Rotation.from_euler("z", 30, degrees=True).as_matrix()
                trans = np.array([400.0, -100.0, 200.0])
                reg = RegistrationLiveMessage(
                    time_s=time.time(),
                    rotation=rot.tolist(),
                    translation_mm=trans.tolist(),
                    fre_mm=0.3,
                    markers_used=6,
                )
                _republish_until(
                    browser,
                    lambda: s2.put(keys.registration_live, encode(reg)),
                    "window.arState.registration",
                )

                target = plan.paths["FG"].target(2)
                s2.put(
                    keys.safety_state,
                    encode(
                        SafetyStateMessage(state="armed", reason="armed by operator", since_s=time.time())
                    ),
                )
                tcp_plan = target.point_mm - 30.0 * target.axis  # 30 mm before the target on the needle axis
                tcp_base_m = (rot @ tcp_plan + trans) / 1000.0
                s2.put(
                    keys.robot_state,
                    encode(
                        RobotStateMessage(time_s=time.time(), tcp_pose=[*tcp_base_m.tolist(), 0.0, 0.0, 0.0])
                    ),
                )
                sel = PlanActiveMessage(
                    time_s=time.time(),
                    hole="FG",
                    depth_index=2,
                    target_mm=target.point_mm.tolist(),
                    needle_axis=target.axis.tolist(),
                )
                s2.put(keys.plan_active, encode(sel))
                name = browser.wait_for("window.arState.selection && window.arState.selection.name", 20.0)
                assert name == "FG2"
                assert browser.evaluate("document.getElementById('selection').textContent") == "FG2"
                browser.wait_for("window.arState.safety === 'armed' && window.arState.tcpPlanMm", 20.0)
                assert browser.evaluate("document.getElementById('safety').textContent") == "ARMED"
                tcp = browser.evaluate("window.arState.tcpPlanMm")
                np.testing.assert_allclose(
                    tcp, tcp_plan, atol=TCP_ATOL_MM
                )  # base -> plan through the registration

                deadline = time.monotonic() + 20.0
                while not acks and time.monotonic() < deadline:
                    browser.evaluate("window.arState.frames")  # paces the wait on the page's frames
                assert acks and acks[0]["name"] == "FG2" and acks[0]["shown_s"] >= sel.time_s

                shot = browser.screenshot(tmp_path / "ar_view.png")
                img = cv2.imread(str(shot))
                assert img is not None and img.shape[1] == 1280
                assert float(img.std()) > 10.0  # not a blank canvas
                green = np.all(np.abs(img.astype(int) - SELECTION_GREEN_BGR) < 40, axis=2)
                assert green.sum() > 20  # the selected target (and the HUD label) are drawn

                # clearing the selection removes it
                s2.put(
                    keys.plan_active, encode(sel.model_copy(update={"active": False, "time_s": time.time()}))
                )
                browser.wait_for(
                    "window.arState.selection && window.arState.selection.active === false", 20.0
                )
        finally:
            bridge.stop()
            pub.close()
