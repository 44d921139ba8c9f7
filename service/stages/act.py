"""The act stage: every command, in order, carried out on the vehicle (or logged, in dry run).

The command channel never drops. ``Vehicle.execute`` reports every outcome as a result and
bounds its own waits, so the stage only records and logs: the adapter logs what it sends
(``command_sent``; the dry run ``would_send``), this stage the outcome (``command_done`` with
``ok``, ``detail`` and how long it took, or ``command_failed`` as a warning, which it also hands
to the decide stage through the status: a sidestep that failed becomes a hold). A velocity
setpoint that refreshes a running stream is DEBUG: there is one per frame while avoiding.
"""

from __future__ import annotations

import time

import structlog

from service.channels import CommandChannel
from service.health import Metrics, ServiceStatus
from service.messages import Command
from service.recorder import FlightRecorder
from service.vehicle.base import SETPOINT_ARGS, Vehicle

log = structlog.get_logger(__name__)

STAGE = "act"


async def run(
    commands_in: CommandChannel[Command],
    vehicle: Vehicle,
    *,
    status: ServiceStatus,
    metrics: Metrics,
    recorder: FlightRecorder,
    dry_run: bool = False,
) -> None:
    """Execute commands until ``commands_in`` is closed and drained.

    In dry run the vehicle (``DryRunVehicle``) logs each command as ``would_send`` itself, so
    this stage adds a line only when a command fails.
    """
    async for command in commands_in:
        refresh = command.kind in SETPOINT_ARGS and vehicle.streaming
        t0 = time.monotonic()
        result = await vehicle.execute(command)
        duration_s = round(time.monotonic() - t0, 4)
        status.last_command = command
        if result.sent:
            metrics.command_sent(command.kind.value)
        recorder.record(
            "command",
            {
                "kind": command.kind.value,
                "args": command.args,
                "reason": command.reason,
                "frame_id": command.frame_id,
                "ok": result.ok,
                "sent": result.sent,
                "detail": result.detail,
                "dry_run": dry_run,
            },
            t=command.t_decided or None,
        )
        fields = {
            "kind": command.kind.value,
            "args": command.args,
            "reason": command.reason,
            "frame_id": command.frame_id,
            "sent": result.sent,
            "detail": result.detail,
            "duration_s": duration_s,
        }
        if not result.ok:
            log.warning("command_failed", **fields)
            status.on_command_failed(command)
        elif dry_run:
            continue
        elif refresh:
            log.debug("command_done", **fields)
        else:
            log.info("command_done", **fields)
