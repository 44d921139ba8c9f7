"""Tests of the simulated PX4 vehicle: pure core without sockets, then real MAVSDK over UDP."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import math
import socket
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
from mavsdk.asyncio.plugins.offboard import (
    OffboardAsync,
    OffboardError,
    OffboardResult,
    VelocityBodyYawspeed,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode as MavsdkFlightMode
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from pymavlink.dialects.v20 import common as mavlink

from service.sim import vehicle as vehicle_cli
from service.sim.px4 import kinematics as kin
from service.sim.px4.autopilot import AutopilotSettings, Px4Autopilot
from service.sim.px4.geo import GeoPoint, geo_to_ne, ned_to_geo
from service.sim.px4.mission import MissionItem as StoredItem
from service.sim.px4.mission import MissionStore
from service.sim.px4.modes import (
    FlightMode,
    decode_heartbeat_custom_mode,
    encode_custom_mode,
    parse_flight_mode,
)
from service.sim.px4.params import ParamTable, ParamType, decode_bytewise, encode_bytewise
from service.sim.vehicle import OffboardLossAction, SimVehicle, SimVehicleConfig

T = TypeVar("T")
HOME = GeoPoint(47.397742, 8.545594, 488.0)
DT_S = 0.02

# ---------------------------------------------------------------------- pure: kinematics


def _run(
    state: kin.KinematicState,
    command: kin.VelocityCommand,
    limits: kin.KinematicLimits,
    seconds: float,
) -> list[kin.KinematicState]:
    states = [state]
    for _ in range(round(seconds / DT_S)):
        states.append(kin.step(states[-1], command, limits, DT_S))
    return states


def test_horizontal_speed_never_exceeds_limit() -> None:
    """A huge horizontal setpoint saturates at the horizontal speed limit."""
    limits = kin.KinematicLimits(max_speed_xy_m_s=10.0)
    start = kin.KinematicState(position_ned_m=(0.0, 0.0, -10.0))
    states = _run(start, kin.VelocityCommand((100.0, 100.0, 0.0)), limits, 10.0)
    speeds = [math.hypot(s.velocity_ned_m_s[0], s.velocity_ned_m_s[1]) for s in states]
    assert max(speeds) <= 10.0 + 1e-9
    assert speeds[-1] == pytest.approx(10.0, abs=0.01)


def test_acceleration_never_exceeds_limit() -> None:
    """Velocity changes no faster than the acceleration limit allows."""
    limits = kin.KinematicLimits(max_accel_xy_m_s2=3.0, max_accel_z_m_s2=2.0)
    start = kin.KinematicState(position_ned_m=(0.0, 0.0, -20.0))
    states = _run(start, kin.VelocityCommand((8.0, -6.0, -3.0)), limits, 5.0)
    for a, b in itertools.pairwise(states):
        dvn, dve, dvd = (
            vb - va for va, vb in zip(a.velocity_ned_m_s, b.velocity_ned_m_s, strict=True)
        )
        assert math.hypot(dvn, dve) / DT_S <= 3.0 + 1e-6
        assert abs(dvd) / DT_S <= 2.0 + 1e-6


def test_climb_and_sink_rates_are_limited_separately() -> None:
    """Climb saturates at the up limit and descent at the (slower) down limit."""
    limits = kin.KinematicLimits(max_speed_up_m_s=3.0, max_speed_down_m_s=1.5)
    start = kin.KinematicState(position_ned_m=(0.0, 0.0, -50.0))
    up = _run(start, kin.VelocityCommand((0.0, 0.0, -20.0)), limits, 5.0)[-1]
    down = _run(start, kin.VelocityCommand((0.0, 0.0, 20.0)), limits, 5.0)[-1]
    assert up.velocity_ned_m_s[2] == pytest.approx(-3.0, abs=1e-3)
    assert down.velocity_ned_m_s[2] == pytest.approx(1.5, abs=1e-3)


def test_yaw_rate_is_limited() -> None:
    """Turning to the opposite heading takes at least 180 deg / yaw-rate limit."""
    limits = kin.KinematicLimits(max_yaw_rate_rad_s=math.radians(60.0))
    start = kin.KinematicState(position_ned_m=(0.0, 0.0, -5.0))
    states = _run(start, kin.VelocityCommand((0.0, 0.0, 0.0), yaw_rad=math.pi - 1e-3), limits, 4.0)
    rates = [abs(s.yaw_rate_rad_s) for s in states]
    assert max(rates) <= math.radians(60.0) + 1e-9
    assert abs(states[int(2.9 / DT_S)].yaw_rad) < math.pi - 0.05  # not there before 3 s
    assert abs(kin.wrap_pi(states[-1].yaw_rad - math.pi)) < 0.05


def test_forward_acceleration_pitches_nose_down() -> None:
    """Accelerating north while facing north gives negative pitch and no roll."""
    roll, pitch = kin.tilt_from_acceleration((3.0, 0.0, 0.0), yaw_rad=0.0)
    assert pitch < 0.0
    assert roll == pytest.approx(0.0, abs=1e-9)
    roll_e, pitch_e = kin.tilt_from_acceleration((0.0, 3.0, 0.0), yaw_rad=0.0)
    assert roll_e > 0.0
    assert pitch_e == pytest.approx(0.0, abs=1e-9)


def test_no_command_is_no_motion() -> None:
    """At rest with a zero setpoint the point mass stays where it is."""
    start = kin.KinematicState(position_ned_m=(1.0, 2.0, -3.0))
    end = _run(start, kin.VelocityCommand((0.0, 0.0, 0.0)), kin.KinematicLimits(), 2.0)[-1]
    assert end.position_ned_m == pytest.approx(start.position_ned_m)
    assert end.roll_rad == end.pitch_rad == 0.0


def test_ground_stops_a_descent() -> None:
    """A descent ends at z = 0, never below it."""
    start = kin.KinematicState(position_ned_m=(0.0, 0.0, -0.5))
    states = _run(start, kin.VelocityCommand((0.0, 0.0, 1.5)), kin.KinematicLimits(), 3.0)
    assert max(s.position_ned_m[2] for s in states) == 0.0


def test_step_rejects_non_positive_dt() -> None:
    """A zero time step is a caller bug and raises."""
    with pytest.raises(ValueError, match="dt_s"):
        kin.step(
            kin.KinematicState(), kin.VelocityCommand((0.0, 0.0, 0.0)), kin.KinematicLimits(), 0.0
        )


# ---------------------------------------------------------------------- pure: modes, params, geo


def test_custom_mode_bytes_match_px4() -> None:
    """Main mode sits in byte 2 and the AUTO sub mode in byte 3, as px4_custom_mode.h packs them."""
    assert encode_custom_mode(FlightMode.HOLD) == (4 << 16) | (3 << 24)
    assert encode_custom_mode(FlightMode.MISSION) == (4 << 16) | (4 << 24)
    assert encode_custom_mode(FlightMode.OFFBOARD) == 6 << 16
    assert encode_custom_mode(FlightMode.POSCTL) == 3 << 16
    for mode in FlightMode:
        assert decode_heartbeat_custom_mode(encode_custom_mode(mode)) is mode


def test_parse_flight_mode_rejects_unknown_names() -> None:
    """Aliases parse; a typo raises with the accepted names in the message."""
    assert parse_flight_mode("hold") is FlightMode.HOLD
    assert parse_flight_mode("AUTO.RTL") is FlightMode.RTL
    with pytest.raises(ValueError, match="POSCTL"):
        parse_flight_mode("POSCTRL")


def test_int_params_travel_bytewise() -> None:
    """INT32 values survive PX4's bytewise float packing; REAL32 values pass unchanged."""
    for value in (0, 5, 1310988, -1):
        raw = encode_bytewise(value, ParamType.INT32)
        assert decode_bytewise(raw, ParamType.INT32) == value
    assert encode_bytewise(1.0, ParamType.REAL32) == 1.0
    table = ParamTable()
    assert table.get("COM_OF_LOSS_T") == 1.0
    assert table.spec("COM_OBL_RC_ACT").type is ParamType.INT32


