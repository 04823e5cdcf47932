"""RTDE wire format (UR's "Real-Time Data Exchange" guide, protocol version 2).

A package is ``>HB`` (total size including the 3-byte header, type byte)
followed by its payload, big-endian.  Recipes are lists of variable names;
their types come from :data:`OUTPUT_TYPES` / :data:`INPUT_TYPES`, and a name
that is not there is answered ``NOT_FOUND`` as a real controller does.
"""

from __future__ import annotations

import re
import struct

HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = 86  # 'V'
GET_URCONTROL_VERSION = 118  # 'v'
TEXT_MESSAGE = 77  # 'M'
DATA_PACKAGE = 85  # 'U'
CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
CONTROL_PACKAGE_START = 83  # 'S'
CONTROL_PACKAGE_PAUSE = 80  # 'P'

# values of the runtime_state, safety_mode and robot_mode outputs
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED = 0, 1, 2, 3, 4
SAFETY_NORMAL, SAFETY_PROTECTIVE, SAFETY_ROBOT_ESTOP = 1, 3, 7
ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7

STRUCT_CODES = {
    "DOUBLE": "d",
    "UINT64": "Q",
    "UINT32": "I",
    "INT32": "i",
    "UINT8": "B",
    "BOOL": "?",
    "VECTOR6D": "6d",
    "VECTOR3D": "3d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_V6 = "VECTOR6D"
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6, "target_qd": _V6, "target_qdd": _V6, "target_current": _V6, "target_moment": _V6,
    "actual_q": _V6, "actual_qd": _V6, "actual_current": _V6, "actual_current_window": _V6,
    "joint_control_output": _V6, "actual_TCP_pose": _V6, "actual_TCP_speed": _V6, "actual_TCP_force": _V6,
    "target_TCP_pose": _V6, "target_TCP_speed": _V6, "joint_temperatures": _V6, "actual_joint_voltage": _V6,
    "ft_raw_wrench": _V6, "payload_inertia": _V6, "actual_current_as_torque": _V6,
    "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32", "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE", "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32", "safety_status_bits": "UINT32", "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32", "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE", "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
    "payload": "DOUBLE", "payload_cog": "VECTOR3D", "script_control_line": "UINT32",
    "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "INT32",
}

INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
}

_REG = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")


def variable_type(name: str, *, output: bool) -> str | None:
    """RTDE type of ``name`` (an output if ``output`` else an input), None when unknown."""
    m = _REG.match(name)
    if m:
        direction, kind, idx = m.group(1), m.group(2), int(m.group(3))
        if not output and direction != "input":
            return None
        if kind == "bit":
            return "BOOL" if 64 <= idx <= 127 else None
        return ("INT32" if kind == "int" else "DOUBLE") if idx <= 47 else None
    return (OUTPUT_TYPES if output else INPUT_TYPES).get(name)


def recipe_struct(types: list[str]) -> struct.Struct:
    """Big-endian struct of a recipe's fields (after the uint8 recipe id)."""
    return struct.Struct(">" + "".join(STRUCT_CODES[t] for t in types))


def pack(ptype: int, payload: bytes = b"") -> bytes:
    """A whole RTDE package."""
    return HEADER.pack(HEADER.size + len(payload), ptype) + payload


def flatten(values: list, types: list[str]) -> list:
    """Flatten vector values for struct packing (VECTOR6D -> 6 floats)."""
    out: list = []
    for v, t in zip(values, types, strict=False):
        if t.startswith("VECTOR"):
            out.extend(v)
        else:
            out.append(v)
    return out


def unflatten(flat: tuple, types: list[str]) -> list:
    """Inverse of :func:`flatten`."""
    out: list = []
    i = 0
    for t in types:
        n = 6 if t.startswith("VECTOR6") else 3 if t.startswith("VECTOR3") else 1
        out.append(list(flat[i : i + n]) if n > 1 else flat[i])
        i += n
    return out
