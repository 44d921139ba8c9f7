"""Which telemetry streams the simulated PX4 sends, and when.

Rates are in simulated seconds, so a speed-up multiplies every stream's wall-clock rate.
Defaults follow PX4's `onboard` MAVLink mode (what SITL runs on port 14580), trimmed where PX4
goes above the simulator's 50 Hz physics (ATTITUDE is 100 Hz in PX4).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final

# MAVLink message ids of the streams.
MSG_HEARTBEAT: Final = 0
MSG_SYS_STATUS: Final = 1
MSG_GPS_RAW_INT: Final = 24
MSG_ATTITUDE: Final = 30
MSG_ATTITUDE_QUATERNION: Final = 31
MSG_LOCAL_POSITION_NED: Final = 32
MSG_GLOBAL_POSITION_INT: Final = 33
MSG_MISSION_CURRENT: Final = 42
MSG_VFR_HUD: Final = 74
MSG_ALTITUDE: Final = 141
MSG_BATTERY_STATUS: Final = 147
MSG_AUTOPILOT_VERSION: Final = 148
MSG_HOME_POSITION: Final = 242
MSG_EXTENDED_SYS_STATE: Final = 245

DEFAULT_RATES_HZ: Final[Mapping[int, float]] = {
    MSG_HEARTBEAT: 1.0,
    MSG_SYS_STATUS: 5.0,
    MSG_GPS_RAW_INT: 5.0,
    MSG_ATTITUDE: 20.0,
    MSG_ATTITUDE_QUATERNION: 50.0,
    MSG_LOCAL_POSITION_NED: 30.0,
    MSG_GLOBAL_POSITION_INT: 50.0,
    MSG_MISSION_CURRENT: 1.0,
    MSG_VFR_HUD: 10.0,
    MSG_ALTITUDE: 10.0,
    MSG_BATTERY_STATUS: 0.5,
    MSG_HOME_POSITION: 0.5,
    MSG_EXTENDED_SYS_STATE: 5.0,
}


class StreamScheduler:
    """Per-message intervals and next due times; SET_MESSAGE_INTERVAL edits them.

    Every stream the vehicle can produce has an entry, so a client can also turn on one that
    is off by default (rate 0 = off).
    """

    def __init__(self, rates_hz: Mapping[int, float]) -> None:
        self._defaults = dict(rates_hz)
        self._interval_s: dict[int, float | None] = {}
        self._next_s: dict[int, float] = {}
        for msg_id, rate in self._defaults.items():
            self._interval_s[msg_id] = 1.0 / rate if rate > 0 else None
            self._next_s[msg_id] = 0.0

    def supports(self, msg_id: int) -> bool:
        """True for messages the vehicle can stream."""
        return msg_id in self._defaults

    def interval_s(self, msg_id: int) -> float | None:
        """Current interval, None when the stream is off."""
        return self._interval_s.get(msg_id)

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """Apply SET_MESSAGE_INTERVAL: -1 off, 0 default, otherwise the interval in us.

        Returns False for a message that cannot be streamed.
        """
        if msg_id not in self._defaults:
            return False
        if interval_us < 0:
            self._interval_s[msg_id] = None
        elif interval_us == 0:
            rate = self._defaults[msg_id]
            self._interval_s[msg_id] = 1.0 / rate if rate > 0 else None
        else:
            self._interval_s[msg_id] = interval_us * 1e-6
        self._next_s[msg_id] = now_s
        return True

    def due(self, now_s: float) -> list[int]:
        """Streams due at `now_s`, each at most once per call; advances their schedule."""
        due: list[int] = []
        for msg_id, interval in self._interval_s.items():
            if interval is None or now_s + 1e-9 < self._next_s[msg_id]:
                continue
            due.append(msg_id)
            nxt = self._next_s[msg_id] + interval
            # After a stall, resume the cadence from now instead of bursting to catch up.
            self._next_s[msg_id] = nxt if nxt > now_s else now_s + interval
        return due
