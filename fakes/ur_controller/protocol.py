"""RTDE wire format: framing, the variable type table, and packing of data packages.

Read from UR's RTDE guide (framing, command bytes, reply layouts, ``NOT_FOUND``/``IN_USE``) and
checked against the client side of ur-rtde 1.6.5 (``src/rtde.cpp``: ``sendAll`` writes a
big-endian ``>HB`` header whose size includes the three header bytes; ``receive`` reads the
reply to V, v, O, I, S, P; ``receiveData`` parses a data package by the *names* it asked for,
so every type below must be exactly what the controller would send). The type of each variable
is taken from the type table of UR's own client library (``Universal_Robots_Client_Library``,
``src/rtde/data_package.cpp``) and UR's RTDE guide.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from typing import Any

HEADER = struct.Struct(">HB")

# command bytes (RTDE guide; ur-rtde include/ur_rtde/rtde.h enum RTDECommand)
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")

# struct codes per RTDE type
TYPE_FORMAT: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_V6 = "VECTOR6D"


def _output_types() -> dict[str, str]:
    t: dict[str, str] = {
        "timestamp": "DOUBLE",
        "target_q": _V6, "target_qd": _V6, "target_qdd": _V6, "target_current": _V6,
        "target_moment": _V6, "actual_q": _V6, "actual_qd": _V6, "actual_current": _V6,
        "actual_current_window": _V6, "actual_current_as_torque": _V6, "joint_control_output": _V6,
        "actual_TCP_pose": _V6, "actual_TCP_speed": _V6, "actual_TCP_force": _V6,
        "target_TCP_pose": _V6, "target_TCP_speed": _V6,
        "actual_digital_input_bits": "UINT64",
        "joint_temperatures": _V6,
        "actual_execution_time": "DOUBLE",
        "robot_mode": "INT32",
        "joint_mode": "VECTOR6INT32",
        "safety_mode": "INT32",
        "safety_status": "INT32",
        "actual_tool_accelerometer": "VECTOR3D",
        "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
        "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
        "actual_joint_voltage": _V6,
        "actual_digital_output_bits": "UINT64",
        "runtime_state": "UINT32",
        "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
        "robot_status_bits": "UINT32", "safety_status_bits": "UINT32", "analog_io_types": "UINT32",
        "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
        "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE",
        "io_current": "DOUBLE",
        "euromap67_input_bits": "UINT32", "euromap67_output_bits": "UINT32",
        "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
        "tool_mode": "UINT32", "tool_analog_input_types": "UINT32",
        "tool_analog_input0": "DOUBLE", "tool_analog_input1": "DOUBLE",
        "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE",
        "tcp_force_scalar": "DOUBLE",
        "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
        "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
        "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
        "payload": "DOUBLE", "payload_cog": "VECTOR3D", "payload_inertia": _V6,
        "script_control_line": "UINT32",
        "ft_raw_wrench": _V6,
        "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
        "time_scale_source": "INT32",
        "tcp_offset": _V6,
    }
    for i in range(128):
        t[f"output_bit_register_{i}"] = "BOOL"
        t[f"input_bit_register_{i}"] = "BOOL"
    for i in range(48):
        t[f"output_int_register_{i}"] = "INT32"
        t[f"output_double_register_{i}"] = "DOUBLE"
        t[f"input_int_register_{i}"] = "INT32"
        t[f"input_double_register_{i}"] = "DOUBLE"
    return t


def _input_types() -> dict[str, str]:
    t: dict[str, str] = {
        "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
        "external_force_torque": _V6,
    }
    for i in range(64, 128):
        t[f"input_bit_register_{i}"] = "BOOL"
    for i in range(48):
        t[f"input_int_register_{i}"] = "INT32"
        t[f"input_double_register_{i}"] = "DOUBLE"
    return t


OUTPUT_TYPES = _output_types()
INPUT_TYPES = _input_types()


class Recipe:
    """One set-up recipe: names, their RTDE types, and a compiled struct for the values."""

    def __init__(self, recipe_id: int, names: list[str], types: list[str], frequency: float = 0.0):
        self.id = recipe_id
        self.names = names
        self.types = types
        self.frequency = frequency
        self.divisor = 1  # send every n-th control tick (outputs)
        self.valid = recipe_id != 0
        fmt = ">" + "".join(TYPE_FORMAT[t] for t in types) if self.valid else ">"
        self.struct = struct.Struct(fmt)

    def pack(self, values: dict[str, Any]) -> bytes:
        flat: list[Any] = []
        for name, kind in zip(self.names, self.types, strict=True):
            v = values.get(name, 0)
            if kind.startswith("VECTOR"):
                flat.extend(v if v != 0 else [0] * int(kind[6]))
            else:
                flat.append(v)
        body = bytes([self.id]) + self.struct.pack(*flat)
        return frame(DATA_PACKAGE, body)

    def unpack(self, body: bytes) -> dict[str, Any]:
        """Values of a data package body after the recipe id byte."""
        flat = self.struct.unpack(body)
        out: dict[str, Any] = {}
        i = 0
        for name, kind in zip(self.names, self.types, strict=True):
            if kind.startswith("VECTOR"):
                n = int(kind[6])
                out[name] = list(flat[i : i + n])
                i += n
            else:
                out[name] = flat[i]
                i += 1
        return out


def frame(command: int, body: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(body), command) + body


def split_names(payload: bytes) -> list[str]:
    """The comma-separated variable names of an O or I request. ur-rtde ends the list with a comma
    (``output_name + ","`` in ``sendOutputSetup``), so an empty last name is not a variable."""
    names = payload.decode("ascii", errors="replace").split(",")
    if names and names[-1] == "":
        names.pop()
    return [n.strip() for n in names]


def resolve_types(names: Iterable[str], table: dict[str, str], in_use: set[str] = frozenset()) -> list[str]:
    out = []
    for n in names:
        if n in in_use:
            out.append("IN_USE")
        else:
            out.append(table.get(n, "NOT_FOUND"))
    return out


def parse_frames(buffer: bytearray) -> list[tuple[int, bytes]]:
    """Remove and return every complete frame in ``buffer`` as (command, body)."""
    frames = []
    while len(buffer) >= HEADER.size:
        size, command = HEADER.unpack_from(buffer, 0)
        if size < HEADER.size:
            raise ValueError(f"RTDE frame with impossible size {size}")
        if len(buffer) < size:
            break
        frames.append((command, bytes(buffer[HEADER.size : size])))
        del buffer[:size]
    return frames
