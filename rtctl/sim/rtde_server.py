"""The simulated controller's RTDE server (port 30004): recipes, input packages and output streams.

Protocol version 2; recipes are parsed generically (:mod:`.rtde_protocol` types every name, an unknown
one is answered ``NOT_FOUND``, an input another connection holds ``IN_USE``).  The physics thread asks
:meth:`RtdeServer.outputs` for one package per started connection under the controller's lock and hands
them to :meth:`RtdeServer.queue_outputs`; each connection has its own writer thread, so a slow or
frozen client never stalls the physics and injected latency/jitter applies per connection.
"""

from __future__ import annotations

import logging
import queue
import random
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from . import rtde_protocol as rp
from .rtde_protocol import (
    PLAYING,
    ROBOT_MODE_IDLE,
    ROBOT_MODE_RUNNING,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE,
    SAFETY_ROBOT_ESTOP,
)

if TYPE_CHECKING:
    from .controller import ControllerSimulator

log = logging.getLogger(__name__)


@dataclass
class _Conn:
    """One RTDE connection: its recipes, whether it streams, and its writer's send queue."""

    sock: socket.socket
    addr: tuple
    outputs: tuple[list[str], list[str], struct.Struct] | None = None
    output_recipe_id: int = 0
    inputs: dict[int, tuple[list[str], list[str], struct.Struct]] = field(default_factory=dict)
    next_output_id: int = 1  # output and input recipes are numbered separately, from 1
    next_input_id: int = 1
    started: bool = False
    alive: bool = True
    sendq: "queue.Queue[tuple[float, bytes]]" = field(default_factory=lambda: queue.Queue(maxsize=2000))
    last_release_s: float = 0.0
    caught_up: bool = False  # the reader is blocked in recv with nothing unread


