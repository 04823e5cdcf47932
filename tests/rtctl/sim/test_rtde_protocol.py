"""RTDE wire format of the simulator: variable types, NOT_FOUND names, packing round trips."""

from __future__ import annotations

import struct

import pytest

from rtctl.sim import rtde_protocol as rp

# types from UR's RTDE guide (Real-Time Data Exchange, the output and input field tables)
OUTPUTS = {
    "timestamp": "DOUBLE",
    "actual_TCP_pose": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "robot_mode": "INT32",
    "safety_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "runtime_state": "UINT32",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
    "payload_cog": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "output_int_register_0": "INT32",
    "output_int_register_47": "INT32",
    "output_double_register_5": "DOUBLE",
    "input_int_register_24": "INT32",  # inputs can be read back as outputs
}
INPUTS = {
    "input_int_register_0": "INT32",
    "input_double_register_10": "DOUBLE",
    "input_int_register_47": "INT32",
    "standard_digital_output": "UINT8",
    "standard_digital_output_mask": "UINT8",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "external_force_torque": "VECTOR6D",
    "input_bit_register_64": "BOOL",
}


@pytest.mark.parametrize("name,typ", OUTPUTS.items())
def test_output_types(name, typ):
    assert rp.variable_type(name, output=True) == typ


@pytest.mark.parametrize("name,typ", INPUTS.items())
def test_input_types(name, typ):
    assert rp.variable_type(name, output=False) == typ


@pytest.mark.parametrize(
    "name,output",
    [
        ("no_such_variable", True),
        ("actual_TCP_pose", False),  # an output is not an input
        ("output_int_register_0", False),
        ("output_int_register_48", True),  # registers 0..47 only
        ("input_double_register_48", False),
        ("input_bit_register_63", False),  # bit registers 64..127 only
        ("input_bit_register_128", False),
        ("Actual_TCP_pose", True),  # names are case sensitive
    ],
)
def test_unknown_names_are_not_found(name, output):
    assert rp.variable_type(name, output=output) is None


def test_struct_codes_cover_every_type_in_the_tables():
    for table in (rp.OUTPUT_TYPES, rp.INPUT_TYPES):
        for t in table.values():
            assert t in rp.STRUCT_CODES


def test_recipe_struct_is_big_endian_with_the_guide_sizes():
    st = rp.recipe_struct(
        [
            "DOUBLE",
            "VECTOR6D",
            "UINT32",
            "INT32",
            "UINT64",
            "UINT8",
            "BOOL",
            "VECTOR3D",
            "VECTOR6INT32",
            "VECTOR6UINT32",
        ]
    )
    assert st.format.startswith(">")
    assert st.size == 8 + 48 + 4 + 4 + 8 + 1 + 1 + 24 + 24 + 24


def test_pack_header_counts_itself():
    pkt = rp.pack(rp.CONTROL_PACKAGE_START)
    assert pkt == struct.pack(">HB", 3, ord("S"))
    pkt = rp.pack(rp.DATA_PACKAGE, b"\x01abc")
    size, ptype = rp.HEADER.unpack(pkt[:3])
    assert size == len(pkt) == 7 and ptype == ord("U")


def test_flatten_pack_unpack_unflatten_round_trip():
    types = ["DOUBLE", "VECTOR6D", "UINT32", "INT32", "VECTOR3D", "UINT8", "VECTOR6INT32", "UINT64"]
    values = [
        1.5,
        [0.1, -0.2, 0.3, 1.0, 2.0, -3.0],
        2**32 - 1,
        -7,
        [1.0, 2.0, 3.0],
        255,
        [-1, 2, -3, 4, -5, 6],
        2**63 + 5,
    ]
    st = rp.recipe_struct(types)
    data = st.pack(*rp.flatten(values, types))
    assert len(data) == st.size
    assert rp.unflatten(st.unpack(data), types) == values


def test_packing_out_of_range_values_fails():
    st = rp.recipe_struct(["UINT8"])
    with pytest.raises(struct.error):
        st.pack(*rp.flatten([256], ["UINT8"]))


def test_package_type_bytes():
    assert (
        rp.REQUEST_PROTOCOL_VERSION,
        rp.GET_URCONTROL_VERSION,
        rp.TEXT_MESSAGE,
        rp.DATA_PACKAGE,
        rp.CONTROL_PACKAGE_SETUP_OUTPUTS,
        rp.CONTROL_PACKAGE_SETUP_INPUTS,
        rp.CONTROL_PACKAGE_START,
        rp.CONTROL_PACKAGE_PAUSE,
    ) == tuple(map(ord, "VvMUOISP"))
