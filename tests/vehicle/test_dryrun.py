"""The dry run logs every command as would_send and sends none."""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest
from structlog.testing import capture_logs

from service.messages import Command, CommandKind
from service.vehicle.base import LinkState, Vehicle
from service.vehicle.dryrun import DryRunVehicle
from service.vehicle.fake import RecordingVehicle


def velocity() -> Command:
    args = {"north_m_s": 1.0, "east_m_s": 0.0, "down_m_s": 0.0, "yaw_deg": 90.0}
    return Command(CommandKind.VELOCITY_NED, args, reason="avoid", frame_id=7)


def test_dry_run_is_a_vehicle() -> None:
    """DryRunVehicle satisfies the Vehicle protocol."""
    assert isinstance(DryRunVehicle(), Vehicle)


async def test_execute_logs_would_send_and_sends_nothing() -> None:
    """A mode command is logged with kind, args and reason, and returns sent=False."""
    vehicle = DryRunVehicle()
    cmd = Command(
        CommandKind.GOTO, {"lat_deg": 1.0, "lon_deg": 2.0, "alt_amsl_m": 3.0, "yaw_deg": 0}
    )
    with capture_logs() as logs:
        result = await vehicle.execute(cmd)
    assert (result.ok, result.sent) == (True, False)
    assert logs == [
        {
            "event": "would_send",
            "log_level": "info",
            "kind": "goto",
            "args": cmd.args,
            "reason": "",
            "frame_id": -1,
        }
    ]
    assert [r.command for r in vehicle.command_log] == [cmd]


async def test_setpoint_refreshes_stay_below_info() -> None:
    """Only the first setpoint of a stream is logged at INFO; refreshes are DEBUG."""
    vehicle = DryRunVehicle(setpoint_timeout_s=10.0)
    with capture_logs() as logs:
        for _ in range(5):
            await vehicle.execute(velocity())
    levels = [entry["log_level"] for entry in logs]
    assert levels == ["info", "debug", "debug", "debug", "debug"]
    assert logs[0]["stream_start"] is True
    assert not vehicle.streaming


async def test_wrapped_source_gives_telemetry_but_no_commands() -> None:
    """Telemetry and link events come from the wrapped source; commands never reach it."""
    source = RecordingVehicle()
    vehicle = DryRunVehicle(source)
    await vehicle.connect()
    assert vehicle.telemetry() == source.telemetry()
    events = vehicle.link_events()
    assert (await anext(events)).state is LinkState.UP
    await vehicle.execute(Command(CommandKind.HOLD))
    await vehicle.execute(velocity())
    assert source.commands == []
    await vehicle.close()
    assert source.closed


async def test_without_source_telemetry_is_invalid() -> None:
    """No telemetry source: the snapshot says so (invalid, link down)."""
    telemetry = DryRunVehicle().telemetry()
    assert not telemetry.valid
    assert not telemetry.link_up


async def test_malformed_command_is_refused() -> None:
    """The dry run refuses what the real adapter would refuse, with a warning."""
    vehicle = DryRunVehicle()
    with capture_logs() as logs:
        result = await vehicle.execute(Command(CommandKind.SET_MODE))
    assert not result.ok
    assert logs[0]["event"] == "command_refused"


@pytest.mark.parametrize("kind", [CommandKind.HOLD, CommandKind.STATUSTEXT])
async def test_every_kind_returns_unsent(kind: CommandKind) -> None:
    """Whatever the kind, nothing is sent."""
    args = {"text": "hello"} if kind is CommandKind.STATUSTEXT else {}
    result = await DryRunVehicle().execute(Command(kind, args))
    assert result.sent is False


@pytest.fixture
async def shadowed() -> AsyncIterator[tuple[RecordingVehicle, DryRunVehicle]]:
    """A dry run over a recording vehicle that flies a mission: (the real one, the dry run)."""
    source = RecordingVehicle()
    vehicle = DryRunVehicle(source)
    await vehicle.connect()
    yield source, vehicle
    await vehicle.close()


async def test_shadow_mode_shows_what_the_commands_would_have_done(
    shadowed: tuple[RecordingVehicle, DryRunVehicle],
) -> None:
    """After a would-be HOLD the telemetry shows HOLD (the real vehicle still flies its mission),
    so the decision logic does not take its own unsent command for a pilot override."""
    source, vehicle = shadowed
    assert vehicle.telemetry().flight_mode == "MISSION"
    await vehicle.execute(Command(CommandKind.HOLD))
    assert source.telemetry().flight_mode == "MISSION"
    assert vehicle.telemetry().flight_mode == "HOLD"
    await vehicle.execute(velocity())
    assert vehicle.telemetry().flight_mode == "OFFBOARD"
    assert vehicle.telemetry().position_ned_m == source.telemetry().position_ned_m


async def test_handing_back_ends_the_shadow(
    shadowed: tuple[RecordingVehicle, DryRunVehicle],
) -> None:
    """A would-be resume of the mission the vehicle is really flying: the real mode again."""
    source, vehicle = shadowed
    await vehicle.execute(Command(CommandKind.HOLD))
    await vehicle.execute(Command(CommandKind.RESUME_MISSION))
    with capture_logs() as logs:
        assert vehicle.telemetry().flight_mode == "MISSION"
    assert [e["event"] for e in logs] == ["dry_run_shadow_ended"]
    source.set_telemetry(flight_mode="POSCTL")
    assert vehicle.telemetry().flight_mode == "POSCTL"


async def test_a_real_mode_change_shows_through_the_shadow(
    shadowed: tuple[RecordingVehicle, DryRunVehicle],
) -> None:
    """The pilot switches mode during a shadowed hold: that change is real and must be seen."""
    source, vehicle = shadowed
    await vehicle.execute(Command(CommandKind.HOLD))
    assert vehicle.telemetry().flight_mode == "HOLD"
    source.set_telemetry(flight_mode="POSCTL")
    assert vehicle.telemetry().flight_mode == "POSCTL"
    source.set_telemetry(flight_mode="MISSION")
    assert vehicle.telemetry().flight_mode == "MISSION"  # the shadow does not come back


async def test_refused_commands_leave_no_shadow(
    shadowed: tuple[RecordingVehicle, DryRunVehicle],
) -> None:
    """A malformed command would not have changed anything."""
    _, vehicle = shadowed
    result = await vehicle.execute(Command(CommandKind.SET_MODE, {}))
    assert not result.ok
    assert vehicle.telemetry().flight_mode == "MISSION"
