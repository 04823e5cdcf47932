"""Zenoh -> WebSocket bridge: static files, scene on connect, validated forwarding, throttling, acks."""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.error
import urllib.request

import pytest

pytestmark = pytest.mark.integration

zenoh = pytest.importorskip("zenoh")

from perception.ar.bridge import ArBridge  # noqa: E402
from perception.ar.scene import ScenePublisher  # noqa: E402
from rtctl.protocol.bus import (  # noqa: E402
    BusSettings,  # noqa: E402
    Keys,
    zenoh_config,
)
from rtctl.protocol.messages import PlanActiveMessage, RobotStateMessage, SafetyStateMessage, encode  # noqa: E402

RECV_TIMEOUT_S = 10.0
SCENE = {"version": 1, "frame": "plan", "units": "mm", "meshes": [], "paths": [], "registration": None}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def rig():
    bus, keys = BusSettings(), Keys("seed")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    acks: list = []
    with zenoh.open(zenoh_config(bus, listen=[ep])) as s1, zenoh.open(zenoh_config(bus, connect=[ep])) as s2:
        pub = ScenePublisher(s1, keys, SCENE)
        bridge = ArBridge(s1, keys, port=0, robot_state_forward_hz=20.0, on_ack=acks.append)
        bridge.start()
        try:
            yield bridge, s2, keys, acks
        finally:
            bridge.stop()
            pub.close()


def _get(url):
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.headers.get("Content-Type"), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type"), b""


def test_static_page_and_scripts_are_served_and_nothing_else(rig):
    bridge, *_ = rig
    status, ctype, body = _get(bridge.url)
    assert status == 200 and ctype.startswith("text/html") and b"app.js" in body
    status, ctype, body = _get(bridge.url + "three/three.module.js")
    assert status == 200 and ctype == "text/javascript" and len(body) > 100_000
    assert _get(bridge.url + "three/LICENSE")[0] == 200
    assert _get(bridge.url + "missing.js")[0] == 404
    assert _get(bridge.url + "%2e%2e/bridge.py")[0] == 404
    assert _get(bridge.url + "../bridge.py")[0] == 404


def _recv_topic(ws, topic, timeout_s=RECV_TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while True:
        env = json.loads(ws.recv(timeout=max(0.01, deadline - time.monotonic())))
        if env["topic"] == topic:
            return env


def _warm_up(ws, s2, keys):
    """Publish until the bridge's subscriptions reach the publishing peer (a put before that is lost)."""
    msg = encode(SafetyStateMessage(state="idle", since_s=time.time()))
    deadline = time.monotonic() + RECV_TIMEOUT_S
    while time.monotonic() < deadline:
        s2.put(keys.safety_state, msg)
        try:
            if json.loads(ws.recv(timeout=0.1))["topic"] == "safety_state":
                return
        except TimeoutError:
            continue
    raise AssertionError("bridge never forwarded the warm-up message")


def test_scene_first_then_validated_live_topics(rig):
    from websockets.sync.client import connect

    bridge, s2, keys, acks = rig
    with connect(f"ws://127.0.0.1:{bridge.port}/ws", open_timeout=10) as ws:
        first = json.loads(ws.recv(timeout=RECV_TIMEOUT_S))
        assert first["topic"] == "scene" and first["data"]["frame"] == "plan"
        _warm_up(ws, s2, keys)
        s2.put(keys.plan_active, b'{"hole": "F", "depth_index": 0}')  # malformed: dropped
        sel = PlanActiveMessage(
            time_s=time.time(),
            hole="FG",
            depth_index=2,
            target_mm=[25.0, 30.0, 55.0],
            needle_axis=[0.0, 0.0, 1.0],
        )
        s2.put(keys.plan_active, encode(sel))
        env = _recv_topic(ws, "plan_active")
        assert env["data"]["hole"] == "FG" and env["data"]["depth_index"] == 2
        assert bridge.refused.get("plan_active") == 1
        s2.put(
            keys.safety_state,
            encode(SafetyStateMessage(state="stopped", reason="pedal", since_s=time.time())),
        )
        assert _recv_topic(ws, "safety_state")["data"]["state"] == "stopped"
        ws.send(
            json.dumps(
                {
                    "type": "ack",
                    "topic": "plan_active",
                    "name": "FG2",
                    "time_s": sel.time_s,
                    "shown_s": time.time(),
                }
            )
        )
        ws.send("not json")  # ignored
        deadline = time.monotonic() + RECV_TIMEOUT_S
        while not acks and time.monotonic() < deadline:
            threading.Event().wait(0.01)
        assert acks and acks[0]["name"] == "FG2"

    # a browser that joins later gets the latest value of each topic right after the scene
    with connect(f"ws://127.0.0.1:{bridge.port}/ws", open_timeout=10) as late:
        assert json.loads(late.recv(timeout=RECV_TIMEOUT_S))["topic"] == "scene"
        got = {}
        while len(got) < 2:
            env = json.loads(late.recv(timeout=RECV_TIMEOUT_S))
            got[env["topic"]] = env["data"]
        assert got["plan_active"]["hole"] == "FG" and got["safety_state"]["state"] == "stopped"


def test_robot_state_is_throttled_and_the_newest_sample_wins(rig):
    from websockets.sync.client import connect

    bridge, s2, keys, _ = rig
    with connect(f"ws://127.0.0.1:{bridge.port}/ws", open_timeout=10) as ws:
        json.loads(ws.recv(timeout=RECV_TIMEOUT_S))
        _warm_up(ws, s2, keys)
        n = 60
        for k in range(n):
            s2.put(
                keys.robot_state,
                encode(RobotStateMessage(time_s=float(k), tcp_pose=[0.1, 0.2, 0.3, 0, 0, 0])),
            )
        got = []
        while not got or got[-1] != n - 1:
            got.append(_recv_topic(ws, "robot_state")["data"]["time_s"])
        assert len(got) < n / 2  # 60 puts in a burst, forwarded at 20 Hz
        assert got == sorted(got)
