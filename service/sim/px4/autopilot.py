"""The simulated PX4 autopilot: MAVLink in, MAVLink out, kinematics in between.

`Px4Autopilot` is synchronous and does no I/O: the shell hands it decoded pymavlink messages
with the simulated time and sends whatever it returns. Mutable state lives in the instance
(a simulator is one long-lived thing), but every input arrives as an argument, time
included, so a run is reproducible from its inputs and a seed.

PX4 v1.16 behaviours reproduced, because the service must cope with them:
- Mode commands can be ACCEPTED and then not happen (`mode_reject_probability`): the flight
  mode stays and a STATUSTEXT follows a few ms later. Telemetry is the only truth.
- HEARTBEAT is 1 Hz, so the flight mode a client sees lags the vehicle by up to a second.
- OFFBOARD needs setpoints in the last 0.5 s to be entered; when they stop for COM_OF_LOSS_T
  the vehicle falls back to COM_OBL_RC_ACT (0 Position: without RC it sinks at
  MPC_LAND_SPEED; 5 Hold) and re-enters OFFBOARD by itself once setpoints return.
- A mission upload resets the current item to 0; starting the mission continues from the
  current item; at the end "Mission finished, loitering" and Hold. Pause is Hold.
- Hold loiters at the braking point, and the velocity loop's lag overshoots it a little.
- Auto-disarm after landing (COM_DISARM_LAND) and when not taking off (COM_DISARM_PRFLT).
"""

# Command, message and builder handlers share one signature each so that the dispatch tables
# at the end of Px4Autopilot can hold them; many ignore the time or the output list.
# ruff: noqa: ARG002

from __future__ import annotations

import contextlib
import math
import random
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Final

from pymavlink.dialects.v20 import common as mavlink

from service.sim.px4 import telemetry as tm
from service.sim.px4.geo import GeoPoint, geo_to_ne, ned_to_geo
from service.sim.px4.kinematics import (
    GRAVITY_M_S2,
    KinematicLimits,
    KinematicState,
    Vec3,
    VelocityCommand,
    approach_velocity,
    braking_point,
    euler_from_quaternion,
    quaternion_from_euler,
    step,
    wrap_pi,
)
from service.sim.px4.mission import (
    CMD_DO_CHANGE_SPEED,
    CMD_NAV_DELAY,
    CMD_NAV_LAND,
    CMD_NAV_LOITER_TIME,
    CMD_NAV_LOITER_UNLIM,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    MISSION_TYPE_MISSION,
    POSITION_COMMANDS,
    MissionItem,
    MissionStore,
    TransferReply,
)
from service.sim.px4.modes import (
    MANUAL_MODES,
    MODE_FLAG_CUSTOM_MODE_ENABLED,
    FlightMode,
    LandedState,
    base_mode,
    decode_custom_mode,
    encode_custom_mode,
)
from service.sim.px4.params import ParamTable, ParamType, decode_bytewise, encode_bytewise

Message = Any  # a pymavlink MAVLink_message; pymavlink ships no type information

# MAV_RESULT
RESULT_ACCEPTED: Final = 0
RESULT_TEMPORARILY_REJECTED: Final = 1
RESULT_DENIED: Final = 2
RESULT_UNSUPPORTED: Final = 3
RESULT_FAILED: Final = 4

# MAV_SEVERITY
SEVERITY_CRITICAL: Final = 2
SEVERITY_WARNING: Final = 4
SEVERITY_NOTICE: Final = 5
SEVERITY_INFO: Final = 6

# MAV_CMD handled directly.
CMD_DO_SET_MODE: Final = 176
CMD_DO_SET_HOME: Final = 179
CMD_DO_REPOSITION: Final = 192
CMD_DO_PAUSE_CONTINUE: Final = 193
CMD_DO_SET_MISSION_CURRENT: Final = 224
CMD_MISSION_START: Final = 300
CMD_COMPONENT_ARM_DISARM: Final = 400
CMD_GET_MESSAGE_INTERVAL: Final = 510
CMD_SET_MESSAGE_INTERVAL: Final = 511
CMD_REQUEST_MESSAGE: Final = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES: Final = 520

FORCE_MAGIC: Final = 21196
_STATUSTEXT_BYTES: Final = 50
INT32_MAX: Final = 2**31 - 1

_GLOBAL_FRAMES: Final = frozenset({0, 3, 5, 6, 10, 11})
_LOCAL_FRAMES: Final = frozenset({1, 7, 8, 9})

#: OFFBOARD is refused unless a setpoint arrived this recently (PX4's offboard check).
OFFBOARD_FRESH_S: Final = 0.5
#: Ground contact this long counts as landed (PX4's land detector takes about as long).
LAND_DETECT_S: Final = 0.3
#: A vehicle this close to home on RTL lands without climbing (PX4's RTL cone, simplified).
RTL_LAND_DIRECTLY_M: Final = 5.0

# COM_OBL_RC_ACT: the offboard-loss fallback. Terminate/Disarm are not simulated: they land.
_LOSS_ACTIONS: Final[Mapping[int, FlightMode]] = {
    0: FlightMode.POSCTL,
    1: FlightMode.ALTCTL,
    2: FlightMode.MANUAL,
    3: FlightMode.RTL,
    4: FlightMode.LAND,
    5: FlightMode.HOLD,
    6: FlightMode.LAND,
    7: FlightMode.LAND,
}

_SENSORS: Final = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

_CAPABILITIES: Final = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
#: v1.16.0 release, packed as PX4 does: major, minor, patch, type (255 = release).
_FLIGHT_SW_VERSION: Final = (1 << 24) | (16 << 16) | (0 << 8) | 255


#: Where PX4 SITL puts its vehicle by default (Zurich, Irchel park).
PX4_SITL_HOME: Final = GeoPoint(47.397742, 8.545594, 488.0)


@dataclass(frozen=True)
class AutopilotSettings:
    """Everything the autopilot needs that is not a PX4 parameter."""

    home: GeoPoint = PX4_SITL_HOME
    params: Mapping[str, float] = field(default_factory=dict)
    rc_available: bool = False
    mode_reject_probability: float = 0.0
    mode_reject_delay_s: float = 0.005
    seed: int = 0
    stream_rates_hz: Mapping[int, float] = field(default_factory=lambda: dict(tm.DEFAULT_RATES_HZ))
    velocity_time_constant_s: float = 0.25
    system_id: int = 1
    component_id: int = 1


@dataclass(frozen=True)
class AttitudeDeg:
    """Euler attitude, degrees; yaw clockwise from north."""

    roll_deg: float
    pitch_deg: float
    yaw_deg: float


@dataclass(frozen=True)
class VehicleTruth:
    """Ground truth of the simulated vehicle at `t_s` (simulated seconds since start)."""

    t_s: float
    position_ned_m: Vec3
    velocity_ned_m_s: Vec3
    acceleration_ned_m_s2: Vec3
    attitude: AttitudeDeg
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    mode: FlightMode
    armed: bool
    landed_state: LandedState
    mission_current: int
    mission_count: int
    mission_finished: bool
    battery_remaining_pct: float
    valid: bool = True

    @property
    def in_air(self) -> bool:
        """True unless on the ground."""
        return self.landed_state is not LandedState.ON_GROUND

    @property
    def speed_xy_m_s(self) -> float:
        """Horizontal ground speed."""
        return math.hypot(self.velocity_ned_m_s[0], self.velocity_ned_m_s[1])


@dataclass(frozen=True)
class OffboardSetpoint:
    """The latest offboard setpoint, in NED unless `velocity_in_body` (rotated by yaw)."""

    position_xy_m: tuple[float, float] | None = None
    position_down_m: float | None = None
    velocity_xy_m_s: tuple[float, float] | None = None
    velocity_down_m_s: float | None = None
    velocity_in_body: bool = False
    accel_ned_m_s2: Vec3 | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    attitude_rpy_rad: Vec3 | None = None
    thrust: float | None = None


