"""The RTDE variables `cbl ursim` serves: each name's RTDE type and how to pack it.

UR's RTDE guide names every variable a controller offers, with its type. The emulator
serves all of those a client of this project asks for: the ones it models (joints, TCP,
runtime, safety and status bits, the registers) from the controller's snapshot, the rest
as zeros of the right type, so that a recipe asking for them is accepted as on a real
controller. A name outside this table is NOT_FOUND, as the real one answers.
"""
from __future__ import annotations

import re
import struct

# RTDE type -> struct format (big-endian, as the protocol is)
FORMATS = {
    "BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}
_ZERO = {"BOOL": False, "UINT8": 0, "UINT32": 0, "UINT64": 0, "INT32": 0, "DOUBLE": 0.0,
         "VECTOR3D": (0.0,) * 3, "VECTOR6D": (0.0,) * 6, "VECTOR6INT32": (0,) * 6,
         "VECTOR6UINT32": (0,) * 6}

_V6 = ("target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
       "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
       "target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage ft_raw_wrench "
       "payload_inertia actual_current_window target_q_window").split()
_DOUBLE = ("timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
           "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
           "standard_analog_input1 standard_analog_output0 standard_analog_output1 io_current "
           "tool_analog_input0 tool_analog_input1 tool_output_current tool_temperature "
           "tcp_force_scalar payload joint_position_deviation_ratio collision_detection_ratio "
           "euromap67_24V_voltage euromap67_24V_current").split()
_UINT32 = ("runtime_state robot_status_bits safety_status_bits analog_io_types tool_mode "
           "tool_analog_input_types output_bit_registers0_to_31 output_bit_registers32_to_63 "
           "input_bit_registers0_to_31 input_bit_registers32_to_63 script_control_line "
           "euromap67_input_bits euromap67_output_bits time_scale_source").split()
_INT32 = "robot_mode safety_mode safety_status tool_output_voltage".split()
_V3 = "actual_tool_accelerometer elbow_position elbow_velocity payload_cog".split()
_UINT8 = "tool_output_mode tool_digital_output0_mode tool_digital_output1_mode".split()

OUTPUT_TYPES: dict = {}
for _names, _t in ((_V6, "VECTOR6D"), (_DOUBLE, "DOUBLE"), (_UINT32, "UINT32"), (_INT32, "INT32"),
                   (_V3, "VECTOR3D"), (_UINT8, "UINT8")):
    OUTPUT_TYPES.update(dict.fromkeys(_names, _t))
OUTPUT_TYPES.update({"joint_mode": "VECTOR6INT32", "actual_digital_input_bits": "UINT64",
                     "actual_digital_output_bits": "UINT64"})

# What a client may write (setup inputs). Registers are matched by pattern below.
INPUT_TYPES = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
}

# Registers 0-47 on a current controller (24-47 are the "upper range" ur-rtde can use);
# bit registers 64-127 one by one.
_REG = re.compile(r"(input|output)_(int|double|bit)_register_(\d+)$")
N_REGISTERS = 48


def register(name: str):
    """('input'|'output', 'int'|'double'|'bit', index) for a register name, else None."""
    m = _REG.match(name)
    if not m:
        return None
    io, kind, idx = m.group(1), m.group(2), int(m.group(3))
    if kind == "bit" and not 64 <= idx <= 127:
        return None
    if kind != "bit" and not 0 <= idx < N_REGISTERS:
        return None
    return io, kind, idx


def _register_type(kind: str) -> str:
    return {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}[kind]


def output_type(name: str):
    """The RTDE type of an output variable, or None (NOT_FOUND). Input registers can be
    read back as outputs too, as on the real controller."""
    reg = register(name)
    if reg:
        return _register_type(reg[1])
    return OUTPUT_TYPES.get(name)


def input_type(name: str):
    reg = register(name)
    if reg:
        return _register_type(reg[1]) if reg[0] == "input" else None
    return INPUT_TYPES.get(name)


def zero(rtde_type: str):
    return _ZERO[rtde_type]


def struct_for(types: list) -> struct.Struct:
    return struct.Struct(">" + "".join(FORMATS[t] for t in types))


def flatten(values: list, types: list) -> list:
    """Values in recipe order -> the flat argument list of struct_for(types).pack."""
    out = []
    for v, t in zip(values, types):
        if t.startswith("VECTOR"):
            out.extend(v)
        else:
            out.append(v)
    return out


def unflatten(flat: tuple, types: list) -> list:
    out, i = [], 0
    for t in types:
        n = 6 if t.startswith("VECTOR6") else 3 if t.startswith("VECTOR3") else 1
        out.append(tuple(flat[i:i + n]) if n > 1 else flat[i])
        i += n
    return out
