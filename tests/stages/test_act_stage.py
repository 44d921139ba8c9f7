"""The act stage: commands in order onto the vehicle; dry run logs and sends nothing."""

from __future__ import annotations

import asyncio
import json

from stagekit import TIMEOUT_S, Deps
from structlog.testing import capture_logs

from service.channels import CommandChannel
from service.messages import Command, CommandKind
from service.recorder import FlightRecorder
from service.stages import act
from service.vehicle.dryrun import DryRunVehicle
from service.vehicle.fake import Failure, RecordingVehicle

SETPOINT = {"forward_m_s": 0.0, "right_m_s": 3.0, "down_m_s": 0.0, "yawspeed_deg_s": 0.0}


def queued(*commands: Command) -> CommandChannel[Command]:
    channel: CommandChannel[Command] = CommandChannel("commands")
    for command in commands:
        channel.put(command)
    channel.close()
    return channel


async def test_commands_are_executed_in_order(deps: Deps, recording: FlightRecorder) -> None:
    """Every command reaches the vehicle in order, is counted, recorded and logged once."""
    vehicle = RecordingVehicle()
    commands = [
        Command(CommandKind.VELOCITY_BODY, SETPOINT, "threat_avoid", 5, 1.0),
        Command(CommandKind.VELOCITY_BODY, SETPOINT, "threat_avoid", 6, 1.03),
        Command(CommandKind.HOLD, {}, "path_clear", 7, 1.06),
    ]
    with capture_logs() as logs:
        async with asyncio.timeout(TIMEOUT_S):
            await act.run(
                queued(*commands),
                vehicle,
                status=deps.status,
                metrics=deps.metrics,
                recorder=recording,
            )
    assert vehicle.commands == commands
    assert deps.status.last_command == commands[-1]
    info = [e for e in logs if e["event"] == "command_done" and e["log_level"] == "info"]
    assert [e["kind"] for e in info] == ["velocity_body", "hold"]  # the refresh is DEBUG
    text = deps.metrics.render().decode()
    assert 'sidestep_commands_sent_total{kind="velocity_body"} 2.0' in text
    path = recording.path
    assert path is not None
    recording.close()
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["kind"] for r in records if r["type"] == "command"] == [
        "velocity_body",
        "velocity_body",
        "hold",
    ]


async def test_a_failed_command_is_a_warning(deps: Deps) -> None:
    """A refused command is logged as command_failed with its detail; the stage goes on."""
    vehicle = RecordingVehicle()
    vehicle.fail(Failure.REJECT, CommandKind.HOLD)
    with capture_logs() as logs:
        async with asyncio.timeout(TIMEOUT_S):
            await act.run(
                queued(Command(CommandKind.HOLD), Command(CommandKind.HOLD)),
                vehicle,
                status=deps.status,
                metrics=deps.metrics,
                recorder=deps.recorder,
            )
    failed = [e for e in logs if e["event"] == "command_failed"]
    assert len(failed) == 1
    assert failed[0]["log_level"] == "warning"
    assert failed[0]["detail"] == "rejected"
    assert len(vehicle.commands) == 2
    # ... and handed to the decision logic, once
    assert deps.status.take_failed_commands() == (Command(CommandKind.HOLD),)
    assert deps.status.take_failed_commands() == ()


async def test_dry_run_logs_would_send_and_sends_nothing(deps: Deps) -> None:
    """Under --dry-run every command is logged as would_send and none is sent."""
    vehicle = DryRunVehicle()
    commands = [
        Command(CommandKind.VELOCITY_BODY, SETPOINT, "threat_avoid", 5, 1.0),
        Command(CommandKind.HOLD, {}, "path_clear", 7, 1.06),
    ]
    with capture_logs() as logs:
        async with asyncio.timeout(TIMEOUT_S):
            await act.run(
                queued(*commands),
                vehicle,
                status=deps.status,
                metrics=deps.metrics,
                recorder=deps.recorder,
                dry_run=True,
            )
    would = [e for e in logs if e["event"] == "would_send"]
    assert [e["kind"] for e in would] == ["velocity_body", "hold"]
    assert not [r for r in vehicle.command_log if r.result.sent]
    assert "sidestep_commands_sent_total{" not in deps.metrics.render().decode()
    assert deps.status.last_command == commands[-1]