def test_flat_earth_round_trip() -> None:
    """NED -> lat/lon -> NE returns the same metres near home."""
    point = ned_to_geo(HOME, 123.0, -45.0, -10.0)
    north, east = geo_to_ne(HOME, point.lat_deg, point.lon_deg)
    assert (north, east) == pytest.approx((123.0, -45.0), abs=1e-6)
    assert point.alt_amsl_m == pytest.approx(498.0)


# ---------------------------------------------------------------------- pure: mission store


def _item(seq: int, n: float = 0.0, e: float = 0.0, alt: float = 10.0) -> StoredItem:
    g = ned_to_geo(HOME, n, e, 0.0)
    return StoredItem(
        seq,
        6,
        16,
        0,
        1,
        0.0,
        1.0,
        0.0,
        math.nan,
        round(g.lat_deg * 1e7),
        round(g.lon_deg * 1e7),
        alt,
    )


def test_mission_upload_requests_each_item_then_acks() -> None:
    """COUNT 2 -> request 0 -> item 0 -> request 1 -> item 1 -> ACK, and the mission is stored."""
    store = MissionStore()
    assert store.on_count(2, 0, 245, 190, 0.0).kind == "request"
    reply = store.on_item(_item(0), 0.1)
    assert reply is not None
    assert (reply.kind, reply.seq) == ("request", 1)
    reply = store.on_item(_item(1), 0.2)
    assert reply is not None
    assert reply.kind == "ack"
    assert len(store.items()) == 2
    assert store.replaced


