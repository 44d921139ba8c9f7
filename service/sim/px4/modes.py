"""PX4 flight modes and how PX4 packs them into MAVLink's HEARTBEAT.custom_mode.

PX4 (src/modules/commander/px4_custom_mode.h) keeps a 32-bit union whose byte 2 is the main
mode and byte 3 the AUTO sub mode; MAVSDK decodes exactly these bytes
(`to_flight_mode_from_px4_mode`), so the numbers below must not drift.
"""

from __future__ import annotations

import enum
from typing import Final


class MainMode(enum.IntEnum):
    """PX4_CUSTOM_MAIN_MODE."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class AutoSubMode(enum.IntEnum):
    """PX4_CUSTOM_SUB_MODE_AUTO."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    RTGS = 7
    FOLLOW_TARGET = 8
    PRECLAND = 9


class FlightMode(enum.StrEnum):
    """The modes the simulator flies, named as PX4's commander prints them."""

    MANUAL = "MANUAL"
    STABILIZED = "STABILIZED"
    ACRO = "ACRO"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    READY = "AUTO.READY"
    TAKEOFF = "AUTO.TAKEOFF"
    HOLD = "AUTO.LOITER"
    MISSION = "AUTO.MISSION"
    RTL = "AUTO.RTL"
    LAND = "AUTO.LAND"
    OFFBOARD = "OFFBOARD"


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE, as EXTENDED_SYS_STATE carries it."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


_ENCODING: Final[dict[FlightMode, tuple[MainMode, int]]] = {
    FlightMode.MANUAL: (MainMode.MANUAL, 0),
    FlightMode.STABILIZED: (MainMode.STABILIZED, 0),
    FlightMode.ACRO: (MainMode.ACRO, 0),
    FlightMode.ALTCTL: (MainMode.ALTCTL, 0),
    FlightMode.POSCTL: (MainMode.POSCTL, 0),
    FlightMode.READY: (MainMode.AUTO, AutoSubMode.READY),
    FlightMode.TAKEOFF: (MainMode.AUTO, AutoSubMode.TAKEOFF),
    FlightMode.HOLD: (MainMode.AUTO, AutoSubMode.LOITER),
    FlightMode.MISSION: (MainMode.AUTO, AutoSubMode.MISSION),
    FlightMode.RTL: (MainMode.AUTO, AutoSubMode.RTL),
    FlightMode.LAND: (MainMode.AUTO, AutoSubMode.LAND),
    FlightMode.OFFBOARD: (MainMode.OFFBOARD, 0),
}
_DECODING: Final[dict[tuple[int, int], FlightMode]] = {
    (int(main), int(sub)): mode for mode, (main, sub) in _ENCODING.items()
}

#: Modes that only make sense with a pilot's sticks; PX4 refuses them from a GCS without RC.
MANUAL_MODES: Final[frozenset[FlightMode]] = frozenset(
    {
        FlightMode.MANUAL,
        FlightMode.STABILIZED,
        FlightMode.ACRO,
        FlightMode.ALTCTL,
        FlightMode.POSCTL,
    }
)

#: Friendlier names accepted by `parse_flight_mode` (what a pilot or a test would type).
_ALIASES: Final[dict[str, FlightMode]] = {
    "POSITION": FlightMode.POSCTL,
    "ALTITUDE": FlightMode.ALTCTL,
    "HOLD": FlightMode.HOLD,
    "LOITER": FlightMode.HOLD,
    "MISSION": FlightMode.MISSION,
    "RTL": FlightMode.RTL,
    "RETURN": FlightMode.RTL,
    "LAND": FlightMode.LAND,
    "TAKEOFF": FlightMode.TAKEOFF,
    "READY": FlightMode.READY,
}

# MAV_MODE_FLAG bits used in HEARTBEAT.base_mode.
MODE_FLAG_CUSTOM_MODE_ENABLED: Final = 1
MODE_FLAG_AUTO_ENABLED: Final = 4
MODE_FLAG_GUIDED_ENABLED: Final = 8
MODE_FLAG_STABILIZE_ENABLED: Final = 16
MODE_FLAG_MANUAL_INPUT_ENABLED: Final = 64
MODE_FLAG_SAFETY_ARMED: Final = 128


def encode_custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT.custom_mode for `mode`: main mode in byte 2, sub mode in byte 3."""
    main, sub = _ENCODING[mode]
    return (int(main) << 16) | (int(sub) << 24)


def decode_custom_mode(main_mode: int, sub_mode: int) -> FlightMode | None:
    """The mode a DO_SET_MODE asks for (param2 main, param3 sub), or None if we do not fly it.

    PX4 ignores the sub mode outside AUTO, so MAVSDK's 0 and any stray value both work.
    """
    if main_mode != MainMode.AUTO:
        sub_mode = 0
    return _DECODING.get((main_mode, sub_mode))


def decode_heartbeat_custom_mode(custom_mode: int) -> FlightMode | None:
    """Inverse of `encode_custom_mode`, for tests and log readers."""
    return decode_custom_mode((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


def base_mode(mode: FlightMode, *, armed: bool) -> int:
    """HEARTBEAT.base_mode as PX4's `get_mavlink_mode_state` sets it."""
    flags = MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= MODE_FLAG_SAFETY_ARMED
    if mode in MANUAL_MODES:
        flags |= MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode is not FlightMode.MANUAL:
            flags |= MODE_FLAG_STABILIZE_ENABLED
        if mode is FlightMode.POSCTL:
            flags |= MODE_FLAG_GUIDED_ENABLED
    else:
        flags |= MODE_FLAG_AUTO_ENABLED | MODE_FLAG_GUIDED_ENABLED | MODE_FLAG_STABILIZE_ENABLED
    return flags


def parse_flight_mode(name: str) -> FlightMode:
    """A mode from its PX4 name ("AUTO.LOITER", "POSCTL") or an alias ("HOLD", "POSITION").

    Raises ValueError naming the accepted spellings, so a typo in a test or CLI is obvious.
    """
    key = name.strip().upper()
    for mode in FlightMode:
        if key in (mode.value, mode.name):
            return mode
    if key in _ALIASES:
        return _ALIASES[key]
    accepted = sorted({m.value for m in FlightMode} | set(_ALIASES))
    raise ValueError(f"unknown flight mode {name!r}; expected one of {', '.join(accepted)}")
