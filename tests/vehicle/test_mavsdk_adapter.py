"""The MAVSDK adapter against the simulated PX4 vehicle, over real MAVLink on loopback UDP.

Each test gets its own simulator and its own MAVSDK instance on a free port. The simulator
runs sped up (simulated time ``SPEEDUP`` times wall time: PX4's 1 Hz HEARTBEAT, take-off and
timeouts shrink with it); our own timers (setpoint staleness, mode confirmation) stay on wall
time, as they would against a sped-up SITL.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink
from structlog.testing import capture_logs

from service.config import VehicleConfig
from service.errors import ConfigError, VehicleTimeout
from service.messages import Command, CommandKind
from service.sim.px4.autopilot import Px4Autopilot
from service.sim.vehicle import OffboardLossAction, SimVehicle, SimVehicleConfig, VehicleTruth
from service.vehicle.base import LinkState, Vehicle
from service.vehicle.dryrun import DryRunVehicle
from service.vehicle.harness import NE, upload_and_fly_mission
from service.vehicle.mavsdk_adapter import MavsdkVehicle, canonical_mode, validate_url

SPEEDUP = 4.0
ALT_M = 10.0
#: A line of waypoints 30 m apart to the north: item k is k*30 m north of home.
WAYPOINTS = [NE(0.0, 0.0), NE(30.0, 0.0), NE(60.0, 0.0), NE(90.0, 0.0), NE(120.0, 0.0)]


def native_threads() -> int:
    """OS threads not started by Python: MAVSDK's C++ threads (executor threads excluded)."""
    python = [t for t in threading.enumerate() if not isinstance(t, threading._DummyThread)]
    return len(os.listdir("/proc/self/task")) - len(python)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def sim_config(port: int, **overrides: Any) -> SimVehicleConfig:
    fields: dict[str, Any] = {
        "bind_port": 0,
        "target_port": port,
        "speedup": SPEEDUP,
        "gcs_heartbeat": True,  # PX4 forwards QGC's; the adapter must not pick it
        "params": {"COM_DISARM_PRFLT": 60.0},
    }
    fields.update(overrides)
    return SimVehicleConfig(**fields)


def vehicle_config(port: int, **overrides: Any) -> VehicleConfig:
    fields: dict[str, Any] = {
        "url": f"udpin://127.0.0.1:{port}",
        "connect_timeout_s": 10.0,
        "command_timeout_s": 2.0,
        "mode_confirm_timeout_s": 3.0,
        "mode_retry_interval_s": 0.6,  # > the 0.25 s HEARTBEAT period at SPEEDUP 4
        "link_timeout_s": 1.0,
    }
    fields.update(overrides)
    return VehicleConfig(**fields)


def velocity_ned(north_m_s: float = 0.0, east_m_s: float = 2.0) -> Command:
    args = {"north_m_s": north_m_s, "east_m_s": east_m_s, "down_m_s": 0.0, "yaw_deg": 0.0}
    return Command(CommandKind.VELOCITY_NED, args, reason="test")


async def keep_fresh(vehicle: Vehicle, duration_s: float, cmd: Command | None = None) -> None:
    """Re-issue a setpoint every 50 ms, as the decide stage does each frame."""
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        result = await vehicle.execute(cmd or velocity_ned())
        assert result.ok, result.detail
        await asyncio.sleep(0.05)


async def eventually(check: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"{what} not within {timeout_s} s"
        await asyncio.sleep(0.02)


def simulator_hears_companion() -> bool:
    """Whether the simulated autopilot answers a companion computer (system 1, component 195).

    MAVSDK's COMPANION_COMPUTER configuration is system 1, like the autopilot, as on a real
    PX4 companion link; a simulator that drops every message from its own system id would make
    every command below time out, so that is reported once, plainly, instead.
    """
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=195)
    request = mavlink.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    parsed = mavlink.MAVLink(None).parse_buffer(request.pack(encoder)) or []
    return bool(parsed) and bool(Px4Autopilot().handle(parsed[0], 0.0))