def test_mission_upload_out_of_order_asks_again() -> None:
    """An item ahead of sequence is answered with a request for the missing one."""
    store = MissionStore()
    store.on_count(3, 0, 245, 190, 0.0)
    reply = store.on_item(_item(1), 0.1)
    assert reply is not None
    assert (reply.kind, reply.seq) == ("request", 0)


# ---------------------------------------------------------------------- pure: autopilot logic


def _flying_autopilot(**settings: Any) -> Px4Autopilot:
    ap = Px4Autopilot(AutopilotSettings(**settings))
    ap.armed, ap.landed = True, False
    ap.kin = replace(ap.kin, position_ned_m=(0.0, 0.0, -10.0))
    return ap


def _fly(ap: Px4Autopilot, t0_s: float, seconds: float) -> tuple[float, list[Any]]:
    out: list[Any] = []
    t = t0_s
    for _ in range(round(seconds / DT_S)):
        t += DT_S
        out.extend(ap.step(t, DT_S))
    return t, out


def _setpoint(vn: float, ve: float, vd: float) -> Any:
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0,
        1,
        1,
        mavlink.MAV_FRAME_LOCAL_NED,
        0b0000_1101_1100_0111,
        0,
        0,
        0,
        vn,
        ve,
        vd,
        0,
        0,
        0,
        0,
        0,
    )
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=245, srcComponent=190)
    return msg


def test_hold_after_fast_flight_overshoots_a_little() -> None:
    """Switching to Hold at 10 m/s stops near the braking point, overshooting it slightly."""
    ap = _flying_autopilot()
    ap.kin = replace(ap.kin, velocity_ned_m_s=(10.0, 0.0, 0.0))
    ap.mode = FlightMode.OFFBOARD
    stop = kin.braking_point(ap.kin, ap.limits())
    ap.pilot_set_mode(FlightMode.HOLD, 0.0)
    north = []
    t = 0.0
    for _ in range(500):
        t += DT_S
        ap.step(t, DT_S)
        north.append(ap.kin.position_ned_m[0])
    overshoot = max(north) - stop[0]
    assert 0.0 < overshoot < 1.0
    assert north[-1] == pytest.approx(stop[0], abs=0.1)


def test_offboard_loss_in_position_mode_sinks_at_land_speed() -> None:
    """Setpoints stopping for COM_OF_LOSS_T switch to POSCTL, which sinks at ~0.7 m/s without RC."""
    ap = _flying_autopilot()
    ap.handle(_setpoint(0.0, 0.0, 0.0), 0.0)
    ap.mode = FlightMode.OFFBOARD
    _, out = _fly(ap, 0.0, 3.0)
    assert ap.mode is FlightMode.POSCTL
    assert any(m.get_type() == "STATUSTEXT" and "offboard" in m.text for m in out)
    assert ap.kin.velocity_ned_m_s[2] == pytest.approx(0.7, abs=0.02)


