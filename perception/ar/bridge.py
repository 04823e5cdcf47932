"""Zenoh -> WebSocket bridge and static server of the browser AR view.

One HTTP port on localhost serves the page (``static/``) and, at ``/ws``, a
WebSocket.  A browser that connects gets the scene (asked from the
seed/ar/scene queryable) and the latest value of every live topic, then each
new message as it arrives:

    {"topic": "plan_active" | "robot_state" | "safety_state" | "registration_live",
     "data": {...validated payload...}, "bridge_time_s": t}

Payloads are decoded with their schema first; a malformed one is dropped,
counted and logged, never forwarded.  Robot state (50-100 Hz) is forwarded
at most at ``robot_state_forward_hz``, always the newest sample.  The page
answers each selection it has drawn with ``{"type": "ack", ...}`` so the
bench can measure publish -> shown latency.

Zenoh callbacks run on Zenoh's threads; they only hand the message to the
asyncio loop (``call_soon_threadsafe``), which owns every socket.
"""

from __future__ import annotations

import asyncio
import json
import logging
import mimetypes
import threading
import time
from collections.abc import Callable
from http import HTTPStatus
from pathlib import Path

from rtctl.protocol.messages import (
    MessageError,
    PlanActiveMessage,
    RegistrationLiveMessage,
    RobotStateMessage,
    SafetyStateMessage,
    decode,
)

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
SCENE_QUERY_TIMEOUT_S = 15.0  # a ~1 MB reply on a loaded machine


def _topics(keys):
    return {
        "plan_active": (keys.plan_active, PlanActiveMessage),
        "robot_state": (keys.robot_state, RobotStateMessage),
        "safety_state": (keys.safety_state, SafetyStateMessage),
        "registration_live": (keys.registration_live, RegistrationLiveMessage),
    }