@pytest.fixture
def port() -> int:
    if not simulator_hears_companion():
        pytest.fail(
            "the simulated PX4 ignores MAVLink from system 1 (every companion computer, MAVSDK's "
            "COMPANION_COMPUTER); Px4Autopilot._addressed_to_us should drop only its own "
            "(system, component) pair, not the whole system id"
        )
    return free_udp_port()


@pytest.fixture
async def sim(port: int, request: pytest.FixtureRequest) -> AsyncIterator[SimVehicle]:
    """A simulated vehicle; ``@pytest.mark.parametrize("sim", [{...}], indirect=True)`` tunes it."""
    overrides = getattr(request, "param", {})
    vehicle = SimVehicle(sim_config(port, **overrides))
    async with vehicle:
        yield vehicle


@pytest.fixture
async def vehicle(sim: SimVehicle, port: int) -> AsyncIterator[MavsdkVehicle]:
    """A connected adapter; closing it destroys MAVSDK (its threads joined)."""
    adapter = MavsdkVehicle(vehicle_config(port))
    await adapter.connect()
    try:
        yield adapter
    finally:
        await adapter.close()


@pytest.fixture
async def flying(vehicle: MavsdkVehicle, sim: SimVehicle) -> MavsdkVehicle:
    """The vehicle in the air flying WAYPOINTS in MISSION (armed by the test harness)."""
    await upload_and_fly_mission(vehicle, WAYPOINTS, ALT_M, speed_m_s=8.0, timeout_s=30.0)
    await sim.wait_for(lambda t: t.mode.name == "MISSION", 5.0)
    return vehicle


def truth_mode(truth: VehicleTruth) -> str:
    return truth.mode.name


# --- no simulator needed --------------------------------------------------------------------


@pytest.mark.parametrize(
    "url",
    [
        "udpin://127.0.0.1:14540",
        "udp://:14540",
        "tcpout://10.0.0.2:5760",
        "serial:///dev/ttyACM0:57600",
    ],
)
def test_validate_url_accepts_mavsdk_schemes(url: str) -> None:
    """Every connection scheme MAVSDK 4 opens is accepted as is."""
    assert validate_url(url) == url


@pytest.mark.parametrize("url", ["none", "http://x", "udpin://", "14540"])
def test_validate_url_rejects_the_rest(url: str) -> None:
    """Anything else is a configuration error naming vehicle.url."""
    with pytest.raises(ConfigError, match=r"vehicle\.url"):
        validate_url(url)


def test_canonical_mode_accepts_px4_and_mavsdk_spellings() -> None:
    """PX4 names and aliases map to MAVSDK FlightMode names."""
    assert canonical_mode("AUTO.LOITER") == "HOLD"
    assert canonical_mode("rtl") == "RETURN_TO_LAUNCH"
    assert canonical_mode("position") == "POSCTL"
    assert canonical_mode("MISSION") == "MISSION"


async def test_connect_times_out_without_autopilot() -> None:
    """No autopilot on the port: connect raises VehicleTimeout and leaves nothing running."""
    threads_before = native_threads()
    adapter = MavsdkVehicle(vehicle_config(free_udp_port(), connect_timeout_s=0.5))
    with pytest.raises(VehicleTimeout, match="no autopilot"):
        await adapter.connect()
    await eventually(lambda: native_threads() <= threads_before, 5.0, "MAVSDK threads gone")


# --- against the simulated vehicle ----------------------------------------------------------


