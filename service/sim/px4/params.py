"""The PX4 parameters the simulator honours, and PX4's bytewise MAVLink encoding of them.

PX4 sends an INT32 parameter as its four bytes reinterpreted as the float PARAM_VALUE field
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); MAVSDK decodes it that way for PX4 and
reports WrongType if the type byte disagrees, so both the bytes and the type must be right.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Final


class ParamType(enum.IntEnum):
    """MAV_PARAM_TYPE values PX4 uses."""

    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its type and PX4 v1.16's default."""

    name: str
    type: ParamType
    default: float


#: What the simulator reads. Defaults are PX4 v1.16's unless a comment says otherwise.
PARAM_SPECS: Final[tuple[ParamSpec, ...]] = (
    ParamSpec("CAL_ACC0_ID", ParamType.INT32, 1310988),
    ParamSpec("CAL_GYRO0_ID", ParamType.INT32, 1310988),
    ParamSpec("CAL_MAG0_ID", ParamType.INT32, 197388),
    ParamSpec("COM_DISARM_LAND", ParamType.REAL32, 2.0),
    ParamSpec("COM_DISARM_PRFLT", ParamType.REAL32, 10.0),
    # 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold (6 Terminate, 7 Disarm).
    ParamSpec("COM_OBL_RC_ACT", ParamType.INT32, 0),
    ParamSpec("COM_OF_LOSS_T", ParamType.REAL32, 1.0),
    ParamSpec("MIS_TAKEOFF_ALT", ParamType.REAL32, 2.5),
    ParamSpec("MPC_ACC_HOR", ParamType.REAL32, 3.0),
    ParamSpec("MPC_LAND_ALT1", ParamType.REAL32, 10.0),
    ParamSpec("MPC_LAND_ALT2", ParamType.REAL32, 5.0),
    ParamSpec("MPC_LAND_SPEED", ParamType.REAL32, 0.7),
    ParamSpec("MPC_TKO_SPEED", ParamType.REAL32, 1.5),
    ParamSpec("MPC_XY_CRUISE", ParamType.REAL32, 5.0),
    # PX4's default is 12; the simulated airframe tops out at 10 (configurable).
    ParamSpec("MPC_XY_VEL_MAX", ParamType.REAL32, 10.0),
    ParamSpec("MPC_YAWRAUTO_MAX", ParamType.REAL32, 60.0),
    ParamSpec("MPC_Z_VEL_MAX_DN", ParamType.REAL32, 1.5),
    ParamSpec("MPC_Z_VEL_MAX_UP", ParamType.REAL32, 3.0),
    ParamSpec("NAV_ACC_RAD", ParamType.REAL32, 2.0),
    ParamSpec("NAV_DLL_ACT", ParamType.INT32, 0),
    ParamSpec("NAV_MC_ALT_RAD", ParamType.REAL32, 0.8),
    ParamSpec("RTL_DESCEND_ALT", ParamType.REAL32, 30.0),
    ParamSpec("RTL_RETURN_ALT", ParamType.REAL32, 60.0),
    ParamSpec("SYS_AUTOSTART", ParamType.INT32, 4001),
    ParamSpec("SYS_HITL", ParamType.INT32, 0),
)


def encode_bytewise(value: float, param_type: ParamType) -> float:
    """The float PARAM_VALUE.param_value that carries `value` the way PX4 packs it."""
    if param_type is ParamType.INT32:
        packed: float = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return packed
    return float(value)


def decode_bytewise(raw: float, param_type: ParamType) -> float:
    """Inverse of `encode_bytewise`, for PARAM_SET from a client."""
    if param_type is ParamType.INT32:
        unpacked: int = struct.unpack("<i", struct.pack("<f", raw))[0]
        return float(unpacked)
    return float(raw)


class ParamTable:
    """Current parameter values, ordered by name as PX4 indexes them."""

    def __init__(self, overrides: Mapping[str, float] | None = None) -> None:
        self._specs = {spec.name: spec for spec in sorted(PARAM_SPECS, key=lambda s: s.name)}
        self._values = {name: spec.default for name, spec in self._specs.items()}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __iter__(self) -> Iterator[str]:
        return iter(self._specs)

    def get(self, name: str) -> float:
        """The current value; KeyError for a parameter the simulator does not have."""
        return self._values[name]

    def spec(self, name: str) -> ParamSpec:
        """Type and default of `name`."""
        return self._specs[name]

    def index(self, name: str) -> int:
        """PARAM_VALUE.param_index of `name`."""
        return list(self._specs).index(name)

    def name_at(self, index: int) -> str | None:
        """The parameter at `index`, None when out of range."""
        names = list(self._specs)
        return names[index] if 0 <= index < len(names) else None

    def set(self, name: str, value: float) -> float:
        """Store `value` (rounded for INT32, rejected if not finite) and return what is stored."""
        spec = self._specs.get(name)
        if spec is None:
            raise KeyError(f"unknown parameter {name!r}")
        if not math.isfinite(value):
            raise ValueError(f"parameter {name} must be finite, got {value}")
        stored = float(round(value)) if spec.type is ParamType.INT32 else float(value)
        self._values[name] = stored
        return stored
