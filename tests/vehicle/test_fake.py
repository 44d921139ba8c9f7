"""The recording fake honours the Vehicle contract the decision core and the act stage rely on."""

from __future__ import annotations

import asyncio

import pytest

from service.messages import Command, CommandKind
from service.vehicle.base import (
    CommandResult,
    LinkState,
    Vehicle,
    command_problem,
)
from service.vehicle.fake import Failure, RecordingVehicle


class Clock:
    """A hand-driven monotonic clock."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def velocity(forward_m_s: float = 1.0) -> Command:
    args = {"forward_m_s": forward_m_s, "right_m_s": 0.0, "down_m_s": 0.0, "yawspeed_deg_s": 0.0}
    return Command(CommandKind.VELOCITY_BODY, args, reason="test")


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def fake(clock: Clock) -> RecordingVehicle:
    return RecordingVehicle(clock=clock, setpoint_timeout_s=0.3)


def test_fake_is_a_vehicle(fake: RecordingVehicle) -> None:
    """The fake satisfies the Vehicle protocol (so it can stand in for the adapter)."""
    assert isinstance(fake, Vehicle)


async def test_records_every_command_in_order(fake: RecordingVehicle) -> None:
    """Each executed command lands in the log with its result."""
    await fake.execute(Command(CommandKind.HOLD, reason="a"))
    await fake.execute(Command(CommandKind.RESUME_MISSION, reason="b"))
    assert [c.reason for c in fake.commands] == ["a", "b"]
    assert all(r.result == CommandResult(ok=True, detail="", sent=True) for r in fake.command_log)


async def test_successful_mode_command_changes_telemetry_mode(fake: RecordingVehicle) -> None:
    """An obliging autopilot: HOLD shows as HOLD in the next snapshot."""
    assert fake.telemetry().flight_mode == "MISSION"
    await fake.execute(Command(CommandKind.HOLD))
    assert fake.telemetry().flight_mode == "HOLD"
    await fake.execute(Command(CommandKind.SET_MODE, {"mode": "posctl"}))
    assert fake.telemetry().flight_mode == "POSCTL"


async def test_scripted_reject_fails_once_then_succeeds(fake: RecordingVehicle) -> None:
    """fail(REJECT, kind) makes exactly the next command of that kind fail."""
    fake.fail(Failure.REJECT, CommandKind.HOLD)
    first = await fake.execute(Command(CommandKind.HOLD))
    second = await fake.execute(Command(CommandKind.HOLD))
    assert (first.ok, first.detail, first.sent) == (False, "rejected", True)
    assert second.ok


async def test_scripted_timeout_waits_then_fails(clock: Clock) -> None:
    """A TIMEOUT failure returns ok=False after the configured delay."""
    fake = RecordingVehicle(clock=clock, timeout_delay_s=0.01)
    fake.fail(Failure.TIMEOUT)
    result = await fake.execute(Command(CommandKind.RETURN_TO_LAUNCH))
    assert (result.ok, result.detail) == (False, "timeout")


async def test_unconfirmed_mode_change_leaves_mode_alone(fake: RecordingVehicle) -> None:
    """A mode change that does not stick is not ok and the old mode stays in telemetry."""
    fake.fail(Failure.UNCONFIRMED, CommandKind.RESUME_MISSION, times=-1)
    await fake.execute(Command(CommandKind.HOLD))
    for _ in range(3):
        result = await fake.execute(Command(CommandKind.RESUME_MISSION))
        assert not result.ok
        assert "not confirmed" in result.detail
    assert fake.telemetry().flight_mode == "HOLD"


async def test_setpoint_starts_stream_and_offboard(fake: RecordingVehicle) -> None:
    """A velocity setpoint enters OFFBOARD and streams; a refresh keeps it going."""
    await fake.execute(velocity(1.0))
    assert fake.streaming
    assert fake.telemetry().flight_mode == "OFFBOARD"
    refreshed = await fake.execute(velocity(2.0))
    assert refreshed.detail == "refreshed"
    assert fake.setpoint is not None
    assert fake.setpoint.args["forward_m_s"] == 2.0


async def test_stale_setpoint_stops_stream_and_holds(fake: RecordingVehicle, clock: Clock) -> None:
    """No refresh within setpoint_timeout_s: the stream stops and HOLD is recorded."""
    await fake.execute(velocity())
    clock.now_s += 0.31
    fake.tick()
    assert not fake.streaming
    assert fake.telemetry().flight_mode == "HOLD"
    assert fake.commands[-1] == Command(CommandKind.HOLD, reason="setpoint stale")


async def test_pilot_override_stops_stream_without_command(fake: RecordingVehicle) -> None:
    """When the mode leaves OFFBOARD under the stream, it stops and commands nothing."""
    await fake.execute(velocity())
    fake.set_telemetry(flight_mode="POSCTL")
    fake.tick()
    assert not fake.streaming
    assert [c.kind for c in fake.commands] == [CommandKind.VELOCITY_BODY]


async def test_malformed_command_is_refused_unsent(fake: RecordingVehicle) -> None:
    """A setpoint missing an argument is refused and nothing is sent."""
    result = await fake.execute(Command(CommandKind.VELOCITY_NED, {"north_m_s": 1.0}))
    assert (result.ok, result.sent) == (False, False)
    assert "missing" in result.detail
    assert not fake.streaming


async def test_link_events_report_state_then_changes(fake: RecordingVehicle) -> None:
    """A subscriber hears the current state first, then each change, until close()."""
    await fake.connect()
    events = fake.link_events()
    assert (await anext(events)).state is LinkState.UP
    fake.lose_link()
    assert (await anext(events)).state is LinkState.LOST
    assert not fake.telemetry().valid
    fake.restore_link()
    assert (await anext(events)).state is LinkState.UP
    await fake.close()
    with pytest.raises(StopAsyncIteration):
        await asyncio.wait_for(anext(events), 1.0)


async def test_setpoint_refused_while_link_down(fake: RecordingVehicle) -> None:
    """No offboard start without a link."""
    fake.lose_link()
    result = await fake.execute(velocity())
    assert (result.ok, result.sent, result.detail) == (False, False, "link down")


@pytest.mark.parametrize(
    ("command", "fragment"),
    [
        (Command(CommandKind.GOTO, {"lat_deg": 1.0, "lon_deg": 2.0, "alt_amsl_m": 3.0}), "yaw_deg"),
        (
            Command(
                CommandKind.VELOCITY_NED,
                {"north_m_s": float("nan"), "east_m_s": 0.0, "down_m_s": 0.0, "yaw_deg": 0.0},
            ),
            "finite",
        ),
        (Command(CommandKind.SET_MODE, {"mode": 3}), "string"),
        (Command(CommandKind.STATUSTEXT, {"text": "x", "severity": "loud"}), "severity"),
    ],
)
def test_command_problem_names_the_fault(command: Command, fragment: str) -> None:
    """command_problem says what is wrong with a malformed command."""
    problem = command_problem(command)
    assert problem is not None
    assert fragment in problem


def test_command_problem_accepts_well_formed_commands() -> None:
    """Well-formed commands have no problem."""
    assert command_problem(velocity()) is None
    assert command_problem(Command(CommandKind.HOLD)) is None
    assert command_problem(Command(CommandKind.STATUSTEXT, {"text": "hi"})) is None