def test_mode_command_can_be_accepted_and_not_happen() -> None:
    """With reject probability 1 a DO_SET_MODE is ACCEPTED, the mode stays, a STATUSTEXT follows."""
    ap = _flying_autopilot(mode_reject_probability=1.0)
    cmd = mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 5, 0, 0, 0, 0)
    cmd._header = mavlink.MAVLink_header(cmd.id, srcSystem=245, srcComponent=190)
    replies = ap.handle(cmd, 0.0)
    assert replies[0].get_type() == "COMMAND_ACK"
    assert replies[0].result == mavlink.MAV_RESULT_ACCEPTED
    _, out = _fly(ap, 0.0, 0.1)
    assert ap.mode is FlightMode.HOLD
    assert any(m.get_type() == "STATUSTEXT" and "rejected" in m.text for m in out)


def _command(command: int, *params: float) -> Any:
    padded = [*params, *([0.0] * (7 - len(params)))]
    msg = mavlink.MAVLink_command_long_message(1, 1, command, 0, *padded)
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=245, srcComponent=190)
    return msg


def test_offboard_is_denied_without_recent_setpoints() -> None:
    """DO_SET_MODE OFFBOARD with no setpoint in the last 0.5 s is DENIED; with one, ACCEPTED."""
    ap = _flying_autopilot()
    offboard = _command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    assert ap.handle(offboard, 0.0)[0].result == mavlink.MAV_RESULT_DENIED
    ap.handle(_setpoint(1.0, 0.0, 0.0), 1.0)
    assert ap.handle(offboard, 1.2)[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert ap.mode is FlightMode.OFFBOARD


def test_long_statustext_is_sent_in_chunks() -> None:
    """A text over 50 bytes goes out as chunks sharing one id, which rejoin to the text."""
    ap = _flying_autopilot()
    replies = ap.handle(_command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 4), 0.0)
    assert replies[0].result == mavlink.MAV_RESULT_DENIED  # no mission uploaded
    chunks = [m for m in replies if m.get_type() == "STATUSTEXT"]
    assert len(chunks) == 2
    assert chunks[0].id == chunks[1].id != 0
    assert [c.chunk_seq for c in chunks] == [0, 1]
    assert "".join(c.text for c in chunks) == (
        "Switching to AUTO.MISSION is not possible: no valid mission"
    )


def test_rtl_climbs_returns_lands_and_disarms() -> None:
    """RTL climbs to RTL_RETURN_ALT, flies home, lands there and disarms after landing."""
    ap = _flying_autopilot(params={"RTL_RETURN_ALT": 15.0})
    ap.kin = replace(ap.kin, position_ned_m=(30.0, -20.0, -10.0))
    assert ap.handle(_command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH), 0.0)[0].result == 0
    t, max_alt = 0.0, 0.0
    while ap.armed and t < 120.0:
        t, _ = _fly(ap, t, 1.0)
        max_alt = max(max_alt, ap.relative_alt_m())
    assert not ap.armed
    assert ap.landed
    assert max_alt == pytest.approx(15.0, abs=0.5)
    assert math.hypot(*ap.kin.position_ned_m[:2]) < 1.0


def test_set_message_interval_changes_a_stream_rate() -> None:
    """SET_MESSAGE_INTERVAL to 10 Hz makes HEARTBEAT (1 Hz by default) come 10 times a second."""
    ap = Px4Autopilot()
    t, _ = _fly(ap, 0.0, 0.5)

    def heartbeats_in(seconds: float) -> int:
        nonlocal t
        t, out = _fly(ap, t, seconds)
        return sum(m.get_type() == "HEARTBEAT" for m in out)

    assert heartbeats_in(2.0) == 2
    ap.handle(_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100_000), t)
    assert 19 <= heartbeats_in(2.0) <= 21


# ---------------------------------------------------------------------- config and CLI


def test_config_rejects_bad_values() -> None:
    """Out-of-range configuration raises ValueError naming the field."""
    with pytest.raises(ValueError, match="speedup"):
        SimVehicleConfig(speedup=0.0)
    with pytest.raises(ValueError, match="bind_port"):
        SimVehicleConfig(bind_port=70000)
    with pytest.raises(ValueError, match="mode_reject_probability"):
        SimVehicleConfig(mode_reject_probability=2.0)