async def test_connect_picks_the_autopilot_and_telemetry_fills(
    vehicle: MavsdkVehicle, sim: SimVehicle
) -> None:
    """The autopilot (not the forwarded GCS heartbeat) is picked; every field fills."""
    assert isinstance(vehicle, Vehicle)
    await eventually(lambda: vehicle.telemetry().home_lat_lon_alt is not None, 5.0, "home")
    t = vehicle.telemetry()
    truth = sim.truth()
    assert t.valid
    assert t.link_up
    assert t.flight_mode == "HOLD"
    assert not t.armed
    assert not t.in_air
    assert time.monotonic() - t.t_receive < 0.5
    assert all(math.isfinite(x) for x in t.position_ned_m + t.attitude_deg)
    assert t.position_lat_lon_alt is not None
    assert t.position_lat_lon_alt[0] == pytest.approx(truth.lat_deg, abs=1e-6)
    assert t.home_lat_lon_alt is not None
    assert t.home_lat_lon_alt[2] == pytest.approx(sim.config.home_alt_m, abs=0.1)
    assert t.health_ok


async def test_connect_warns_when_offboard_loss_action_is_not_hold(
    sim: SimVehicle, port: int
) -> None:
    """PX4's default COM_OBL_RC_ACT (Position) is reported loudly at connect."""
    adapter = MavsdkVehicle(vehicle_config(port))
    with capture_logs() as logs:
        await adapter.connect()
    await adapter.close()
    warnings = [e for e in logs if e["event"] == "offboard_loss_action_not_hold"]
    assert warnings
    assert warnings[0]["action"] == "Position"
    assert warnings[0]["log_level"] == "warning"


async def test_connect_sets_loss_action_hold_when_configured(sim: SimVehicle, port: int) -> None:
    """With set_loss_action_hold the adapter writes COM_OBL_RC_ACT=5."""
    adapter = MavsdkVehicle(vehicle_config(port, set_loss_action_hold=True))
    await adapter.connect()
    await adapter.close()
    assert sim.get_param("COM_OBL_RC_ACT") == OffboardLossAction.HOLD


