"""The sim's parameter table: each tunable declared once (name, default, range, unit, meaning).

Served over MAVLink's parameter protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET, answered with
PARAM_VALUE) with its type kept. The wire encoding of integers is the flavour's: PX4 sends the
int's bytes inside the float field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), ArduPilot
casts the value to float (PARAM_ENCODE_C_CAST).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT8 = mavlink.MAV_PARAM_TYPE_INT8
_INT_TYPES = {INT32: "<i", INT16: "<h", INT8: "<b"}


@dataclass(frozen=True)
class ParamDef:
    name: str  # at most 16 characters (MAVLink param_id)
    default: float
    type: int = REAL32
    min: float = -math.inf
    max: float = math.inf
    unit: str = ""
    description: str = ""


class ParamError(ValueError):
    pass


class ParamTable:
    """Values by name, in declaration order (the index PARAM_VALUE reports)."""

    def __init__(self, defs: list[ParamDef], bytewise: bool) -> None:
        self.defs = {d.name: d for d in defs}
        self.names = [d.name for d in defs]
        self.values = {d.name: float(d.default) for d in defs}
        self.bytewise = bytewise
        self.version = 0  # counts the sets, so what is derived from the values is derived again only after one

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def set(self, name: str, value: float) -> float:
        """Set a value, checked against its declaration; returns the value stored."""
        d = self.defs.get(name)
        if d is None:
            raise ParamError(f"unknown parameter {name}")
        if not math.isfinite(value) or not d.min <= value <= d.max:
            raise ParamError(f"{name} = {value} is outside [{d.min}, {d.max}] {d.unit}".rstrip())
        self.values[name] = float(round(value)) if d.type in _INT_TYPES else float(value)
        self.version += 1
        return self.values[name]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def wire_value(self, name: str) -> float:
        """The float that goes into PARAM_VALUE.param_value."""
        d, v = self.defs[name], self.values[name]
        if d.type in _INT_TYPES and self.bytewise:
            return struct.unpack("<f", struct.pack("<i", int(v)))[0]
        return v

    def from_wire(self, name: str, wire: float, wire_type: int) -> float:
        """Decode PARAM_SET.param_value; an int sent bytewise is read back from the float's bytes."""
        if wire_type in _INT_TYPES and self.bytewise:
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        return float(wire)
