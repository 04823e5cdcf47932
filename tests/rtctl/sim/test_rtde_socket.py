"""The simulator's RTDE server over a raw socket: recipes, NOT_FOUND, IN_USE, streaming, inputs.

An in-process ControllerSimulator on a free loopback address (no ur-rtde involved), so the
byte-level answers are checked exactly.
"""

from __future__ import annotations

import socket
import struct
import time

import pytest
from waiting import wait_until  # tests/ is on sys.path (rootdir conftest)

from rtctl.config import load_config
from rtctl.sim import rtde_protocol as rp
from rtctl.sim.controller import ControllerSimulator
from rtctl.sim.process import free_loopback_host

TIMEOUT_S = 5.0


class RawRTDE:
    """A minimal RTDE client: send packages, read the next package of a type."""

    def __init__(self, host: str, port: int):
        self.sock = socket.create_connection((host, port), timeout=TIMEOUT_S)

    def send(self, ptype: int, payload: bytes = b"") -> None:
        self.sock.sendall(rp.pack(ptype, payload))

    def _exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("simulator closed the RTDE connection")
            buf += chunk
        return buf

    def receive(self, ptype: int) -> bytes:
        """Payload of the next package of ``ptype`` (other packages, e.g. data, are skipped)."""
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            size, got = rp.HEADER.unpack(self._exact(3))
            payload = self._exact(size - 3)
            if got == ptype:
                return payload
        raise TimeoutError(f"no package of type {chr(ptype)!r} within {TIMEOUT_S} s")

    def request(self, ptype: int, payload: bytes = b"") -> bytes:
        self.send(ptype, payload)
        return self.receive(ptype)

    def setup_outputs(self, names: list[str], freq_hz: float = 500.0) -> tuple[int, list[str]]:
        reply = self.request(
            rp.CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">d", freq_hz) + (",".join(names) + ",").encode()
        )
        return reply[0], reply[1:].decode().split(",")

    def setup_inputs(self, names: list[str]) -> tuple[int, list[str]]:
        reply = self.request(rp.CONTROL_PACKAGE_SETUP_INPUTS, (",".join(names) + ",").encode())
        return reply[0], reply[1:].decode().split(",")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def controller():
    host = free_loopback_host()
    settings = load_config(overrides={"simulator": {"host": host, "realtime_priority": 0}}).simulator
    with ControllerSimulator(settings) as sim:
        yield sim


@pytest.fixture
def client(controller):
    c = RawRTDE(controller.host, controller.rtde_port)
    yield c
    c.close()


def test_protocol_version_and_controller_version(client):
    assert client.request(rp.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x01"
    assert client.request(rp.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 9)) == b"\x00"
    major, minor, bugfix, _build = struct.unpack(">IIII", client.request(rp.GET_URCONTROL_VERSION))
    assert (major, minor, bugfix) == (5, 15, 0)  # major > 3: the client uses 500 Hz


def test_unknown_output_variable_is_not_found(client):
    rid, types = client.setup_outputs(["timestamp", "no_such_variable", "actual_q"])
    assert types == ["DOUBLE", "NOT_FOUND", "VECTOR6D"]
    assert rid == 1
    # the recipe was refused, so nothing streams for it; a good recipe gets the next id
    rid, types = client.setup_outputs(["timestamp", "actual_TCP_pose", "runtime_state", "safety_status_bits"])
    assert (rid, types) == (2, ["DOUBLE", "VECTOR6D", "UINT32", "UINT32"])


def test_started_outputs_stream_the_arm_state(client, controller):
    rid, types = client.setup_outputs(["timestamp", "actual_TCP_pose", "robot_mode"])
    assert client.request(rp.CONTROL_PACKAGE_START) == b"\x01"
    st = rp.recipe_struct(types)
    stamps = []
    for _ in range(5):
        payload = client.receive(rp.DATA_PACKAGE)
        assert payload[0] == rid and len(payload) == 1 + st.size
        ts, pose, mode = rp.unflatten(st.unpack(payload[1:]), types)
        stamps.append(ts)
        assert pose == pytest.approx(controller.arm.pose.tolist(), abs=1e-9)  # the arm is at rest
        assert mode == 7  # RUNNING
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert client.request(rp.CONTROL_PACKAGE_PAUSE) == b"\x01"


def test_unknown_input_is_not_found_and_an_owned_input_is_in_use(controller):
    a = RawRTDE(controller.host, controller.rtde_port)
    b = RawRTDE(controller.host, controller.rtde_port)
    try:
        rid, types = a.setup_inputs(["input_int_register_40", "input_double_register_40"])
        assert (rid, types) == (1, ["INT32", "DOUBLE"])
        assert a.setup_inputs(["input_int_register_41", "bogus_input"])[1] == ["INT32", "NOT_FOUND"]
        # b asks for a register a owns: IN_USE; one nobody owns is fine
        rid_b, types_b = b.setup_inputs(["input_int_register_40", "input_int_register_42"])
        assert types_b == ["IN_USE", "INT32"]
        assert b.setup_inputs(["input_int_register_42"])[1] == ["INT32"]
        # a's inputs arrive in the controller's registers
        a.send(rp.DATA_PACKAGE, bytes([1]) + struct.pack(">id", 1234, -2.5))
        # the controller's connection thread fills its registers: no event to wait on
        wait_until(lambda: controller.in_regs.get("input_int_register_40") == 1234, TIMEOUT_S, "register 40")
        assert controller.in_regs.get("input_double_register_40") == -2.5
        # once a is gone its inputs are free again
        a.close()
        wait_until(
            lambda: b.setup_inputs(["input_int_register_40"])[1] == ["INT32"],
            TIMEOUT_S,
            "input_int_register_40 free again after its owner disconnected",
        )
    finally:
        a.close()
        b.close()


def test_malformed_input_package_is_ignored(client, controller):
    rid, types = client.setup_inputs(["input_double_register_45"])
    assert types == ["DOUBLE"]
    client.send(rp.DATA_PACKAGE, bytes([rid]) + b"\x00\x01")  # 2 bytes where a double needs 8
    client.send(rp.DATA_PACKAGE, bytes([rid]) + struct.pack(">d", 7.25))  # then a good one
    # the connection survived: the good package after the bad one still arrives
    wait_until(lambda: controller.in_regs.get("input_double_register_45") == 7.25, TIMEOUT_S, "register 45")