class ArBridge:
    """The bridge: start with :meth:`start` (own thread and event loop), stop with :meth:`stop`.

    Parameters
    ----------
    session : zenoh.Session
    keys : rtctl.protocol.bus.Keys
    host, port : where to serve (port 0 = any free port; :attr:`port` tells which)
    robot_state_forward_hz : float
    on_ack : called with each ack dict a browser sends (bench, tests)
    ssl_context : ssl.SSLContext to serve https and wss (a headset needs a secure context), or None
    """

    def __init__(
        self,
        session,
        keys,
        host: str = "127.0.0.1",
        port: int = 0,
        robot_state_forward_hz: float = 30.0,
        on_ack: Callable[[dict], None] | None = None,
        static_dir: Path = STATIC_DIR,
        ssl_context=None,
    ):
        self.session, self.keys = session, keys
        self.host, self.port = host, port
        self.static_dir = Path(static_dir).resolve()
        self.robot_period_s = 1.0 / robot_state_forward_hz
        self.on_ack = on_ack
        self.ssl_context = ssl_context  # ssl.SSLContext: serve https / wss (perception/ar/tls.py)
        self.refused: dict[str, int] = {}
        self.forwarded: dict[str, int] = {}
        self._latest: dict[str, str] = {}
        self._clients: set = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopped: asyncio.Event | None = None
        self._subs = []
        self._robot_pending: str | None = None
        self._robot_last_sent = 0.0
        self._robot_flush = None
        self._error: BaseException | None = None

    # ----------------------------------------------------------------- lifecycle
    def start(self, timeout_s: float = 10.0) -> int:
        """Serve in a background thread; returns the bound port."""
        self._thread = threading.Thread(target=self._run, name="ar-bridge", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError("AR bridge did not start")
        if self._error:
            raise RuntimeError(f"AR bridge failed to start: {self._error}")
        for topic, (key, model) in _topics(self.keys).items():
            self._subs.append(self.session.declare_subscriber(key, self._make_callback(topic, model)))
        return self.port

    def stop(self, timeout_s: float = 10.0) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        if self._loop and self._stopped:
            self._loop.call_soon_threadsafe(self._stopped.set)
        if self._thread:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported to start()
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        # no per-message compression: selections are small, and deflate would only add latency
        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._http,
            compression=None,
            max_size=2**16,
            ssl=self.ssl_context,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stopped.wait()

    @property
    def url(self) -> str:
        return f"{'https' if self.ssl_context else 'http'}://{self.host}:{self.port}/"

    # ----------------------------------------------------------------- HTTP
    def _http(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path = request.path.split("?", 1)[0]
        if path == "/ws":
            return None  # go on with the WebSocket handshake
        rel = "index.html" if path in ("", "/") else path.lstrip("/")
        target = (self.static_dir / rel).resolve()
        if not target.is_relative_to(self.static_dir) or not target.is_file():
            body = b"not found\n"
            return Response(
                404,
                "Not Found",
                Headers([("Content-Type", "text/plain"), ("Content-Length", str(len(body)))]),
                body,
            )
        body = target.read_bytes()
        ctype = (
            "text/javascript"
            if target.suffix == ".js"
            else (mimetypes.guess_type(target.name)[0] or "application/octet-stream")
        )
        headers = Headers(
            [("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store")]
        )
        return Response(int(HTTPStatus.OK), "OK", headers, body)

    # ----------------------------------------------------------------- WebSocket
    async def _handler(self, ws) -> None:
        try:
            scene = await asyncio.get_running_loop().run_in_executor(None, self._query_scene)
            await ws.send(scene)
            # snapshot and join in one step (no await between): nothing published after the snapshot is
            # missed; the page drops an envelope older than the one it holds for that topic
            snapshot = list(self._latest.values())
            self._clients.add(ws)
            for text in snapshot:
                await ws.send(text)
            async for raw in ws:
                self._on_client_message(raw)
        except Exception as exc:  # a client that goes away mid-send is not the bridge's failure
            log.debug("client closed: %s", exc)
        finally:
            self._clients.discard(ws)

    def _query_scene(self) -> str:
        try:
            for reply in self.session.get(self.keys.ar_scene, timeout=SCENE_QUERY_TIMEOUT_S):
                if reply.ok is not None:
                    scene = json.loads(bytes(reply.ok.payload.to_bytes()))
                    return json.dumps({"topic": "scene", "data": scene, "bridge_time_s": time.time()})
        except Exception as exc:
            log.warning("scene query failed: %s", exc)
        return json.dumps({"topic": "scene_error", "data": {"message": f"no reply on {self.keys.ar_scene}"}})

    def _on_client_message(self, raw) -> None:
        try:
            msg = json.loads(raw)
        except (TypeError, ValueError):
            log.warning("browser sent a message that is not JSON; ignored")
            return
        if isinstance(msg, dict) and msg.get("type") == "ack" and self.on_ack:
            self.on_ack(msg)

    # ----------------------------------------------------------------- Zenoh side
    def _make_callback(self, topic: str, model):
        def callback(sample) -> None:
            try:
                msg = decode(model, bytes(sample.payload.to_bytes()))
            except MessageError as exc:
                self.refused[topic] = self.refused.get(topic, 0) + 1
                log.warning("%s refused, not forwarded: %s", topic, exc)
                return
            text = json.dumps({"topic": topic, "data": msg.model_dump(), "bridge_time_s": time.time()})
            if self._loop:
                self._loop.call_soon_threadsafe(self._publish, topic, text)

        return callback

    def _publish(self, topic: str, text: str) -> None:
        self._latest[topic] = text
        if topic == "robot_state":
            now = time.monotonic()
            wait = self._robot_last_sent + self.robot_period_s - now
            if wait > 0:
                self._robot_pending = text
                if self._robot_flush is None:
                    self._robot_flush = self._loop.call_later(wait, self._flush_robot)
                return
            self._robot_last_sent = now
        self._broadcast(topic, text)

    def _flush_robot(self) -> None:
        self._robot_flush = None
        if self._robot_pending is not None:
            text, self._robot_pending = self._robot_pending, None
            self._robot_last_sent = time.monotonic()
            self._broadcast("robot_state", text)

    def _broadcast(self, topic: str, text: str) -> None:
        from websockets.asyncio.server import broadcast

        self.forwarded[topic] = self.forwarded.get(topic, 0) + 1
        broadcast(self._clients, text)