def test_cli_bad_option_exits_2_without_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    """A malformed --home is an argparse error: exit status 2, message on stderr."""
    parser = argparse.ArgumentParser(prog="sidestep sim-vehicle")
    vehicle_cli.add_arguments(parser)
    with pytest.raises(SystemExit) as excinfo:
        parser.parse_args(["--home", "47.3,8.5"])
    assert excinfo.value.code == 2
    assert "LAT,LON,ALT" in capsys.readouterr().err


def test_cli_runs_for_a_duration(capsys: pytest.CaptureFixture[str]) -> None:
    """`main` prints where it sends and how to connect, then stops after --duration."""
    parser = argparse.ArgumentParser()
    vehicle_cli.add_arguments(parser)
    port = _free_udp_port()
    args = parser.parse_args(
        [
            "--bind",
            "127.0.0.1:0",
            "--target",
            f"127.0.0.1:{port}",
            "--duration",
            "1",
            "--speedup",
            "10",
        ]
    )
    assert vehicle_cli.main(args) == 0
    assert f"udpin://127.0.0.1:{port}" in capsys.readouterr().out


# ---------------------------------------------------------------------- MAVSDK over loopback

MAVSDK_TIMEOUT_S = 10.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _call(awaitable: Awaitable[T], timeout_s: float = MAVSDK_TIMEOUT_S) -> T:
    async with asyncio.timeout(timeout_s):
        return await awaitable


async def _eventually(
    fetch: Callable[[], Awaitable[T]], predicate: Callable[[T], bool], timeout_s: float
) -> T:
    async with asyncio.timeout(timeout_s):
        while True:
            value = await fetch()
            if predicate(value):
                return value
            await asyncio.sleep(0.05)


@dataclass
class Drone:
    """A connected MAVSDK system with the plugins the tests use."""

    system: System
    action: ActionAsync
    telemetry: TelemetryAsync
    mission: MissionAsync
    offboard: OffboardAsync
    param: ParamAsync


@contextlib.asynccontextmanager
async def connected(
    component_type: ComponentType = ComponentType.GROUND_STATION, **config: Any
) -> AsyncIterator[tuple[SimVehicle, Drone]]:
    """A simulated vehicle on a free port and a MAVSDK client connected with udpin://."""
    port = _free_udp_port()
    cfg = SimVehicleConfig(bind_port=0, target_port=port, **config)
    async with SimVehicle(cfg) as sim:
        mavsdk_config = Configuration.create_with_component_type(component_type)
        async with Mavsdk(mavsdk_config) as mavsdk:
            await _call(mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}"))
            system = await _call(mavsdk.first_autopilot(timeout_s=MAVSDK_TIMEOUT_S))
            assert system is not None
            drone = Drone(
                system,
                ActionAsync(system),
                TelemetryAsync(system),
                MissionAsync(system),
                OffboardAsync(system),
                ParamAsync(system),
            )
            yield sim, drone


async def _flight_mode_is(drone: Drone, mode: MavsdkFlightMode, timeout_s: float = 5.0) -> None:
    await _eventually(drone.telemetry.flight_mode, lambda m: m == mode, timeout_s)


async def _arm_when_healthy(drone: Drone) -> None:
    await _eventually(drone.telemetry.health_all_ok, bool, 5.0)
    await _call(drone.action.arm())