@dataclass(frozen=True)
class _Command:
    """COMMAND_LONG or COMMAND_INT, with x/y as degrees when the frame is global."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None
    src_system: int
    src_component: int


@dataclass(frozen=True)
class _Pending:
    due_s: float
    message: Message


class Px4Autopilot:
    """A PX4 multicopter as seen over MAVLink. Not thread-safe: one caller at a time."""

    def __init__(self, settings: AutopilotSettings | None = None) -> None:
        self.settings = settings or AutopilotSettings()
        self.params = ParamTable(self.settings.params)
        self.kin = KinematicState()
        self.origin = self.settings.home
        self.home_ned_m: Vec3 = (0.0, 0.0, 0.0)
        self.mode = FlightMode.HOLD
        self.armed = False
        self.landed = True
        self.rc_available = self.settings.rc_available
        self.missions = MissionStore()
        self.mission_current = 0
        self.mission_started = False
        self.mission_finished = False
        self.battery_pct = 100.0
        self.setpoints_blocked = False
        self._rng = random.Random(self.settings.seed)
        self._streams = tm.StreamScheduler(self.settings.stream_rates_hz)
        self._pending: list[_Pending] = []
        self._now_s = 0.0
        self._ground_contact_s = 0.0
        self._landed_since_s = 0.0
        self._armed_at_s = 0.0
        self._flew_since_arming = False
        self._hold_target: Vec3 = (0.0, 0.0, 0.0)
        self._hold_speed_m_s: float | None = None
        self._hold_yaw_rad: float | None = None
        self._takeoff_target: Vec3 = (0.0, 0.0, 0.0)
        self._land_xy: tuple[float, float] = (0.0, 0.0)
        self._rtl_phase = "land"
        self._rtl_alt_m = 0.0
        self._speed_override_m_s: float | None = None
        self._item_arrived_s: float | None = None
        self._item_anchor: Vec3 | None = None
        self._mission_climb_first = False
        self._offboard_sp: OffboardSetpoint | None = None
        self._offboard_sp_t_s: float | None = None
        self._offboard_failsafe_mode: FlightMode | None = None
        self._last_mission_current_sent: tuple[int, int] | None = None
        self._statustext_id = 0

    # ------------------------------------------------------------------ public API

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        """React to one received message; returns the replies to send now."""
        self._now_s = now_s
        if not self._addressed_to_us(msg):
            return []
        kind = msg.get_type()
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return []
        return handler(self, msg, now_s)

    def step(self, now_s: float, dt_s: float) -> list[Message]:
        """Advance physics and logic to `now_s`; returns events and the telemetry now due."""
        self._now_s = now_s
        out: list[Message] = []
        self.missions.expire(now_s)
        if self.missions.replaced:
            self.missions.replaced = False
            self._on_mission_replaced(out)
        self._check_offboard_loss(now_s, out)
        command = self._control(now_s, out)
        on_ground = self._update_ground(command, now_s, dt_s, out)
        limits = self.limits()
        self.kin = step(self.kin, command, limits, dt_s, on_ground=on_ground)
        self._update_battery(dt_s)
        self._auto_disarm(now_s, out)
        out.extend(self._due_pending(now_s))
        current = (self.mission_current, len(self.missions.items()))
        if current != self._last_mission_current_sent:
            out.append(self._msg_mission_current())
        for msg_id in self._streams.due(now_s):
            built = self.build_message(msg_id, now_s)
            if built is not None:
                out.append(built)
        return out

    def pilot_set_mode(self, mode: FlightMode, now_s: float) -> list[Message]:
        """Switch mode as a pilot on the RC would: always possible, and the pilot has RC."""
        self._now_s = now_s
        self.rc_available = True
        out: list[Message] = []
        self._set_mode(mode, now_s, out, cause="pilot")
        return out

    def truth(self, now_s: float) -> VehicleTruth:
        """Immutable snapshot of the vehicle."""
        geo = self.geo()
        n, e, d = self.kin.position_ned_m
        return VehicleTruth(
            t_s=now_s,
            position_ned_m=(n, e, d),
            velocity_ned_m_s=self.kin.velocity_ned_m_s,
            acceleration_ned_m_s2=self.kin.acceleration_ned_m_s2,
            attitude=AttitudeDeg(
                math.degrees(self.kin.roll_rad),
                math.degrees(self.kin.pitch_rad),
                math.degrees(self.kin.yaw_rad),
            ),
            lat_deg=geo.lat_deg,
            lon_deg=geo.lon_deg,
            alt_amsl_m=geo.alt_amsl_m,
            relative_alt_m=self.relative_alt_m(),
            mode=self.mode,
            armed=self.armed,
            landed_state=self.landed_state(),
            mission_current=self.mission_current,
            mission_count=len(self.missions.items()),
            mission_finished=self.mission_finished,
            battery_remaining_pct=self.battery_pct,
        )

    def limits(self) -> KinematicLimits:
        """Kinematic limits from the live parameters."""
        p = self.params.get
        return KinematicLimits(
            max_speed_xy_m_s=p("MPC_XY_VEL_MAX"),
            max_speed_up_m_s=p("MPC_Z_VEL_MAX_UP"),
            max_speed_down_m_s=p("MPC_Z_VEL_MAX_DN"),
            max_accel_xy_m_s2=p("MPC_ACC_HOR"),
            max_accel_z_m_s2=p("MPC_ACC_HOR"),
            max_yaw_rate_rad_s=math.radians(p("MPC_YAWRAUTO_MAX")),
            velocity_time_constant_s=self.settings.velocity_time_constant_s,
        )

    def geo(self) -> GeoPoint:
        """Global position of the vehicle."""
        n, e, d = self.kin.position_ned_m
        return ned_to_geo(self.origin, n, e, d)

    def home_geo(self) -> GeoPoint:
        """Global position of home."""
        return ned_to_geo(self.origin, *self.home_ned_m)

    def relative_alt_m(self) -> float:
        """Height above home."""
        return self.home_ned_m[2] - self.kin.position_ned_m[2]

    def landed_state(self) -> LandedState:
        """EXTENDED_SYS_STATE.landed_state as PX4's land detector would report it."""
        if self.landed:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is FlightMode.LAND or (
            self.mode is FlightMode.RTL and self._rtl_phase == "land"
        ):
            return LandedState.LANDING
        if self.mode is FlightMode.MISSION:
            item = self._current_item()
            if self._mission_climb_first or (item is not None and item.command == CMD_NAV_TAKEOFF):
                return LandedState.TAKEOFF
            if item is not None and item.command == CMD_NAV_LAND and self._item_arrived_s:
                return LandedState.LANDING
        return LandedState.IN_AIR

    # ------------------------------------------------------------------ receiving

    def _addressed_to_us(self, msg: Message) -> bool:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.settings.system_id, self.settings.component_id):
            return False  # our own traffic echoed back
        # Same system id, other component is normal: a companion computer (MAVSDK's
        # COMPANION_COMPUTER is sys 1, comp 195) lives on the vehicle it talks to.
        target_system = getattr(msg, "target_system", 0)
        if target_system not in (0, self.settings.system_id):
            return False
        target_component = getattr(msg, "target_component", 0)
        return bool(target_component in (0, self.settings.component_id))

    def _on_command_long(self, msg: Message, now_s: float) -> list[Message]:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6)
        cmd = _Command(
            msg.command,
            (*params, msg.param7),
            None,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        return self._on_command(cmd, now_s)

    def _on_command_int(self, msg: Message, now_s: float) -> list[Message]:
        # x/y are degE7 in global frames, 1e-4 m in local ones, plain integers otherwise.
        scale = 1e-7 if msg.frame in _GLOBAL_FRAMES else 1e-4 if msg.frame in _LOCAL_FRAMES else 1.0
        x = math.nan if msg.x == INT32_MAX else msg.x * scale
        y = math.nan if msg.y == INT32_MAX else msg.y * scale
        cmd = _Command(
            msg.command,
            (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z),
            msg.frame,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        return self._on_command(cmd, now_s)

    def _on_command(self, cmd: _Command, now_s: float) -> list[Message]:
        out: list[Message] = []
        handler = self._COMMANDS.get(cmd.command)
        result = RESULT_UNSUPPORTED if handler is None else handler(self, cmd, now_s, out)
        ack = mavlink.MAVLink_command_ack_message(
            cmd.command, result, 0, 0, cmd.src_system, cmd.src_component
        )
        return [ack, *out]

    # ------------------------------------------------------------------ commands

    def _cmd_arm_disarm(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        arm = cmd.params[0] >= 0.5
        forced = _as_int(cmd.params[1]) == FORCE_MAGIC
        if arm:
            if self.armed:
                return RESULT_ACCEPTED
            if not self.landed:
                return RESULT_DENIED
            if not forced:
                reason = self._arming_denied_reason(now_s)
                if reason is not None:
                    self._statustext(out, SEVERITY_CRITICAL, f"Arming denied: {reason}")
                    return RESULT_DENIED
            self.armed = True
            self._armed_at_s = now_s
            self._flew_since_arming = False
            self._statustext(out, SEVERITY_INFO, "Armed by external command")
            return RESULT_ACCEPTED
        if not self.armed:
            return RESULT_ACCEPTED
        if not (self.landed or forced):
            self._statustext(out, SEVERITY_CRITICAL, "Disarming denied: not landed")
            return RESULT_DENIED
        self._disarm(out, "Disarmed by external command")
        return RESULT_ACCEPTED

    def _arming_denied_reason(self, now_s: float) -> str | None:
        if self.mode in (FlightMode.RTL, FlightMode.LAND):
            return f"{self.mode} mode"
        if self.mode in MANUAL_MODES and not self.rc_available:
            return "no manual control input"
        if self.mode is FlightMode.OFFBOARD and not self._offboard_fresh(now_s):
            return "no offboard signal"
        if self.mode is FlightMode.MISSION and not self.missions.items():
            return "no valid mission"
        return None

    def _cmd_takeoff(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        if not self.armed:
            self._statustext(out, SEVERITY_CRITICAL, "Takeoff denied: not armed")
            return RESULT_DENIED
        alt_amsl = cmd.params[6]
        if math.isfinite(alt_amsl):
            rel = alt_amsl - self.home_geo().alt_amsl_m
        else:
            rel = self.params.get("MIS_TAKEOFF_ALT")
        rel = max(rel, self.relative_alt_m())
        n, e, _ = self.kin.position_ned_m
        target = (n, e, self.home_ned_m[2] - rel)
        return self._request_mode(FlightMode.TAKEOFF, now_s, out, takeoff_target=target)

    def _cmd_land(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        return self._request_mode(FlightMode.LAND, now_s, out)

    def _cmd_rtl(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        return self._request_mode(FlightMode.RTL, now_s, out)

    def _cmd_set_mode(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        if not _as_int(cmd.params[0], 0) & MODE_FLAG_CUSTOM_MODE_ENABLED:
            return RESULT_UNSUPPORTED
        mode = decode_custom_mode(_as_int(cmd.params[1], 0), _as_int(cmd.params[2], 0))
        if mode is None:
            return RESULT_UNSUPPORTED
        return self._request_mode(mode, now_s, out)

    def _cmd_reposition(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        if not self.armed:
            return RESULT_DENIED
        speed, _flags, _, yaw, lat, lon, alt = cmd.params
        n, e, d = self.kin.position_ned_m
        if math.isfinite(lat) and math.isfinite(lon) and not (lat == 0 and lon == 0):
            n, e = geo_to_ne(self.origin, lat, lon)
        if math.isfinite(alt):
            if cmd.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, 6):
                d = self.home_ned_m[2] - alt
            else:
                d = self.origin.alt_amsl_m - alt
        # PX4 switches to Hold with the new target; MAVSDK always sets CHANGE_MODE anyway.
        return self._request_mode(
            FlightMode.HOLD,
            now_s,
            out,
            hold_target=(n, e, min(d, 0.0)),
            hold_speed_m_s=speed if speed > 0 else None,
            hold_yaw_rad=yaw if math.isfinite(yaw) else None,
        )

    def _cmd_mission_start(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        first = cmd.params[0]
        items = self.missions.items()
        if math.isfinite(first) and 0 <= int(first) < len(items):
            self.mission_current = int(first)
        return self._request_mode(FlightMode.MISSION, now_s, out)

    def _cmd_pause_continue(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        if cmd.params[0] < 0.5:
            return self._request_mode(FlightMode.HOLD, now_s, out)
        return self._request_mode(FlightMode.MISSION, now_s, out)

    def _cmd_set_mission_current(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        seq = _as_int(cmd.params[0])
        if seq < 0:
            seq = self.mission_current
        if not self._set_mission_current(seq):
            return RESULT_DENIED
        out.append(self._msg_mission_current())
        return RESULT_ACCEPTED

    def _cmd_change_speed(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        speed = cmd.params[1]
        if speed > 0:
            self._speed_override_m_s = speed
            if self.mode is FlightMode.HOLD:
                self._hold_speed_m_s = speed
        return RESULT_ACCEPTED

    def _cmd_set_home(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        if cmd.params[0] >= 0.5:
            n, e, _ = self.kin.position_ned_m
            self.home_ned_m = (n, e, 0.0)
        else:
            lat, lon, alt = cmd.params[4], cmd.params[5], cmd.params[6]
            if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)):
                return RESULT_DENIED
            n, e = geo_to_ne(self.origin, lat, lon)
            self.home_ned_m = (n, e, self.origin.alt_amsl_m - alt)
        out.append(self._msg_home_position(now_s))
        return RESULT_ACCEPTED

    def _cmd_set_message_interval(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        msg_id = _as_int(cmd.params[0])
        if not self._streams.set_interval(msg_id, cmd.params[1], now_s):
            return RESULT_DENIED
        return RESULT_ACCEPTED

    def _cmd_get_message_interval(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        msg_id = _as_int(cmd.params[0])
        if not self._streams.supports(msg_id):
            return RESULT_DENIED
        interval = self._streams.interval_s(msg_id)
        interval_us = -1 if interval is None else round(interval * 1e6)
        out.append(mavlink.MAVLink_message_interval_message(msg_id, interval_us))
        return RESULT_ACCEPTED

    def _cmd_request_message(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        built = self.build_message(_as_int(cmd.params[0]), now_s)
        if built is None:
            return RESULT_UNSUPPORTED
        out.append(built)
        return RESULT_ACCEPTED

    def _cmd_request_capabilities(self, cmd: _Command, now_s: float, out: list[Message]) -> int:
        out.append(self.build_message(tm.MSG_AUTOPILOT_VERSION, now_s))
        return RESULT_ACCEPTED

    # ------------------------------------------------------------------ mode logic

    def _request_mode(
        self,
        mode: FlightMode,
        now_s: float,
        out: list[Message],
        **entry: Any,
    ) -> int:
        """A mode change asked for over MAVLink: check PX4's conditions, then switch."""
        reason = self._mode_denied_reason(mode, now_s)
        if reason is not None:
            self._statustext(
                out, SEVERITY_CRITICAL, f"Switching to {mode} is not possible: {reason}"
            )
            return RESULT_DENIED
        if self._rng_says_reject():
            # PX4 v1.16 acks first and decides later; the client sees ACCEPTED and no change.
            text = f"Mode change to {mode} rejected"
            for chunk in self._statustext_chunks(SEVERITY_WARNING, text):
                self._later(now_s + self.settings.mode_reject_delay_s, chunk)
            return RESULT_ACCEPTED
        self._set_mode(mode, now_s, out, cause="command", **entry)
        return RESULT_ACCEPTED

    def _rng_says_reject(self) -> bool:
        p = self.settings.mode_reject_probability
        return p > 0.0 and self._rng.random() < p

    def _mode_denied_reason(self, mode: FlightMode, now_s: float) -> str | None:
        if mode in MANUAL_MODES and not self.rc_available:
            return "no manual control input"
        if mode is FlightMode.OFFBOARD and not self._offboard_fresh(now_s):
            return "no offboard signal"
        if mode is FlightMode.MISSION and not self.missions.items():
            return "no valid mission"
        return None

    def _set_mode(
        self,
        mode: FlightMode,
        now_s: float,
        out: list[Message],
        *,
        cause: str,
        takeoff_target: Vec3 | None = None,
        hold_target: Vec3 | None = None,
        hold_speed_m_s: float | None = None,
        hold_yaw_rad: float | None = None,
    ) -> None:
        """Switch mode and run its entry action. `cause` "failsafe" keeps the re-entry armed."""
        if cause != "failsafe":
            self._offboard_failsafe_mode = None
        previous = self.mode
        if previous is mode is FlightMode.HOLD and hold_target is None:
            return  # PX4 ignores a switch to the current mode; a goto in progress goes on
        self.mode = mode
        limits = self.limits()
        n, e, _ = self.kin.position_ned_m
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.ALTCTL, FlightMode.READY):
            if hold_target is not None:
                self._hold_target = hold_target
            elif self.landed:
                self._hold_target = (n, e, 0.0)
            else:
                self._hold_target = braking_point(self.kin, limits)
            self._hold_speed_m_s = hold_speed_m_s
            self._hold_yaw_rad = hold_yaw_rad
        elif mode is FlightMode.TAKEOFF:
            rel = self.params.get("MIS_TAKEOFF_ALT")
            self._takeoff_target = takeoff_target or (n, e, self.home_ned_m[2] - rel)
        elif mode is FlightMode.LAND:
            bn, be, _ = braking_point(self.kin, limits)
            self._land_xy = (bn, be)
        elif mode is FlightMode.RTL:
            self._enter_rtl()
        elif mode is FlightMode.MISSION:
            self._enter_mission()
        if mode is not FlightMode.MISSION and previous is FlightMode.MISSION:
            self._item_arrived_s = None

    def _enter_rtl(self) -> None:
        n, e, _ = self.kin.position_ned_m
        hn, he, _ = self.home_ned_m
        if self.landed or math.hypot(n - hn, e - he) < RTL_LAND_DIRECTLY_M:
            self._rtl_phase = "land"
            self._land_xy = (n, e) if self.landed else (hn, he)
            return
        self._rtl_alt_m = max(self.relative_alt_m(), self.params.get("RTL_RETURN_ALT"))
        self._rtl_phase = "climb"
        self._hold_target = (n, e, self.home_ned_m[2] - self._rtl_alt_m)

    def _enter_mission(self) -> None:
        items = self.missions.items()
        self.mission_current = min(self.mission_current, max(len(items) - 1, 0))
        self.mission_started = True
        self.mission_finished = False
        self._item_arrived_s = None
        self._item_anchor = None
        self._mission_climb_first = self.landed

    def _offboard_fresh(self, now_s: float) -> bool:
        return self._offboard_sp_t_s is not None and now_s - self._offboard_sp_t_s <= min(
            OFFBOARD_FRESH_S, self.params.get("COM_OF_LOSS_T")
        )

    def _check_offboard_loss(self, now_s: float, out: list[Message]) -> None:
        if self.mode is not FlightMode.OFFBOARD:
            return
        timeout = self.params.get("COM_OF_LOSS_T")
        if self._offboard_sp_t_s is not None and now_s - self._offboard_sp_t_s <= timeout:
            return
        action = int(self.params.get("COM_OBL_RC_ACT"))
        fallback = _LOSS_ACTIONS.get(action, FlightMode.HOLD)
        self._statustext(out, SEVERITY_CRITICAL, f"Failsafe: offboard signal lost, {fallback}")
        self._set_mode(fallback, now_s, out, cause="failsafe")
        self._offboard_failsafe_mode = fallback

    # ------------------------------------------------------------------ control

    def _control(self, now_s: float, out: list[Message]) -> VelocityCommand:
        limits = self.limits()
        pos = self.kin.position_ned_m
        if not self.armed:
            # Motors off: a vehicle that is not on the ground comes down.
            return VelocityCommand((0.0, 0.0, 0.0 if self.landed else limits.max_speed_down_m_s))
        mode = self.mode
        if mode in (FlightMode.HOLD, FlightMode.READY):
            return self._fly_to(self._hold_target, self._hold_speed_m_s, self._hold_yaw_rad)
        if mode is FlightMode.TAKEOFF:
            target = self._takeoff_target
            cmd = self._fly_to(target, None, None, max_up=self.params.get("MPC_TKO_SPEED"))
            if -pos[2] >= -target[2] - self.params.get("NAV_MC_ALT_RAD"):
                self._set_mode(FlightMode.HOLD, now_s, out, cause="auto", hold_target=target)
            return cmd
        if mode is FlightMode.LAND:
            return self._descend(self._land_xy)
        if mode is FlightMode.RTL:
            return self._rtl(limits)
        if mode is FlightMode.MISSION:
            return self._mission(now_s, out)
        if mode is FlightMode.OFFBOARD:
            return self._offboard(limits)
        # Manual modes: centred sticks hold; without RC PX4 sinks at the land speed.
        if not self.rc_available:
            return VelocityCommand((0.0, 0.0, self.params.get("MPC_LAND_SPEED")))
        if mode is FlightMode.POSCTL:
            return self._fly_to(self._hold_target, None, None)
        vn, ve, _ = (0.0, 0.0, 0.0)
        if mode is FlightMode.ALTCTL:
            _, _, vd = approach_velocity(pos, (pos[0], pos[1], self._hold_target[2]), limits)
            return VelocityCommand((vn, ve, vd))
        return VelocityCommand((vn, ve, 0.0))

    def _cruise(self, speed_m_s: float | None = None) -> float:
        if speed_m_s is None:
            speed_m_s = self._speed_override_m_s or self.params.get("MPC_XY_CRUISE")
        return min(speed_m_s, self.params.get("MPC_XY_VEL_MAX"))

    def _fly_to(
        self,
        target: Vec3,
        speed_m_s: float | None,
        yaw_rad: float | None,
        *,
        max_up: float | None = None,
        end_speed_m_s: float = 0.0,
    ) -> VelocityCommand:
        pos = self.kin.position_ned_m
        if self.landed and target[2] > -0.3:
            return VelocityCommand((0.0, 0.0, 0.0))  # nowhere to go but the ground we are on
        v = approach_velocity(
            pos,
            target,
            self.limits(),
            max_speed_xy_m_s=self._cruise(speed_m_s),
            max_speed_up_m_s=max_up,
            end_speed_xy_m_s=end_speed_m_s,
        )
        if yaw_rad is None:
            yaw_rad = self._heading_to(target)
        return VelocityCommand(v, yaw_rad=yaw_rad)

    def _heading_to(self, target: Vec3) -> float | None:
        """Face the direction of travel (PX4's MPC_YAW_MODE 0) when far enough to matter."""
        dn = target[0] - self.kin.position_ned_m[0]
        de = target[1] - self.kin.position_ned_m[1]
        if math.hypot(dn, de) < 2.0:
            return None
        return math.atan2(de, dn)

    def _land_speed_m_s(self) -> float:
        alt = self.relative_alt_m()
        p = self.params.get
        fast, slow = p("MPC_Z_VEL_MAX_DN"), p("MPC_LAND_SPEED")
        alt1, alt2 = p("MPC_LAND_ALT1"), p("MPC_LAND_ALT2")
        if alt >= alt1:
            return fast
        if alt <= alt2 or alt1 <= alt2:
            return slow
        return slow + (fast - slow) * (alt - alt2) / (alt1 - alt2)

    def _descend(self, xy: tuple[float, float]) -> VelocityCommand:
        pos = self.kin.position_ned_m
        vn, ve, _ = approach_velocity(
            pos, (xy[0], xy[1], pos[2]), self.limits(), max_speed_xy_m_s=self._cruise()
        )
        return VelocityCommand((vn, ve, self._land_speed_m_s()))

    def _rtl(self, limits: KinematicLimits) -> VelocityCommand:
        pos = self.kin.position_ned_m
        hn, he, hd = self.home_ned_m
        if self._rtl_phase == "climb":
            target = (self._hold_target[0], self._hold_target[1], hd - self._rtl_alt_m)
            if abs(pos[2] - target[2]) < 0.5:
                self._rtl_phase = "return"
            return self._fly_to(target, None, None)
        if self._rtl_phase == "return":
            target = (hn, he, hd - self._rtl_alt_m)
            if math.hypot(pos[0] - hn, pos[1] - he) < self.params.get("NAV_ACC_RAD"):
                self._rtl_phase = "land"
                self._land_xy = (hn, he)
            return self._fly_to(target, None, None)
        return self._descend(self._land_xy)

    def _offboard(self, limits: KinematicLimits) -> VelocityCommand:
        sp = self._offboard_sp
        pos = self.kin.position_ned_m
        vel = self.kin.velocity_ned_m_s
        if sp is None:
            return VelocityCommand((0.0, 0.0, 0.0))
        yaw = self.kin.yaw_rad
        if sp.attitude_rpy_rad is not None:
            roll, pitch, att_yaw = sp.attitude_rpy_rad
            a_fwd, a_right = -GRAVITY_M_S2 * math.tan(pitch), GRAVITY_M_S2 * math.tan(roll)
            an = math.cos(yaw) * a_fwd - math.sin(yaw) * a_right
            ae = math.sin(yaw) * a_fwd + math.cos(yaw) * a_right
            thrust = 0.5 if sp.thrust is None else sp.thrust
            ad = (0.5 - thrust) / 0.5 * GRAVITY_M_S2
            return VelocityCommand(vel, yaw_rad=att_yaw, accel_ff_ned_m_s2=(an, ae, ad))
        vn = ve = vd = 0.0
        if sp.velocity_xy_m_s is not None:
            vx, vy = sp.velocity_xy_m_s
            if sp.velocity_in_body:
                vn = math.cos(yaw) * vx - math.sin(yaw) * vy
                ve = math.sin(yaw) * vx + math.cos(yaw) * vy
            else:
                vn, ve = vx, vy
        if sp.velocity_down_m_s is not None:
            vd = sp.velocity_down_m_s
        if sp.position_xy_m is not None or sp.position_down_m is not None:
            tn, te = sp.position_xy_m if sp.position_xy_m is not None else (pos[0], pos[1])
            td = sp.position_down_m if sp.position_down_m is not None else pos[2]
            pn, pe, pd = approach_velocity(pos, (tn, te, td), limits)
            if sp.position_xy_m is not None:
                vn, ve = vn + pn, ve + pe
            if sp.position_down_m is not None:
                vd += pd
        accel = sp.accel_ned_m_s2 or (0.0, 0.0, 0.0)
        if (
            sp.accel_ned_m_s2 is not None
            and sp.velocity_xy_m_s is None
            and sp.position_xy_m is None
        ):
            # Acceleration-only: hold the current velocity and push with the feed-forward.
            vn, ve = vel[0], vel[1]
            if sp.velocity_down_m_s is None and sp.position_down_m is None:
                vd = vel[2]
        return VelocityCommand(
            (vn, ve, vd),
            yaw_rad=sp.yaw_rad,
            yaw_rate_rad_s=sp.yaw_rate_rad_s,
            accel_ff_ned_m_s2=accel,
        )

    # ------------------------------------------------------------------ mission execution

    def _current_item(self) -> MissionItem | None:
        items = self.missions.items()
        if 0 <= self.mission_current < len(items):
            return items[self.mission_current]
        return None

    def _item_target(self, item: MissionItem) -> Vec3:
        if self._item_anchor is None:
            self._item_anchor = self.kin.position_ned_m
        n, e, d = self._item_anchor
        if item.has_position:
            n, e = geo_to_ne(self.origin, item.lat_deg, item.lon_deg)
        rel = item.altitude_rel_home_m(self.home_geo().alt_amsl_m)
        if rel is not None and item.command != CMD_NAV_LAND:
            d = self.home_ned_m[2] - rel
        return (n, e, min(d, 0.0))

    def _mission(self, now_s: float, out: list[Message]) -> VelocityCommand:
        item = self._current_item()
        if item is None:
            self._finish_mission(now_s, out)
            return self._fly_to(self._hold_target, None, None)
        cmd = item.command
        if cmd not in POSITION_COMMANDS and cmd not in (CMD_NAV_DELAY, CMD_NAV_RETURN_TO_LAUNCH):
            if cmd == CMD_DO_CHANGE_SPEED and item.param2 > 0:
                self._speed_override_m_s = item.param2
            self._advance_mission(now_s, out)  # DO_* items act at once
            return self._hold_here()
        if cmd == CMD_NAV_RETURN_TO_LAUNCH:
            self._advance_mission(now_s, out, then=FlightMode.RTL)
            return self._hold_here()
        if cmd == CMD_NAV_DELAY:
            if self._item_arrived_s is None:
                self._item_arrived_s = now_s
                self._item_anchor = self.kin.position_ned_m
            if now_s - self._item_arrived_s >= max(item.param1, 0.0):
                self._advance_mission(now_s, out)
            return self._fly_to(self._item_anchor or self.kin.position_ned_m, None, None)

        target = self._item_target(item)
        pos = self.kin.position_ned_m
        if self._mission_climb_first:
            climb_to = -max(self.params.get("MIS_TAKEOFF_ALT"), -target[2])
            if cmd == CMD_NAV_TAKEOFF:
                climb_to = target[2]
            if pos[2] > climb_to + self.params.get("NAV_MC_ALT_RAD"):
                return self._fly_to((pos[0], pos[1], climb_to), None, None)
            self._mission_climb_first = False

        if cmd == CMD_NAV_LAND:
            if self._item_arrived_s is None:
                if math.hypot(target[0] - pos[0], target[1] - pos[1]) < self.params.get(
                    "NAV_ACC_RAD"
                ):
                    self._item_arrived_s = now_s
                return self._fly_to((target[0], target[1], pos[2]), None, None)
            if self.landed:
                self._advance_mission(now_s, out)
            return self._descend((target[0], target[1]))

        radius = (
            item.param2
            if cmd == CMD_NAV_WAYPOINT and item.param2 > 0
            else self.params.get("NAV_ACC_RAD")
        )
        dist_xy = math.hypot(target[0] - pos[0], target[1] - pos[1])
        reached = dist_xy <= radius and abs(target[2] - pos[2]) <= self.params.get("NAV_MC_ALT_RAD")
        if cmd == CMD_NAV_TAKEOFF:
            reached = abs(target[2] - pos[2]) <= self.params.get("NAV_MC_ALT_RAD")
        if reached and self._item_arrived_s is None:
            self._item_arrived_s = now_s
        hold_s = item.param1 if cmd in (CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME) else 0.0
        if (
            self._item_arrived_s is not None
            and cmd != CMD_NAV_LOITER_UNLIM
            and now_s - self._item_arrived_s >= max(hold_s, 0.0)
        ):
            self._advance_mission(now_s, out)
        yaw = (
            math.radians(item.param4)
            if cmd == CMD_NAV_WAYPOINT and math.isfinite(item.param4)
            else None
        )
        end_speed = 0.0
        if cmd == CMD_NAV_WAYPOINT and hold_s <= 0.0 and self._next_is_waypoint():
            end_speed = 0.5 * self._cruise()
        max_up = self.params.get("MPC_TKO_SPEED") if cmd == CMD_NAV_TAKEOFF else None
        return self._fly_to(target, None, yaw, max_up=max_up, end_speed_m_s=end_speed)

    def _next_is_waypoint(self) -> bool:
        items = self.missions.items()
        nxt = self.mission_current + 1
        return nxt < len(items) and items[nxt].command == CMD_NAV_WAYPOINT

    def _hold_here(self) -> VelocityCommand:
        return (
            VelocityCommand((0.0, 0.0, 0.0))
            if self.landed
            else self._fly_to(braking_point(self.kin, self.limits()), None, None)
        )

    def _advance_mission(
        self, now_s: float, out: list[Message], then: FlightMode | None = None
    ) -> None:
        out.append(mavlink.MAVLink_mission_item_reached_message(self.mission_current))
        self._item_arrived_s = None
        self._item_anchor = None
        if self.mission_current + 1 >= len(self.missions.items()):
            self._finish_mission(now_s, out, then=then)
            return
        self.mission_current += 1
        if then is not None:
            self._set_mode(then, now_s, out, cause="mission")

    def _finish_mission(
        self, now_s: float, out: list[Message], then: FlightMode | None = None
    ) -> None:
        self.mission_finished = True
        if then is not None:
            self._set_mode(then, now_s, out, cause="mission")
            return
        self._statustext(out, SEVERITY_INFO, "Mission finished, loitering")
        self._set_mode(FlightMode.HOLD, now_s, out, cause="mission")

    def _set_mission_current(self, seq: int) -> bool:
        items = self.missions.items()
        if not 0 <= seq < len(items):
            return False
        self.mission_current = seq
        self.mission_finished = False
        self._item_arrived_s = None
        self._item_anchor = None
        return True

    def _on_mission_replaced(self, out: list[Message]) -> None:
        self.mission_current = 0
        self.mission_started = False
        self.mission_finished = False
        self._item_arrived_s = None
        self._item_anchor = None
        if self.mode is FlightMode.MISSION:
            if self.missions.items():
                self.mission_started = True
            else:
                self._set_mode(FlightMode.HOLD, self._now_s, out, cause="mission")

    # ------------------------------------------------------------------ ground, disarm, battery

    def _update_ground(
        self, command: VelocityCommand, now_s: float, dt_s: float, out: list[Message]
    ) -> bool:
        """Land detector and lift-off; returns whether the vehicle is pinned to the ground."""
        if self.landed:
            if self.armed and command.velocity_ned_m_s[2] < -0.2:
                self.landed = False
                self._flew_since_arming = True
                self._ground_contact_s = 0.0
                return False
            return True
        touching = self.kin.position_ned_m[2] >= -0.02 and command.velocity_ned_m_s[2] >= 0.0
        self._ground_contact_s = self._ground_contact_s + dt_s if touching else 0.0
        if self._ground_contact_s >= LAND_DETECT_S:
            self.landed = True
            self._landed_since_s = now_s
            if self.armed:
                self._statustext(out, SEVERITY_INFO, "Landing detected")
            return True
        return False

    def _auto_disarm(self, now_s: float, out: list[Message]) -> None:
        if not (self.armed and self.landed):
            return
        if self._flew_since_arming:
            timeout, since, why = (
                self.params.get("COM_DISARM_LAND"),
                self._landed_since_s,
                "landing",
            )
        else:
            timeout = self.params.get("COM_DISARM_PRFLT")
            since, why = max(self._armed_at_s, self._landed_since_s), "auto preflight disarming"
        if timeout > 0 and now_s - since >= timeout:
            self._disarm(out, f"Disarmed by {why}")

    def _disarm(self, out: list[Message], text: str) -> None:
        self.armed = False
        self._offboard_failsafe_mode = None
        self._statustext(out, SEVERITY_INFO, text)

    def _update_battery(self, dt_s: float) -> None:
        if self.armed and not self.landed:
            self.battery_pct = max(self.battery_pct - 0.05 * dt_s, 0.0)

    # ------------------------------------------------------------------ offboard input

    def _accept_setpoint(self, sp: OffboardSetpoint, now_s: float, out: list[Message]) -> None:
        if self.setpoints_blocked:
            return
        self._offboard_sp = sp
        self._offboard_sp_t_s = now_s
        if (
            self._offboard_failsafe_mode is not None
            and self.mode is self._offboard_failsafe_mode
            and self.armed
        ):
            self._statustext(out, SEVERITY_INFO, "Offboard signal regained, resuming Offboard")
            self._set_mode(FlightMode.OFFBOARD, now_s, out, cause="failsafe")
            self._offboard_failsafe_mode = None

    def _on_position_target_local(self, msg: Message, now_s: float) -> list[Message]:
        frame = msg.coordinate_frame
        body = frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
        if (
            frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
            and not body
        ):
            return []
        mask = msg.type_mask
        sp = _parse_common_mask(mask, msg)
        pos = self.kin.position_ned_m
        yaw = self.kin.yaw_rad
        if sp.position_xy_m is not None:
            x, y = sp.position_xy_m
            if body:
                x, y = (
                    pos[0] + math.cos(yaw) * x - math.sin(yaw) * y,
                    pos[1] + math.sin(yaw) * x + math.cos(yaw) * y,
                )
            elif frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
                x, y = pos[0] + x, pos[1] + y
            sp = replace(sp, position_xy_m=(x, y))
        if sp.position_down_m is not None and frame != mavlink.MAV_FRAME_LOCAL_NED:
            sp = replace(sp, position_down_m=pos[2] + sp.position_down_m)
        sp = replace(sp, velocity_in_body=body)
        out: list[Message] = []
        self._accept_setpoint(sp, now_s, out)
        return out

    def _on_position_target_global(self, msg: Message, now_s: float) -> list[Message]:
        frame = msg.coordinate_frame
        if frame not in (5, 6, 11):  # GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT, GLOBAL_TERRAIN_ALT_INT
            return []
        sp = _parse_common_mask(msg.type_mask, msg, global_position=True)
        if sp.position_xy_m is not None:
            sp = replace(
                sp, position_xy_m=geo_to_ne(self.origin, msg.lat_int * 1e-7, msg.lon_int * 1e-7)
            )
        if sp.position_down_m is not None:
            alt = msg.alt
            down = self.origin.alt_amsl_m - alt if frame == 5 else self.home_ned_m[2] - alt
            sp = replace(sp, position_down_m=down)
        out: list[Message] = []
        self._accept_setpoint(sp, now_s, out)
        return out

    def _on_attitude_target(self, msg: Message, now_s: float) -> list[Message]:
        mask = msg.type_mask
        attitude = None
        if not mask & 128:
            q = tuple(msg.q)
            if abs(sum(c * c for c in q) - 1.0) < 0.1:
                attitude = euler_from_quaternion(q)
        yaw_rate = None if mask & 4 else msg.body_yaw_rate
        thrust = None if mask & 64 else msg.thrust
        if attitude is None:
            attitude = (0.0, 0.0, self.kin.yaw_rad)
        sp = OffboardSetpoint(attitude_rpy_rad=attitude, thrust=thrust, yaw_rate_rad_s=yaw_rate)
        out: list[Message] = []
        self._accept_setpoint(sp, now_s, out)
        return out

    # ------------------------------------------------------------------ params

    def _param_value(self, name: str) -> Message:
        spec = self.params.spec(name)
        raw = encode_bytewise(self.params.get(name), spec.type)
        return mavlink.MAVLink_param_value_message(
            name.encode(), raw, int(spec.type), len(self.params), self.params.index(name)
        )

    def _on_param_request_read(self, msg: Message, now_s: float) -> list[Message]:
        name = msg.param_id if msg.param_index < 0 else self.params.name_at(msg.param_index)
        if not name or name not in self.params:
            return []  # PX4 stays silent about unknown names; the client times out
        return [self._param_value(name)]

    def _on_param_request_list(self, msg: Message, now_s: float) -> list[Message]:
        return [self._param_value(name) for name in self.params]

    def _on_param_set(self, msg: Message, now_s: float) -> list[Message]:
        name = msg.param_id
        if name not in self.params:
            return []
        their_type = ParamType.REAL32 if msg.param_type == ParamType.REAL32 else ParamType.INT32
        value = decode_bytewise(msg.param_value, their_type)
        with contextlib.suppress(ValueError):  # PX4 keeps the old value and echoes it
            self.params.set(name, value)
        return [self._param_value(name)]

    # ------------------------------------------------------------------ mission protocol

    def _mission_reply(self, reply: TransferReply | None, msg: Message) -> list[Message]:
        if reply is None:
            return []
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if reply.kind == "request":
            return [
                mavlink.MAVLink_mission_request_int_message(
                    sysid, compid, reply.seq, reply.mission_type
                )
            ]
        if reply.kind == "ack":
            return [
                mavlink.MAVLink_mission_ack_message(
                    sysid, compid, int(reply.result), reply.mission_type
                )
            ]
        if reply.kind == "count":
            return [
                mavlink.MAVLink_mission_count_message(
                    sysid, compid, reply.count, reply.mission_type
                )
            ]
        item = reply.item
        assert item is not None
        current = (
            1
            if item.mission_type == MISSION_TYPE_MISSION and item.seq == self.mission_current
            else 0
        )
        return [
            mavlink.MAVLink_mission_item_int_message(
                sysid,
                compid,
                item.seq,
                item.frame,
                item.command,
                current,
                item.autocontinue,
                item.param1,
                item.param2,
                item.param3,
                item.param4,
                item.x,
                item.y,
                item.z,
                item.mission_type,
            )
        ]

    def _on_mission_count(self, msg: Message, now_s: float) -> list[Message]:
        reply = self.missions.on_count(
            msg.count, msg.mission_type, msg.get_srcSystem(), msg.get_srcComponent(), now_s
        )
        return self._mission_reply(reply, msg)

    def _on_mission_item_int(self, msg: Message, now_s: float) -> list[Message]:
        item = MissionItem(
            seq=msg.seq,
            frame=msg.frame,
            command=msg.command,
            current=msg.current,
            autocontinue=msg.autocontinue,
            param1=msg.param1,
            param2=msg.param2,
            param3=msg.param3,
            param4=msg.param4,
            x=msg.x,
            y=msg.y,
            z=msg.z,
            mission_type=msg.mission_type,
        )
        return self._mission_reply(self.missions.on_item(item, now_s), msg)

    def _on_mission_request_list(self, msg: Message, now_s: float) -> list[Message]:
        return self._mission_reply(self.missions.on_request_list(msg.mission_type), msg)

    def _on_mission_request_int(self, msg: Message, now_s: float) -> list[Message]:
        return self._mission_reply(self.missions.on_request_item(msg.seq, msg.mission_type), msg)

    def _on_mission_clear_all(self, msg: Message, now_s: float) -> list[Message]:
        return self._mission_reply(self.missions.on_clear(msg.mission_type), msg)

    def _on_mission_set_current(self, msg: Message, now_s: float) -> list[Message]:
        self._set_mission_current(msg.seq)
        return [self._msg_mission_current()]

    # ------------------------------------------------------------------ misc protocol

    def _on_timesync(self, msg: Message, now_s: float) -> list[Message]:
        if msg.tc1 != 0:
            return []
        return [mavlink.MAVLink_timesync_message(round(now_s * 1e9), msg.ts1)]

    def _on_ping(self, msg: Message, now_s: float) -> list[Message]:
        if msg.target_system != 0:
            return []  # a reply to someone else's ping
        return [
            mavlink.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
            )
        ]

    # ------------------------------------------------------------------ outgoing helpers

    def _statustext(self, out: list[Message], severity: int, text: str) -> None:
        out.extend(self._statustext_chunks(severity, text))

    def _statustext_chunks(self, severity: int, text: str) -> list[Message]:
        """STATUSTEXT, split into 50-byte chunks with an id when longer (MAVLink 2 style)."""
        data = text.encode()
        if len(data) < _STATUSTEXT_BYTES:
            return [mavlink.MAVLink_statustext_message(severity, data, 0, 0)]
        self._statustext_id = self._statustext_id % 65535 + 1
        # A text that exactly fills its last chunk needs an empty one to mark the end.
        chunks = [
            data[i : i + _STATUSTEXT_BYTES] for i in range(0, len(data) + 1, _STATUSTEXT_BYTES)
        ]
        return [
            mavlink.MAVLink_statustext_message(severity, chunk, self._statustext_id, seq)
            for seq, chunk in enumerate(chunks)
        ]

    def _later(self, due_s: float, message: Message) -> None:
        self._pending.append(_Pending(due_s, message))

    def _due_pending(self, now_s: float) -> list[Message]:
        due = [p.message for p in self._pending if p.due_s <= now_s]
        self._pending = [p for p in self._pending if p.due_s > now_s]
        return due

    # ------------------------------------------------------------------ telemetry builders

    def build_message(self, msg_id: int, now_s: float) -> Message | None:
        """The message `msg_id` as the vehicle would stream it now, None if not produced."""
        builder = self._BUILDERS.get(msg_id)
        return None if builder is None else builder(self, now_s)

    def heartbeat(self) -> Message:
        """HEARTBEAT of the autopilot."""
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            base_mode(self.mode, armed=self.armed),
            encode_custom_mode(self.mode),
            state,
            3,
        )

    def _msg_heartbeat(self, now_s: float) -> Message:
        return self.heartbeat()

    def _msg_sys_status(self, now_s: float) -> Message:
        sensors = _SENSORS
        if self.rc_available:
            sensors |= mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        voltage_mv, current_ca = self._battery_electrics()
        return mavlink.MAVLink_sys_status_message(
            sensors,
            sensors,
            sensors,
            250,
            voltage_mv,
            current_ca,
            round(self.battery_pct),
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _battery_electrics(self) -> tuple[int, int]:
        cell_v = 3.5 + 0.7 * self.battery_pct / 100.0
        current_a = 12.0 if (self.armed and not self.landed) else (1.0 if self.armed else 0.3)
        return round(4 * cell_v * 1000), round(current_a * 100)

    def _time_boot_ms(self, now_s: float) -> int:
        return int(now_s * 1000) & 0xFFFFFFFF

    def _msg_attitude(self, now_s: float) -> Message:
        k = self.kin
        return mavlink.MAVLink_attitude_message(
            self._time_boot_ms(now_s),
            k.roll_rad,
            k.pitch_rad,
            k.yaw_rad,
            k.roll_rate_rad_s,
            k.pitch_rate_rad_s,
            k.yaw_rate_rad_s,
        )

    def _msg_attitude_quaternion(self, now_s: float) -> Message:
        k = self.kin
        w, x, y, z = quaternion_from_euler(k.roll_rad, k.pitch_rad, k.yaw_rad)
        return mavlink.MAVLink_attitude_quaternion_message(
            self._time_boot_ms(now_s),
            w,
            x,
            y,
            z,
            k.roll_rate_rad_s,
            k.pitch_rate_rad_s,
            k.yaw_rate_rad_s,
            [0.0, 0.0, 0.0, 0.0],
        )

    def _msg_local_position(self, now_s: float) -> Message:
        (n, e, d), (vn, ve, vd) = self.kin.position_ned_m, self.kin.velocity_ned_m_s
        return mavlink.MAVLink_local_position_ned_message(
            self._time_boot_ms(now_s), n, e, d, vn, ve, vd
        )

    def _heading_cdeg(self) -> int:
        return round(math.degrees(self.kin.yaw_rad) % 360.0 * 100) % 36000

    def _msg_global_position(self, now_s: float) -> Message:
        geo = self.geo()
        vn, ve, vd = self.kin.velocity_ned_m_s
        return mavlink.MAVLink_global_position_int_message(
            self._time_boot_ms(now_s),
            round(geo.lat_deg * 1e7),
            round(geo.lon_deg * 1e7),
            round(geo.alt_amsl_m * 1000),
            round(self.relative_alt_m() * 1000),
            _i16(vn * 100),
            _i16(ve * 100),
            _i16(vd * 100),
            self._heading_cdeg(),
        )

    def _msg_gps_raw(self, now_s: float) -> Message:
        geo = self.geo()
        vn, ve, _ = self.kin.velocity_ned_m_s
        speed = math.hypot(vn, ve)
        cog = (
            round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000 if speed > 0.2 else 65535
        )
        return mavlink.MAVLink_gps_raw_int_message(
            round(now_s * 1e6),
            mavlink.GPS_FIX_TYPE_3D_FIX,
            round(geo.lat_deg * 1e7),
            round(geo.lon_deg * 1e7),
            round(geo.alt_amsl_m * 1000),
            80,
            120,
            round(speed * 100),
            cog,
            12,
            round((geo.alt_amsl_m + 47.0) * 1000),
            500,
            800,
            200,
            0,
            0,
        )

    def _msg_vfr_hud(self, now_s: float) -> Message:
        vn, ve, vd = self.kin.velocity_ned_m_s
        speed = math.hypot(vn, ve)
        throttle = 0 if not self.armed else (50 if not self.landed else 10)
        return mavlink.MAVLink_vfr_hud_message(
            speed,
            speed,
            round(math.degrees(self.kin.yaw_rad)) % 360,
            throttle,
            self.geo().alt_amsl_m,
            -vd,
        )

    def _msg_altitude(self, now_s: float) -> Message:
        amsl = self.geo().alt_amsl_m
        agl = -self.kin.position_ned_m[2]
        return mavlink.MAVLink_altitude_message(
            round(now_s * 1e6), amsl, amsl, agl, self.relative_alt_m(), agl, agl
        )

    def _msg_battery(self, now_s: float) -> Message:
        voltage_mv, current_ca = self._battery_electrics()
        cell = voltage_mv // 4
        voltages = [cell] * 4 + [65535] * 6
        consumed_mah = round((100.0 - self.battery_pct) / 100.0 * 5000)
        return mavlink.MAVLink_battery_status_message(
            0,
            mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            32767,
            voltages,
            current_ca,
            consumed_mah,
            -1,
            round(self.battery_pct),
            0,
            mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0],
            0,
            0,
        )

    def _msg_home_position(self, now_s: float) -> Message:
        home = self.home_geo()
        hn, he, hd = self.home_ned_m
        return mavlink.MAVLink_home_position_message(
            round(home.lat_deg * 1e7),
            round(home.lon_deg * 1e7),
            round(home.alt_amsl_m * 1000),
            hn,
            he,
            hd,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            round(now_s * 1e6),
        )

    def _msg_extended_sys_state(self, now_s: float) -> Message:
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, int(self.landed_state())
        )

    def _msg_mission_current(self, now_s: float | None = None) -> Message:
        items = self.missions.items()
        self._last_mission_current_sent = (self.mission_current, len(items))
        if not items:
            state, total = mavlink.MISSION_STATE_NO_MISSION, 65535
        elif self.mission_finished:
            state, total = mavlink.MISSION_STATE_COMPLETE, len(items)
        elif self.mode is FlightMode.MISSION:
            state, total = mavlink.MISSION_STATE_ACTIVE, len(items)
        elif self.mission_started:
            state, total = mavlink.MISSION_STATE_PAUSED, len(items)
        else:
            state, total = mavlink.MISSION_STATE_NOT_STARTED, len(items)
        in_mission = 1 if self.mode is FlightMode.MISSION else 2
        return mavlink.MAVLink_mission_current_message(
            self.mission_current, total, state, in_mission
        )

    def _msg_autopilot_version(self, now_s: float) -> Message:
        git = [0x31, 0x36, 0x30, 0x73, 0x69, 0x6D, 0x00, 0x00]
        return mavlink.MAVLink_autopilot_version_message(
            _CAPABILITIES,
            _FLIGHT_SW_VERSION,
            _FLIGHT_SW_VERSION,
            0,
            0,
            git,
            git,
            [0] * 8,
            0,
            0,
            0x5349444553544550,
            [0] * 18,
        )

    # ------------------------------------------------------------------ dispatch tables

    _HANDLERS: Final[dict[str, Callable[[Px4Autopilot, Message, float], list[Message]]]] = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_POSITION_TARGET_LOCAL_NED": _on_position_target_local,
        "SET_POSITION_TARGET_GLOBAL_INT": _on_position_target_global,
        "SET_ATTITUDE_TARGET": _on_attitude_target,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_SET": _on_param_set,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_ITEM_INT": _on_mission_item_int,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST_INT": _on_mission_request_int,
        "MISSION_REQUEST": _on_mission_request_int,
        "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "MISSION_SET_CURRENT": _on_mission_set_current,
        "TIMESYNC": _on_timesync,
        "PING": _on_ping,
    }

    _COMMANDS: Final[dict[int, Callable[[Px4Autopilot, _Command, float, list[Message]], int]]] = {
        CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        CMD_NAV_TAKEOFF: _cmd_takeoff,
        CMD_NAV_LAND: _cmd_land,
        CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        CMD_DO_SET_MODE: _cmd_set_mode,
        CMD_DO_REPOSITION: _cmd_reposition,
        CMD_MISSION_START: _cmd_mission_start,
        CMD_DO_PAUSE_CONTINUE: _cmd_pause_continue,
        CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
        CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        CMD_DO_SET_HOME: _cmd_set_home,
        CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        CMD_REQUEST_MESSAGE: _cmd_request_message,
        CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_capabilities,
    }

    _BUILDERS: Final[dict[int, Callable[[Px4Autopilot, float], Message]]] = {
        tm.MSG_HEARTBEAT: _msg_heartbeat,
        tm.MSG_SYS_STATUS: _msg_sys_status,
        tm.MSG_GPS_RAW_INT: _msg_gps_raw,
        tm.MSG_ATTITUDE: _msg_attitude,
        tm.MSG_ATTITUDE_QUATERNION: _msg_attitude_quaternion,
        tm.MSG_LOCAL_POSITION_NED: _msg_local_position,
        tm.MSG_GLOBAL_POSITION_INT: _msg_global_position,
        tm.MSG_MISSION_CURRENT: _msg_mission_current,
        tm.MSG_VFR_HUD: _msg_vfr_hud,
        tm.MSG_ALTITUDE: _msg_altitude,
        tm.MSG_BATTERY_STATUS: _msg_battery,
        tm.MSG_AUTOPILOT_VERSION: _msg_autopilot_version,
        tm.MSG_HOME_POSITION: _msg_home_position,
        tm.MSG_EXTENDED_SYS_STATE: _msg_extended_sys_state,
    }


def _as_int(value: float, default: int = -1) -> int:
    """A command parameter as an integer; MAVSDK sends NaN for parameters it leaves unset."""
    return round(value) if math.isfinite(value) else default


def _i16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


def _parse_common_mask(
    mask: int, msg: Message, *, global_position: bool = False
) -> OffboardSetpoint:
    """SET_POSITION_TARGET_* type_mask: bits 0-2 position, 3-5 velocity, 6-8 accel, 10 yaw, 11 rate.

    Horizontal axes count only as a pair, as PX4 treats them. Positions are left raw for the
    caller to place in the right frame.
    """

    def used(bit: int) -> bool:
        return not mask & (1 << bit)

    x = y = 0.0 if global_position else None
    sp = OffboardSetpoint()
    if used(0) and used(1):
        if global_position:
            sp = replace(sp, position_xy_m=(0.0, 0.0))
        else:
            x, y = msg.x, msg.y
            sp = replace(sp, position_xy_m=(x, y))
    if used(2):
        sp = replace(sp, position_down_m=0.0 if global_position else msg.z)
    if used(3) and used(4):
        sp = replace(sp, velocity_xy_m_s=(msg.vx, msg.vy))
    if used(5):
        sp = replace(sp, velocity_down_m_s=msg.vz)
    if used(6) and used(7) and used(8) and not mask & (1 << 9):
        sp = replace(sp, accel_ned_m_s2=(msg.afx, msg.afy, msg.afz))
    if used(10) and math.isfinite(msg.yaw):
        sp = replace(sp, yaw_rad=wrap_pi(msg.yaw))
    if used(11) and math.isfinite(msg.yaw_rate):
        sp = replace(sp, yaw_rate_rad_s=msg.yaw_rate)
    return sp