async def test_offboard_velocity_starts_and_stops(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """A fresh velocity setpoint enters OFFBOARD and flies it; STOP_SETPOINTS leaves HOLD."""
    result = await flying.execute(velocity_ned(east_m_s=2.0))
    assert result.ok, result.detail
    assert flying.streaming
    await keep_fresh(flying, 1.5)
    truth = sim.truth()
    assert truth_mode(truth) == "OFFBOARD"
    assert truth.velocity_ned_m_s[1] == pytest.approx(2.0, abs=0.3)
    stopped = await flying.execute(Command(CommandKind.STOP_SETPOINTS, reason="test"))
    assert stopped.ok, stopped.detail
    assert not flying.streaming
    assert truth_mode(sim.truth()) == "HOLD"
    assert flying.telemetry().flight_mode == "HOLD"


async def test_hold_stops_the_mission(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """HOLD is confirmed from telemetry and the vehicle brakes to a hover."""
    result = await flying.execute(Command(CommandKind.HOLD, reason="test"))
    assert result.ok, result.detail
    assert truth_mode(sim.truth()) == "HOLD"
    await sim.wait_for(lambda t: t.speed_xy_m_s < 0.3, 10.0)


async def test_goto_reroutes_to_an_offset_point(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """GOTO flies to the given point (PX4 repositions in Hold)."""
    t = flying.telemetry()
    assert t.position_lat_lon_alt is not None
    lat, lon, alt = t.position_lat_lon_alt
    east_20m_deg = math.degrees(20.0 / (6_378_137.0 * math.cos(math.radians(lat))))
    cmd = Command(
        CommandKind.GOTO,
        {"lat_deg": lat, "lon_deg": lon + east_20m_deg, "alt_amsl_m": alt, "yaw_deg": 90.0},
        reason="reroute",
    )
    east_before_m = sim.truth().position_ned_m[1]
    result = await flying.execute(cmd)
    assert result.ok, result.detail
    await sim.wait_for(lambda t: t.position_ned_m[1] > east_before_m + 15.0, 15.0)
    assert truth_mode(sim.truth()) == "HOLD"


async def test_resume_continues_at_the_interrupted_item(
    flying: MavsdkVehicle, sim: SimVehicle
) -> None:
    """Interrupted at item k by an offboard sidestep, RESUME_MISSION continues at k, not 0/1."""
    k = 2
    await sim.wait_for(lambda t: t.mission_current == k, 30.0)
    await eventually(lambda: flying.telemetry().mission_current == k, 3.0, "telemetry item k")
    result = await flying.execute(velocity_ned(east_m_s=3.0))
    assert result.ok, result.detail
    await keep_fresh(flying, 1.0, velocity_ned(east_m_s=3.0))
    assert truth_mode(sim.truth()) == "OFFBOARD"
    with capture_logs() as logs:
        resumed = await flying.execute(Command(CommandKind.RESUME_MISSION, reason="clear"))
    assert resumed.ok, resumed.detail
    assert truth_mode(sim.truth()) == "MISSION"
    assert sim.truth().mission_current == k
    assert flying.telemetry().mission_current == k
    logged = [e for e in logs if e["event"] == "mission_resumed"]
    assert logged
    assert logged[0]["mission_current"] == k


async def test_stale_setpoint_stops_streaming_and_holds(
    flying: MavsdkVehicle, sim: SimVehicle
) -> None:
    """Setpoints not refreshed: our streamer stops within the timeout and commands HOLD."""
    await keep_fresh(flying, 1.0)
    t_last_s = time.monotonic()
    await eventually(lambda: not flying.streaming, 1.0, "stream stopped")
    stopped_after_s = time.monotonic() - t_last_s
    assert 0.25 <= stopped_after_s <= 0.6
    await eventually(lambda: flying.telemetry().flight_mode == "HOLD", 3.0, "HOLD in telemetry")
    # Telemetry may report HOLD before the adapter has confirmed it and logged the command.
    await eventually(
        lambda: flying.command_log[-1].command.kind is CommandKind.HOLD, 3.0, "HOLD logged"
    )
    last = flying.command_log[-1]
    assert last.command == Command(CommandKind.HOLD, reason="setpoint stale")
    assert last.result.ok


@pytest.mark.parametrize("sim", [{"offboard_loss_action": OffboardLossAction.HOLD}], indirect=True)
async def test_no_stale_setpoint_left_running(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """After staleness the vehicle brakes and stays out of OFFBOARD: MAVSDK's re-send is off.

    PX4 re-enters OFFBOARD by itself when setpoints return after a loss failsafe; had
    MAVSDK kept re-sending the last setpoint, the vehicle would fly on at 3 m/s east.
    """
    await keep_fresh(flying, 1.0, velocity_ned(east_m_s=3.0))
    await eventually(lambda: not flying.streaming, 1.0, "stream stopped")
    await sim.wait_for(lambda t: truth_mode(t) == "HOLD", 3.0)
    t_end = sim.sim_time_s + 4.0
    while sim.sim_time_s < t_end:
        assert truth_mode(sim.truth()) == "HOLD"
        await asyncio.sleep(0.05)
    assert sim.truth().speed_xy_m_s < 0.5


async def test_pilot_mode_change_is_seen_and_wins(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """The pilot switching to POSCTL shows in telemetry; streaming stops, nothing is commanded."""
    await keep_fresh(flying, 0.5)
    n_commands = len(
        [r for r in flying.command_log if r.command.kind is not CommandKind.VELOCITY_NED]
    )
    sim.pilot_set_mode("POSCTL")
    await eventually(lambda: flying.telemetry().flight_mode == "POSCTL", 2.0, "POSCTL seen")
    # The decide stage keeps refreshing until it notices; the stream must not fight the pilot.
    deadline = time.monotonic() + 0.5
    while flying.streaming and time.monotonic() < deadline:
        await flying.execute(velocity_ned())
        await asyncio.sleep(0.05)
    assert not flying.streaming
    await asyncio.sleep(0.5)
    assert truth_mode(sim.truth()) == "POSCTL"
    others = [r for r in flying.command_log if r.command.kind is not CommandKind.VELOCITY_NED]
    assert len(others) == n_commands


# HEARTBEAT every 2 s of wall time (0.125 Hz simulated at x4): the switch is not yet seen
# when the setpoint goes stale, in most runs.
@pytest.mark.parametrize("sim", [{"heartbeat_rate_hz": 0.125}], indirect=True)
async def test_stale_setpoint_after_pilot_takeover_commands_nothing(
    flying: MavsdkVehicle, sim: SimVehicle
) -> None:
    """Setpoints stop just as the pilot switches (before a HEARTBEAT shows it): no HOLD.

    The adapter asks for a fresh HEARTBEAT before it holds, so the pilot's mode stands.
    """
    await keep_fresh(flying, 0.5)
    sim.pilot_set_mode("POSCTL")
    await eventually(lambda: not flying.streaming, 1.0, "stream stopped")
    await asyncio.sleep(1.0)
    assert truth_mode(sim.truth()) == "POSCTL"
    assert all(r.command.kind is CommandKind.VELOCITY_NED for r in flying.command_log)


@pytest.mark.parametrize("sim", [{"speedup": 1.0}], indirect=True)
async def test_mode_confirmation_does_not_wait_for_the_1hz_heartbeat(
    vehicle: MavsdkVehicle,
) -> None:
    """A requested HEARTBEAT confirms a mode in milliseconds, not PX4's 1 s beat."""
    with capture_logs() as logs:
        result = await vehicle.execute(Command(CommandKind.HOLD, reason="test"))
    assert result.ok, result.detail
    confirmed = [e for e in logs if e["event"] == "mode_confirmed"]
    assert confirmed
    assert confirmed[0]["latency_s"] < 0.3


async def test_set_mode_position_refused_without_rc(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """SET_MODE POSCTL goes out as DO_SET_MODE; PX4 without RC denies it: ok=False."""
    result = await flying.execute(Command(CommandKind.SET_MODE, {"mode": "POSCTL"}))
    assert not result.ok
    assert truth_mode(sim.truth()) == "MISSION"


async def test_set_mode_hold_then_mission(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """SET_MODE hands back through the plugins that exist (hold, start_mission)."""
    assert (await flying.execute(Command(CommandKind.SET_MODE, {"mode": "HOLD"}))).ok
    assert truth_mode(sim.truth()) == "HOLD"
    assert (await flying.execute(Command(CommandKind.SET_MODE, {"mode": "AUTO.MISSION"}))).ok
    assert truth_mode(sim.truth()) == "MISSION"


@pytest.mark.parametrize("sim", [{"mode_reject_probability": 1.0}], indirect=True)
async def test_mode_change_that_never_sticks_fails(vehicle: MavsdkVehicle, sim: SimVehicle) -> None:
    """PX4 ACKs and then drops the mode change every time: retried, then ok=False."""
    with capture_logs() as logs:
        result = await vehicle.execute(Command(CommandKind.RETURN_TO_LAUNCH, reason="test"))
    assert not result.ok
    assert "not confirmed" in result.detail
    failed = [e for e in logs if e["event"] == "mode_change_failed"]
    assert failed
    assert failed[0]["attempts"] >= 3
    assert truth_mode(sim.truth()) == "HOLD"


@pytest.mark.parametrize("sim", [{"mode_reject_probability": 1.0}], indirect=True)
async def test_offboard_never_confirmed_falls_back_to_hold(
    vehicle: MavsdkVehicle, sim: SimVehicle
) -> None:
    """OFFBOARD never shows: the setpoint is withdrawn (offboard.stop, HOLD), not left queued."""
    result = await vehicle.execute(velocity_ned())
    assert not result.ok
    assert "HOLD commanded" in result.detail
    assert not vehicle.streaming
    t_end = sim.sim_time_s + 4.0
    while sim.sim_time_s < t_end:
        assert truth_mode(sim.truth()) == "HOLD"
        await asyncio.sleep(0.05)


@pytest.mark.parametrize("sim", [{"mode_reject_probability": 0.5, "seed": 3}], indirect=True)
async def test_mode_change_dropped_once_is_retried(flying: MavsdkVehicle, sim: SimVehicle) -> None:
    """With PX4 dropping half of the mode changes, HOLD/RESUME still end confirmed."""
    with capture_logs() as logs:
        for kind in (CommandKind.HOLD, CommandKind.RESUME_MISSION) * 3:
            result = await flying.execute(Command(kind, reason="test"))
            assert result.ok, result.detail
    attempts = [e["attempts"] for e in logs if e["event"] == "mode_confirmed"]
    assert max(attempts) > 1


async def test_statustext_goes_out(vehicle: MavsdkVehicle) -> None:
    """STATUSTEXT is sent through ServerUtility (truncated to MAVLink's 50 characters)."""
    result = await vehicle.execute(
        Command(CommandKind.STATUSTEXT, {"text": "sidestep: " + "x" * 80, "severity": "warning"})
    )
    assert (result.ok, result.sent) == (True, True)


async def test_the_service_never_lands_or_takes_off(vehicle: MavsdkVehicle) -> None:
    """SET_MODE LAND/TAKEOFF is refused without sending anything."""
    for mode in ("LAND", "TAKEOFF"):
        result = await vehicle.execute(Command(CommandKind.SET_MODE, {"mode": mode}))
        assert (result.ok, result.sent) == (False, False)


async def test_link_loss_and_return_are_events(sim: SimVehicle, port: int) -> None:
    """Stopping the simulator is link_lost; a simulator back on the port is link_up again."""
    adapter = MavsdkVehicle(vehicle_config(port))
    await adapter.connect()
    try:
        events = adapter.link_events()
        assert (await anext(events)).state is LinkState.UP
        await asyncio.to_thread(sim.stop)
        lost = await asyncio.wait_for(anext(events), 5.0)
        assert lost.state is LinkState.LOST
        assert not adapter.telemetry().valid
        async with SimVehicle(sim_config(port)):
            back = await asyncio.wait_for(anext(events), 5.0)
            assert back.state is LinkState.UP
            await eventually(lambda: adapter.telemetry().valid, 3.0, "valid telemetry")
    finally:
        await adapter.close()


async def test_close_releases_mavsdk_threads(sim: SimVehicle, port: int) -> None:
    """close() destroys MAVSDK: its threads are joined, so none outlive the adapter."""
    threads_before = native_threads()
    adapter = MavsdkVehicle(vehicle_config(port))
    await adapter.connect()
    assert native_threads() > threads_before
    await adapter.close()
    await eventually(lambda: native_threads() <= threads_before, 5.0, "MAVSDK threads gone")
    result = await adapter.execute(Command(CommandKind.HOLD))
    assert (result.ok, result.sent) == (False, False)


async def test_dry_run_over_a_read_only_adapter_sends_nothing(sim: SimVehicle, port: int) -> None:
    """Shadow mode: real telemetry, no command and no parameter write reaches the vehicle."""
    source = MavsdkVehicle(vehicle_config(port, set_loss_action_hold=True), read_only=True)
    dry = DryRunVehicle(source)
    await dry.connect()
    try:
        assert dry.telemetry().valid
        for cmd in (velocity_ned(), Command(CommandKind.RETURN_TO_LAUNCH)):
            result = await dry.execute(cmd)
            assert (result.ok, result.sent) == (True, False)
        refused = await source.execute(Command(CommandKind.HOLD))
        assert (refused.ok, refused.sent) == (False, False)
        await asyncio.sleep(0.5)
        assert truth_mode(sim.truth()) == "HOLD"
        assert sim.get_param("COM_OBL_RC_ACT") == OffboardLossAction.POSITION
    finally:
        await dry.close()