async def _offboard_airborne(sim: SimVehicle, drone: Drone, alt_m: float = 5.0) -> None:
    """Arm, climb in OFFBOARD with a velocity setpoint, then hover."""
    await _arm_when_healthy(drone)
    await _call(drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -2.0, 0.0)))
    await _call(drone.offboard.start())
    await sim.wait_for(lambda t: t.relative_alt_m >= alt_m, 10.0)
    await _call(drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
    # The new setpoint is in flight over UDP; wait until the vehicle has acted on it.
    await sim.wait_for(lambda t: abs(t.velocity_ned_m_s[2]) < 0.05, 5.0)


async def test_mavsdk_finds_the_autopilot() -> None:
    """MAVSDK's first_autopilot finds system 1 with an autopilot component."""
    async with connected() as (_sim, drone):
        assert await drone.system.get_system_id() == 1
        assert await drone.system.has_autopilot()


async def test_gcs_heartbeat_does_not_hide_the_autopilot() -> None:
    """With the forwarded GCS heartbeat on, first_autopilot still picks system 1."""
    async with connected(gcs_heartbeat=True) as (_sim, drone):
        assert await drone.system.get_system_id() == 1


async def test_health_is_ok_and_arm_succeeds() -> None:
    """Telemetry health reports position and home ok, and action.arm() arms the vehicle."""
    async with connected() as (sim, drone):
        # SYS_STATUS (position ok) and HOME_POSITION (home ok) arrive independently.
        health = await _eventually(
            drone.telemetry.health,
            lambda h: h.is_home_position_ok and h.is_global_position_ok,
            5.0,
        )
        assert health.is_local_position_ok
        assert health.is_armable
        assert health.is_gyrometer_calibration_ok
        assert await drone.telemetry.health_all_ok()
        await _call(drone.action.arm())
        assert await _eventually(drone.telemetry.armed, bool, 5.0)
        assert sim.truth().armed


async def test_companion_computer_client_on_system_1_can_arm() -> None:
    """A MAVSDK COMPANION_COMPUTER client (sys 1, comp 195, like the service) is served too."""
    async with connected(ComponentType.COMPANION_COMPUTER) as (sim, drone):
        await _arm_when_healthy(drone)
        assert await _eventually(drone.telemetry.armed, bool, 5.0)
        assert sim.truth().armed


async def test_takeoff_climbs_to_takeoff_altitude_then_holds() -> None:
    """action.takeoff() climbs to MIS_TAKEOFF_ALT and PX4 switches to Hold."""
    async with connected(speedup=4.0) as (sim, drone):
        await _arm_when_healthy(drone)
        await _call(drone.action.takeoff())
        await sim.wait_for(lambda t: t.mode is FlightMode.TAKEOFF, 5.0)
        position = await _eventually(
            drone.telemetry.position, lambda p: abs(p.relative_altitude_m - 2.5) < 0.2, 10.0
        )
        await _flight_mode_is(drone, MavsdkFlightMode.HOLD, 10.0)
        assert position.absolute_altitude_m == pytest.approx(490.5, abs=0.3)
        assert await drone.telemetry.in_air()


async def test_mission_advances_finishes_and_holds() -> None:
    """A 3-waypoint mission reports progress item by item, finishes and ends in Hold."""
    async with connected(speedup=5.0) as (sim, drone):
        items = []
        for north, east in ((15.0, 0.0), (15.0, 15.0), (0.0, 15.0)):
            g = ned_to_geo(HOME, north, east, 0.0)
            items.append(
                MissionItem(
                    latitude_deg=g.lat_deg,
                    longitude_deg=g.lon_deg,
                    relative_altitude_m=8.0,
                    speed_m_s=8.0,
                )
            )
        await _call(drone.mission.upload_mission(MissionPlan(items)))
        await _arm_when_healthy(drone)
        await _call(drone.mission.start_mission())
        seen: list[int] = []
        async with asyncio.timeout(30.0):
            while not await drone.mission.is_mission_finished():
                progress = await drone.mission.mission_progress()
                # -1 until the first MISSION_CURRENT after the upload reaches MAVSDK.
                if progress.current >= 0 and (not seen or progress.current != seen[-1]):
                    seen.append(progress.current)
                await asyncio.sleep(0.05)
        assert seen[:3] == [0, 1, 2]
        await _flight_mode_is(drone, MavsdkFlightMode.HOLD)
        text = await _eventually(drone.telemetry.status_text, lambda s: "Mission" in s.text, 5.0)
        assert text.text.startswith("Mission finished")
        north, east, _ = sim.truth().position_ned_m
        assert math.hypot(north - 0.0, east - 15.0) < 2.0


async def test_mission_download_returns_the_upload() -> None:
    """download_mission() gives back the waypoints that upload_mission() sent."""
    async with connected() as (_sim, drone):
        goal = ned_to_geo(HOME, 10.0, 5.0, 0.0)
        item = MissionItem(
            latitude_deg=goal.lat_deg, longitude_deg=goal.lon_deg, relative_altitude_m=7.0
        )
        await _call(drone.mission.upload_mission(MissionPlan([item])))
        plan = await _call(drone.mission.download_mission())
        assert len(plan.mission_items) == 1
        got = plan.mission_items[0]
        assert (got.latitude_deg, got.longitude_deg) == pytest.approx(
            (goal.lat_deg, goal.lon_deg), abs=1e-7
        )
        assert got.relative_altitude_m == pytest.approx(7.0)


async def test_pause_holds_and_start_continues_from_current_item() -> None:
    """pause_mission() is Hold mid-mission; start_mission() resumes at the same item."""
    async with connected(speedup=4.0) as (sim, drone):
        items = []
        for north in (10.0, 40.0):
            g = ned_to_geo(HOME, north, 0.0, 0.0)
            items.append(
                MissionItem(
                    latitude_deg=g.lat_deg, longitude_deg=g.lon_deg, relative_altitude_m=5.0
                )
            )
        await _call(drone.mission.upload_mission(MissionPlan(items)))
        await _arm_when_healthy(drone)
        await _call(drone.mission.start_mission())
        await sim.wait_for(lambda t: t.mission_current == 1 and t.position_ned_m[0] > 15.0, 15.0)
        await _call(drone.mission.pause_mission())
        held = await sim.wait_for(
            lambda t: t.mode is FlightMode.HOLD and t.speed_xy_m_s < 0.1, 10.0
        )
        assert held.position_ned_m[0] < 35.0
        await _call(drone.mission.start_mission())
        await sim.wait_for(lambda t: t.mission_finished, 15.0)
        assert sim.truth().position_ned_m[0] == pytest.approx(40.0, abs=1.5)


async def test_offboard_start_without_setpoint_fails() -> None:
    """offboard.start() before any setpoint raises NO_SETPOINT_SET (MAVSDK checks locally)."""
    async with connected() as (_sim, drone):
        with pytest.raises(OffboardError) as excinfo:
            await _call(drone.offboard.start())
        assert excinfo.value.result == OffboardResult.NO_SETPOINT_SET


async def test_offboard_velocity_setpoint_moves_the_vehicle() -> None:
    """With a body velocity setpoint flowing, offboard starts and the vehicle flies forward."""
    async with connected(speedup=2.0) as (sim, drone):
        await _offboard_airborne(sim, drone, alt_m=3.0)
        await _call(drone.offboard.set_velocity_body(VelocityBodyYawspeed(3.0, 0.0, 0.0, 0.0)))
        await _flight_mode_is(drone, MavsdkFlightMode.OFFBOARD)
        truth = await sim.wait_for(lambda t: t.speed_xy_m_s > 2.5, 10.0)
        assert truth.mode is FlightMode.OFFBOARD
        assert truth.velocity_ned_m_s[0] > 2.5  # yaw 0: body forward is north


async def test_setpoint_loss_falls_back_to_position_mode_and_sinks() -> None:
    """Setpoints lost for COM_OF_LOSS_T: POSCTL (loss action 0), sinking at ~0.7 m/s."""
    async with connected(speedup=2.0, offboard_loss_action=OffboardLossAction.POSITION) as (
        sim,
        drone,
    ):
        await _offboard_airborne(sim, drone)
        sim.block_offboard_setpoints(True)
        await _flight_mode_is(drone, MavsdkFlightMode.POSCTL)
        truth = await sim.wait_for(lambda t: t.velocity_ned_m_s[2] > 0.65, 5.0)
        assert truth.velocity_ned_m_s[2] == pytest.approx(0.7, abs=0.06)


async def test_setpoint_loss_with_hold_param_holds() -> None:
    """COM_OBL_RC_ACT set to 5 over MAVLink makes setpoint loss switch to Hold."""
    async with connected(speedup=2.0) as (sim, drone):
        await _call(drone.param.set_param_int("COM_OBL_RC_ACT", 5))
        await _offboard_airborne(sim, drone)
        sim.block_offboard_setpoints(True)
        await _flight_mode_is(drone, MavsdkFlightMode.HOLD)
        alt_before = sim.truth().relative_alt_m
        await asyncio.sleep(0.5)
        assert sim.truth().relative_alt_m == pytest.approx(alt_before, abs=0.3)


async def test_offboard_resumes_when_setpoints_return() -> None:
    """After the loss fallback, fresh setpoints put PX4 back into OFFBOARD by itself."""
    async with connected(speedup=2.0) as (sim, drone):
        await _offboard_airborne(sim, drone)
        sim.block_offboard_setpoints(True)
        await _flight_mode_is(drone, MavsdkFlightMode.POSCTL)
        sim.block_offboard_setpoints(False)
        # MAVSDK stops streaming once it sees a non-offboard heartbeat; setting a setpoint
        # starts the stream again.
        await _call(drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 2.0, 0.0, 90.0)))
        await _flight_mode_is(drone, MavsdkFlightMode.OFFBOARD)
        truth = await sim.wait_for(lambda t: t.velocity_ned_m_s[1] > 1.5, 5.0)
        assert truth.mode is FlightMode.OFFBOARD


