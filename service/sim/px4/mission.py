"""Mission storage and the MAVLink mission transfer protocol, vehicle side.

Implements what MAVSDK's mission client drives (upload: COUNT -> REQUEST_INT* -> ACK;
download: REQUEST_LIST -> COUNT -> ITEM_INT* ; clear; set current). Only the MISSION type is
flown; geofence and rally uploads are accepted and kept so that a client uploading them
does not stall, but nothing reads them.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Final

# MAV_CMD values a mission may hold that the simulator interprets.
CMD_NAV_WAYPOINT: Final = 16
CMD_NAV_LOITER_UNLIM: Final = 17
CMD_NAV_LOITER_TIME: Final = 19
CMD_NAV_RETURN_TO_LAUNCH: Final = 20
CMD_NAV_LAND: Final = 21
CMD_NAV_TAKEOFF: Final = 22
CMD_NAV_DELAY: Final = 93
CMD_DO_CHANGE_SPEED: Final = 178

#: NAV commands with a position to fly to.
POSITION_COMMANDS: Final = frozenset(
    {CMD_NAV_WAYPOINT, CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TIME, CMD_NAV_LAND, CMD_NAV_TAKEOFF}
)

# MAV_FRAME values for mission positions.
FRAME_GLOBAL: Final = 0
FRAME_MISSION: Final = 2
FRAME_GLOBAL_RELATIVE_ALT: Final = 3
FRAME_GLOBAL_INT: Final = 5
FRAME_GLOBAL_RELATIVE_ALT_INT: Final = 6
FRAME_GLOBAL_TERRAIN_ALT_INT: Final = 11
RELATIVE_FRAMES: Final = frozenset(
    {FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT_INT, 10}
)
AMSL_FRAMES: Final = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_INT})

MAX_ITEMS: Final = 500

MISSION_TYPE_MISSION: Final = 0
MISSION_TYPE_ALL: Final = 255


class MissionResult(enum.IntEnum):
    """MAV_MISSION_RESULT values the vehicle sends in MISSION_ACK."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT as stored on the vehicle (x/y are degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = MISSION_TYPE_MISSION

    @property
    def has_position(self) -> bool:
        """True for NAV items whose x/y/z is a place (0/0 and NaN mean "here", as in PX4)."""
        return self.command in POSITION_COMMANDS and not (self.x == 0 and self.y == 0)

    @property
    def lat_deg(self) -> float:
        """x as degrees."""
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        """y as degrees."""
        return self.y * 1e-7

    def altitude_rel_home_m(self, home_alt_amsl_m: float) -> float | None:
        """z as metres above home, None when z is unset (NaN) or the frame is unknown."""
        if not math.isfinite(self.z):
            return None
        if self.frame in RELATIVE_FRAMES:
            return self.z
        if self.frame in AMSL_FRAMES:
            return self.z - home_alt_amsl_m
        return None


class _Upload:
    """An upload in progress: items arrive one by one in sequence."""

    def __init__(self, count: int, mission_type: int, sysid: int, compid: int, now_s: float):
        self.count = count
        self.mission_type = mission_type
        self.sysid = sysid
        self.compid = compid
        self.items: list[MissionItem] = []
        self.last_activity_s = now_s


@dataclass(frozen=True)
class TransferReply:
    """What the vehicle sends back: a request for an item, an ACK, a count or an item."""

    kind: str  # "request", "ack", "count", "item", "current"
    seq: int = 0
    result: MissionResult = MissionResult.ACCEPTED
    mission_type: int = MISSION_TYPE_MISSION
    count: int = 0
    item: MissionItem | None = None


class MissionStore:
    """The stored missions per type and the transfer protocol state.

    `replaced` is set when an upload of the flight mission completes, so the autopilot can
    reset its progress (PX4 restarts from item 0 on a new mission).
    """

    #: An upload that stops half-way is dropped after this long (PX4 uses ~5 s too).
    UPLOAD_TIMEOUT_S: Final = 5.0

    def __init__(self) -> None:
        self._missions: dict[int, tuple[MissionItem, ...]] = {}
        self._upload: _Upload | None = None
        self.replaced = False

    def items(self, mission_type: int = MISSION_TYPE_MISSION) -> tuple[MissionItem, ...]:
        """The stored items of `mission_type`."""
        return self._missions.get(mission_type, ())

    @property
    def uploading(self) -> bool:
        """True while an upload has started and not finished."""
        return self._upload is not None

    def expire(self, now_s: float) -> None:
        """Drop an upload nobody has continued for UPLOAD_TIMEOUT_S."""
        if self._upload and now_s - self._upload.last_activity_s > self.UPLOAD_TIMEOUT_S:
            self._upload = None

    def on_count(
        self, count: int, mission_type: int, sysid: int, compid: int, now_s: float
    ) -> TransferReply:
        """MISSION_COUNT: start (or restart) an upload."""
        if count > MAX_ITEMS:
            return TransferReply("ack", result=MissionResult.NO_SPACE, mission_type=mission_type)
        if count == 0:
            self._upload = None
            self._store(mission_type, ())
            return TransferReply("ack", mission_type=mission_type)
        self._upload = _Upload(count, mission_type, sysid, compid, now_s)
        return TransferReply("request", seq=0, mission_type=mission_type)

    def on_item(self, item: MissionItem, now_s: float) -> TransferReply | None:
        """MISSION_ITEM_INT during an upload: store it and ask for the next, or finish."""
        upload = self._upload
        if upload is None or item.mission_type != upload.mission_type:
            return None
        expected = len(upload.items)
        if item.seq < expected:
            # A retransmission of something we already have: ask again for what we need.
            return TransferReply("request", seq=expected, mission_type=upload.mission_type)
        if item.seq > expected:
            return TransferReply("request", seq=expected, mission_type=upload.mission_type)
        upload.items.append(item)
        upload.last_activity_s = now_s
        if len(upload.items) < upload.count:
            return TransferReply("request", seq=len(upload.items), mission_type=item.mission_type)
        self._upload = None
        self._store(upload.mission_type, tuple(upload.items))
        return TransferReply("ack", mission_type=upload.mission_type)

    def on_request_list(self, mission_type: int) -> TransferReply:
        """MISSION_REQUEST_LIST: start a download by telling the count."""
        return TransferReply(
            "count", count=len(self.items(mission_type)), mission_type=mission_type
        )

    def on_request_item(self, seq: int, mission_type: int) -> TransferReply:
        """MISSION_REQUEST_INT during a download."""
        items = self.items(mission_type)
        if not 0 <= seq < len(items):
            return TransferReply(
                "ack", result=MissionResult.INVALID_SEQUENCE, mission_type=mission_type
            )
        return TransferReply("item", seq=seq, item=items[seq], mission_type=mission_type)

    def on_clear(self, mission_type: int) -> TransferReply:
        """MISSION_CLEAR_ALL."""
        self._upload = None
        if mission_type == MISSION_TYPE_ALL:
            for kind in list(self._missions):
                self._store(kind, ())
        else:
            self._store(mission_type, ())
        return TransferReply("ack", mission_type=mission_type)

    def _store(self, mission_type: int, items: tuple[MissionItem, ...]) -> None:
        self._missions[mission_type] = items
        if mission_type == MISSION_TYPE_MISSION:
            self.replaced = True