class RtdeServer:
    """The RTDE connections of one :class:`~.controller.ControllerSimulator`.

    Each connection has a reader (:meth:`serve`, on the accept loop's thread for it) and a writer thread;
    an input variable belongs to one live connection at a time.
    """

    def __init__(self, controller: ControllerSimulator):
        self.controller = controller
        self._conns: list[_Conn] = []  # guarded by the controller's lock
        self._input_owner: dict[str, _Conn] = {}

    def serve(self, sock: socket.socket, addr) -> None:
        """Read one RTDE connection until it closes: answer setup packages, apply input packages."""
        ctl = self.controller
        ctl.realtime(offset=-5)  # above the physics: a command (a stop) is applied before the next tick
        conn = _Conn(sock, addr)
        with ctl.lock:
            self._conns.append(conn)
        ctl.spawn(self._writer, conn, name="sim-rtde-writer")
        try:
            while conn.alive and not ctl.closing.is_set():
                conn.caught_up = not _pending(sock)  # nothing unread: any silence is the client's
                head = _recv_exact(sock, 3)
                conn.caught_up = False
                if head is None:
                    break
                size, ptype = rp.HEADER.unpack(head)
                payload = _recv_exact(sock, size - 3) if size > 3 else b""
                if payload is None:
                    break
                reply = self._handle(conn, ptype, payload)
                if reply is not None:
                    self._send_now(conn, reply)
        except OSError:
            pass
        finally:
            self._close(conn)

    def _handle(self, conn: _Conn, ptype: int, payload: bytes) -> bytes | None:
        """Act on one package; returns the reply package, or None when the protocol has none."""
        ctl = self.controller
        if ptype == rp.REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            return rp.pack(ptype, struct.pack(">B", 1 if version in (1, 2) else 0))
        if ptype == rp.GET_URCONTROL_VERSION:
            parts = [int(p) for p in ctl.settings.controller_version.split(".")[:3]] + [0, 0, 0]
            return rp.pack(ptype, struct.pack(">IIII", parts[0], parts[1], parts[2], 1))
        if ptype == rp.CONTROL_PACKAGE_SETUP_OUTPUTS:
            (freq,) = struct.unpack(">d", payload[:8])
            names = [n for n in payload[8:].decode().split(",") if n]
            types = [rp.variable_type(n, output=True) or "NOT_FOUND" for n in names]
            rid = conn.next_output_id
            conn.next_output_id += 1
            if "NOT_FOUND" not in types:
                conn.outputs = (names, types, rp.recipe_struct(types))
                conn.output_recipe_id = rid
            else:
                log.warning("output recipe asks for unknown variables: %s",
                            [n for n, t in zip(names, types, strict=False) if t == "NOT_FOUND"])
            log.debug("output recipe %d at %.0f Hz: %s", rid, freq, names)
            return rp.pack(ptype, struct.pack(">B", rid) + ",".join(types).encode())
        if ptype == rp.CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in payload.decode().split(",") if n]
            with ctl.lock:
                types = []
                for n in names:
                    t = rp.variable_type(n, output=False)
                    owner = self._input_owner.get(n)
                    if t is None:
                        types.append("NOT_FOUND")
                    elif owner is not None and owner is not conn and owner.alive:
                        types.append("IN_USE")
                    else:
                        types.append(t)
                rid = conn.next_input_id
                conn.next_input_id += 1
                if all(t not in ("NOT_FOUND", "IN_USE") for t in types):
                    conn.inputs[rid] = (names, types, rp.recipe_struct(types))
                    for n in names:
                        self._input_owner[n] = conn
            log.debug("input recipe %d: %s", rid, list(zip(names, types, strict=False)))
            return rp.pack(ptype, struct.pack(">B", rid) + ",".join(types).encode())
        if ptype == rp.CONTROL_PACKAGE_START:
            conn.started = True
            return rp.pack(ptype, struct.pack(">B", 1))
        if ptype == rp.CONTROL_PACKAGE_PAUSE:
            conn.started = False
            return rp.pack(ptype, struct.pack(">B", 1))
        if ptype == rp.DATA_PACKAGE:
            rid = payload[0]
            recipe = conn.inputs.get(rid)
            if recipe is None:
                return None
            names, types, st = recipe
            try:
                values = rp.unflatten(st.unpack(payload[1:]), types)
            except struct.error:
                log.warning("malformed input package for recipe %d (%d bytes, expected %d: %s)",
                            rid, len(payload) - 1, st.size, list(zip(names, types, strict=False)))
                return None
            with ctl.lock:
                ctl.apply_inputs(names, values)
            return None
        if ptype == rp.TEXT_MESSAGE:
            return None
        log.warning("unknown RTDE package type %d", ptype)
        return None

    def _output_value(self, name: str):
        """The controller's value of one output variable (zeros, or 48 V, for those not modelled)."""
        ctl = self.controller
        a = ctl.arm
        if name == "timestamp":
            return ctl.now_s()
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return a.pose.tolist()
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return list(a.vel) + list(a.angvel)
        if name in ("actual_q", "target_q"):
            return a.q.tolist()
        if name in ("actual_qd", "target_qd"):
            return a.qd.tolist()
        if name == "robot_mode":
            return ctl.robot_mode
        if name == "safety_mode":
            return ctl.safety_mode
        if name == "safety_status":
            return ctl.safety_mode
        if name == "runtime_state":
            return ctl.runtime_state
        if name == "robot_status_bits":
            power = ctl.robot_mode in (ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING)
            return (1 if power else 0) | (2 if ctl.runtime_state == PLAYING else 0)
        if name == "safety_status_bits":
            bits = 0
            if ctl.safety_mode == SAFETY_NORMAL:
                bits |= 1
            if ctl.safety_mode == SAFETY_PROTECTIVE:
                bits |= 1 << 2
            if ctl.safety_mode == SAFETY_ROBOT_ESTOP:
                bits |= (1 << 6) | (1 << 7)
            return bits
        if name == "actual_digital_output_bits":
            return ctl.digital_out
        if name == "joint_mode":
            return [253] * 6  # JOINT_RUNNING_MODE
        if name == "speed_scaling" or name == "target_speed_fraction":
            return 1.0
        if name.startswith("output_int_register_"):
            return ctl.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return ctl.out_double[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_int_register_") or name.startswith("input_double_register_"):
            return ctl.in_regs.get(name, 0)
        t = rp.variable_type(name, output=True)
        if t and t.startswith("VECTOR6"):
            return [0] * 6 if "INT" in t else [0.0] * 6
        if t and t.startswith("VECTOR3"):
            return [0.0] * 3
        if t == "DOUBLE":
            return 48.0 if "voltage" in name else 0.0
        return 0

    def outputs(self) -> list[tuple[_Conn, bytes]]:
        """Build one output package per started connection (under the lock)."""
        out = []
        cache: dict[str, object] = {}
        for c in self._conns:
            if not (c.started and c.outputs and c.alive):
                continue
            names, types, st = c.outputs
            vals = []
            for n in names:
                if n not in cache:
                    cache[n] = self._output_value(n)
                vals.append(cache[n])
            data = st.pack(*rp.flatten(vals, types))
            out.append((c, rp.pack(rp.DATA_PACKAGE, bytes([c.output_recipe_id]) + data)))
        return out

    def queue_outputs(self, packets: list[tuple[_Conn, bytes]]) -> None:
        """Hand each package to its connection's writer with its release time (the injected faults)."""
        ctl = self.controller
        now = time.monotonic()
        if now < ctl.faults.freeze_until_s:
            return
        for c, pkt in packets:
            jitter_s = random.uniform(0, ctl.faults.jitter_s) if ctl.faults.jitter_s else 0.0
            release = now + ctl.faults.latency_s + jitter_s
            release = max(release, c.last_release_s)  # keep order under jitter
            c.last_release_s = release
            try:
                c.sendq.put_nowait((release, pkt))
            except queue.Full:  # a client that stopped reading: drop the oldest state, keep the newest
                try:
                    c.sendq.get_nowait()
                    c.sendq.put_nowait((release, pkt))
                except (queue.Empty, queue.Full):
                    pass

    def inputs_caught_up(self) -> bool:
        """True when every connection with an input recipe has had all it sent read (under the lock)."""
        return all(c.caught_up for c in self._conns if c.inputs)

    def close_all(self) -> int:
        """Close every RTDE connection; returns how many there were."""
        with self.controller.lock:
            conns = list(self._conns)
        for c in conns:
            self._close(c)
        return len(conns)

    def _send_now(self, conn: _Conn, pkt: bytes) -> None:
        try:
            conn.sendq.put((0.0, pkt), timeout=1.0)
        except queue.Full:
            self._close(conn)

    def _writer(self, conn: _Conn) -> None:
        ctl = self.controller
        ctl.realtime(offset=5)
        while conn.alive and not ctl.closing.is_set():
            try:
                release, pkt = conn.sendq.get(timeout=0.2)
            except queue.Empty:
                continue
            delay = release - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # injected latency: hold the package until its release time
            try:
                conn.sock.sendall(pkt)
            except OSError:
                self._close(conn)
                return

    def _close(self, conn: _Conn) -> None:
        ctl = self.controller
        with ctl.lock:
            if not conn.alive:
                return
            conn.alive = False
            if conn in self._conns:
                self._conns.remove(conn)
            for n, owner in list(self._input_owner.items()):
                if owner is conn:
                    del self._input_owner[n]
        try:
            conn.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            conn.sock.close()
        except OSError:
            pass


def _pending(sock: socket.socket) -> bool:
    """True when the socket has unread bytes (non-blocking peek)."""
    try:
        return bool(sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT))
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return False


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(n - len(buf))
        except OSError:
            return None
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)