async def test_hold_stops_an_offboard_flight() -> None:
    """action.hold() during offboard motion switches to Hold and the vehicle stops."""
    async with connected(speedup=2.0) as (sim, drone):
        await _offboard_airborne(sim, drone, alt_m=3.0)
        await _call(drone.offboard.set_velocity_ned(VelocityNedYaw(3.0, 0.0, 0.0, 0.0)))
        await sim.wait_for(lambda t: t.speed_xy_m_s > 2.5, 5.0)
        await _call(drone.action.hold())
        await _flight_mode_is(drone, MavsdkFlightMode.HOLD)
        truth = await sim.wait_for(lambda t: t.speed_xy_m_s < 0.1, 10.0)
        assert truth.mode is FlightMode.HOLD


async def test_goto_location_flies_there() -> None:
    """action.goto_location() (Hold + DO_REPOSITION) flies to the point and stops there."""
    async with connected(speedup=4.0) as (sim, drone):
        await _arm_when_healthy(drone)
        await _call(drone.action.takeoff())
        await sim.wait_for(lambda t: t.relative_alt_m > 2.0, 10.0)
        goal = ned_to_geo(HOME, 20.0, -10.0, -6.0)
        await _call(drone.action.goto_location(goal.lat_deg, goal.lon_deg, goal.alt_amsl_m, 0.0))
        truth = await sim.wait_for(
            lambda t: (
                math.dist(t.position_ned_m, (20.0, -10.0, -6.0)) < 0.5 and t.speed_xy_m_s < 0.2
            ),
            20.0,
        )
        assert truth.mode is FlightMode.HOLD


