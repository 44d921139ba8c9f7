"""Dry run (``sidestep run --dry-run``, shadow mode): every command is logged as ``would_send``
and none is sent.

Telemetry may still come from a real autopilot: wrap a read-only `MavsdkVehicle` so the
pipeline sees the real flight while the autopilot hears nothing from us. Without a source the
telemetry stays invalid and the link down.

Shadow mode: the vehicle never takes the mode a would-be command asks for, and the decision
logic would read that as a pilot override after the first command and fall silent (YIELDED).
So the telemetry shows the flight mode the command would have left the vehicle in, for as long
as the real mode stays what it was when that command was decided; a real mode change (the pilot,
a failsafe, the mission's end) ends the shadow and shows through, as it would in flight.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, replace

import structlog

from service.messages import Command, CommandKind, Telemetry
from service.vehicle.base import (
    SETPOINT_ARGS,
    CommandRecord,
    CommandResult,
    LinkEvent,
    LinkEventHub,
    Vehicle,
    command_problem,
    mode_after,
    no_telemetry,
)

log = structlog.get_logger()


@dataclass(frozen=True, slots=True)
class _Shadow:
    mode: str  # what the would-be commands left the vehicle in
    real_mode: str  # the real flight mode when the shadow began


class DryRunVehicle:
    """Implements `Vehicle`; ``execute`` sends nothing and returns ``sent=False``.

    ``telemetry_source`` is used for ``connect``, ``close``, ``telemetry`` and ``link_events``
    only; it must be read-only (``MavsdkVehicle(config, read_only=True)``) so that not even its
    start-up parameter fix is written.
    """

    def __init__(
        self, telemetry_source: Vehicle | None = None, *, setpoint_timeout_s: float = 0.3
    ) -> None:
        self._source = telemetry_source
        self._setpoint_timeout_s = setpoint_timeout_s
        self._hub = LinkEventHub()  # used only without a source: then it never reports a link
        self._log: list[CommandRecord] = []
        self._t_last_setpoint_s = -float("inf")
        self._shadow: _Shadow | None = None

    async def connect(self) -> None:
        if self._source is not None:
            await self._source.connect()

    async def close(self) -> None:
        if self._source is not None:
            await self._source.close()
        self._hub.close()

    def telemetry(self) -> Telemetry:
        """The source's telemetry, with the shadow flight mode while there is one."""
        real = self._source.telemetry() if self._source is not None else no_telemetry()
        shadow = self._shadow
        if shadow is None or not real.valid:
            return real
        if real.flight_mode != shadow.real_mode or real.flight_mode == shadow.mode:
            self._shadow = None  # the vehicle changed mode by itself, or we handed back
            log.info("dry_run_shadow_ended", shadow_mode=shadow.mode, real_mode=real.flight_mode)
            return real
        return replace(real, flight_mode=shadow.mode)

    def link_events(self) -> AsyncIterator[LinkEvent]:
        return self._source.link_events() if self._source is not None else self._hub.subscribe()

    @property
    def streaming(self) -> bool:
        """Never: nothing is ever streamed in a dry run."""
        return False

    @property
    def command_log(self) -> Sequence[CommandRecord]:
        return tuple(self._log)

    async def execute(self, cmd: Command) -> CommandResult:
        """Log what would go out; refuse what the real adapter would refuse as malformed."""
        problem = command_problem(cmd)
        now = time.monotonic()
        if problem is not None:
            result = CommandResult(ok=False, detail=problem, sent=False)
            log.warning("command_refused", kind=cmd.kind.value, detail=problem, dry_run=True)
        else:
            result = CommandResult(ok=True, detail="dry run", sent=False)
            fields = {"kind": cmd.kind.value, "args": cmd.args, "reason": cmd.reason}
            if cmd.kind in SETPOINT_ARGS:
                # The real adapter would enter OFFBOARD only when a stream starts; refreshes
                # are per frame, so they stay below INFO.
                starts = now - self._t_last_setpoint_s > self._setpoint_timeout_s
                self._t_last_setpoint_s = now
                if starts:
                    log.info("would_send", stream_start=True, **fields)
                else:
                    log.debug("would_send", **fields)
            else:
                if cmd.kind is not CommandKind.STATUSTEXT:
                    self._t_last_setpoint_s = -float("inf")  # a mode command ends the stream
                log.info("would_send", frame_id=cmd.frame_id, **fields)
        if result.ok:
            self._follow(cmd)
        self._log.append(CommandRecord(now, cmd, result))
        return result

    def _follow(self, cmd: Command) -> None:
        """Start or move the shadow mode to where ``cmd`` would have left the vehicle."""
        target = mode_after(cmd)
        if target is None or self._source is None:
            return
        real = self._source.telemetry()
        if not real.valid:
            return
        base = self._shadow.real_mode if self._shadow is not None else real.flight_mode
        self._shadow = _Shadow(target, base)