async def test_pilot_mode_change_shows_in_flight_mode() -> None:
    """pilot_set_mode("POSCTL") is what MAVSDK's telemetry flight_mode reports next."""
    async with connected(speedup=2.0) as (sim, drone):
        await _flight_mode_is(drone, MavsdkFlightMode.HOLD)
        sim.pilot_set_mode("POSCTL")
        assert sim.truth().mode is FlightMode.POSCTL
        await _flight_mode_is(drone, MavsdkFlightMode.POSCTL)


async def test_mode_command_accepted_then_rejected_over_mavlink() -> None:
    """With reject probability 1, action.hold() succeeds yet the mode never changes."""
    async with connected(mode_reject_probability=1.0) as (sim, drone):
        sim.pilot_set_mode("POSCTL")
        await _flight_mode_is(drone, MavsdkFlightMode.POSCTL)
        await _call(drone.action.hold())  # ACCEPTED
        text = await _eventually(drone.telemetry.status_text, lambda s: "rejected" in s.text, 5.0)
        assert "AUTO.LOITER" in text.text
        assert sim.truth().mode is FlightMode.POSCTL


async def test_param_get_com_of_loss_t() -> None:
    """The param plugin reads COM_OF_LOSS_T (float) and COM_OBL_RC_ACT (int) defaults."""
    async with connected() as (_sim, drone):
        assert await _call(drone.param.get_param_float("COM_OF_LOSS_T")) == pytest.approx(1.0)
        assert await _call(drone.param.get_param_int("COM_OBL_RC_ACT")) == 0
