"""A recording fake of the `Vehicle` contract for unit tests: scripted telemetry, every command
kept, failures on demand.

It behaves like an obliging autopilot: a mode command that succeeds changes ``flight_mode`` in
the telemetry it returns, and a velocity setpoint puts it in OFFBOARD. Setpoint staleness is
judged against an injectable clock, lazily (on ``execute``, ``telemetry`` and ``tick``), so tests
drive time instead of sleeping.
"""

from __future__ import annotations

import asyncio
import dataclasses
import enum
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from typing import Any

from service.messages import Command, CommandKind, Telemetry
from service.vehicle.base import (
    SETPOINT_ARGS,
    CommandRecord,
    CommandResult,
    LinkEvent,
    LinkEventHub,
    LinkState,
    command_problem,
    mode_after,
)


class Failure(enum.StrEnum):
    """How a scripted command fails."""

    REJECT = "reject"  # the autopilot refuses: ok=False, sent=True
    TIMEOUT = "timeout"  # no answer: ok=False after ``timeout_delay_s``
    UNCONFIRMED = "unconfirmed"  # accepted, but the mode never shows in telemetry


@dataclass
class _Script:
    failure: Failure
    remaining: int  # failures left; < 0: forever


def default_telemetry(t_receive: float = 0.0) -> Telemetry:
    """A valid, linked, armed vehicle flying a mission at 20 m: a sensible starting script."""
    return Telemetry(
        t_receive=t_receive,
        valid=True,
        link_up=True,
        armed=True,
        in_air=True,
        flight_mode="MISSION",
        position_ned_m=(0.0, 0.0, -20.0),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_deg=(0.0, 0.0, 0.0),
        altitude_rel_m=20.0,
        mission_current=1,
        mission_total=4,
        home_lat_lon_alt=(47.397742, 8.545594, 488.0),
        position_lat_lon_alt=(47.397742, 8.545594, 508.0),
    )


class RecordingVehicle:
    """Implements `service.vehicle.base.Vehicle`; records every command, fails on request."""

    def __init__(
        self,
        telemetry: Telemetry | None = None,
        *,
        setpoint_timeout_s: float = 0.3,
        clock: Callable[[], float] = time.monotonic,
        timeout_delay_s: float = 0.0,
    ) -> None:
        self._clock = clock
        self._telemetry = telemetry if telemetry is not None else default_telemetry(clock())
        self.setpoint_timeout_s = setpoint_timeout_s
        self.timeout_delay_s = timeout_delay_s
        self._scripts: dict[CommandKind | None, _Script] = {}
        self._log: list[CommandRecord] = []
        self._hub = LinkEventHub()
        self._streaming = False
        self._setpoint: Command | None = None
        self._t_setpoint_s = 0.0
        self.connected = False
        self.closed = False

    # --- scripting ------------------------------------------------------------------------------

    def set_telemetry(self, **changes: Any) -> Telemetry:
        """Change fields of the scripted snapshot (``t_receive`` defaults to the clock)."""
        changes.setdefault("t_receive", self._clock())
        self._telemetry = dataclasses.replace(self._telemetry, **changes)
        return self._telemetry

    def fail(
        self, failure: Failure | str, kind: CommandKind | None = None, *, times: int = 1
    ) -> None:
        """Make the next ``times`` commands of ``kind`` (None: any kind) fail; -1: forever."""
        self._scripts[kind] = _Script(Failure(failure), times)

    def clear_failures(self) -> None:
        self._scripts.clear()

    def lose_link(self, detail: str = "scripted") -> None:
        """The link drops: telemetry turns invalid and subscribers hear LINK_LOST."""
        self.set_telemetry(link_up=False, valid=False)
        self._hub.publish(LinkEvent(LinkState.LOST, self._clock(), detail))

    def restore_link(self, detail: str = "scripted") -> None:
        self.set_telemetry(link_up=True, valid=True)
        self._hub.publish(LinkEvent(LinkState.UP, self._clock(), detail))

    def tick(self) -> None:
        """Judge setpoint staleness now, as the adapter's streamer would at its next beat."""
        if self._streaming and self._clock() - self._t_setpoint_s > self.setpoint_timeout_s:
            self._streaming = False
            stale = Command(CommandKind.HOLD, reason="setpoint stale")
            self._telemetry = dataclasses.replace(self._telemetry, flight_mode="HOLD")
            self._record(stale, CommandResult(ok=True, detail="setpoint stale", sent=True))
        if self._streaming and self._telemetry.flight_mode != "OFFBOARD":
            self._streaming = False  # the pilot (or a failsafe) took over: command nothing

    # --- the Vehicle contract -------------------------------------------------------------------

    async def connect(self) -> None:
        self.connected = True
        self._hub.publish(LinkEvent(LinkState.UP, self._clock(), "fake"))

    async def close(self) -> None:
        if self._streaming:
            self._streaming = False
            self._telemetry = dataclasses.replace(self._telemetry, flight_mode="HOLD")
            self._record(
                Command(CommandKind.HOLD, reason="closing"), CommandResult(True, "closing", True)
            )
        self.closed = True
        self._hub.close()

    def telemetry(self) -> Telemetry:
        self.tick()
        return self._telemetry

    def link_events(self) -> AsyncIterator[LinkEvent]:
        return self._hub.subscribe()

    @property
    def streaming(self) -> bool:
        return self._streaming

    @property
    def setpoint(self) -> Command | None:
        """The velocity setpoint being streamed, if any."""
        return self._setpoint if self._streaming else None

    @property
    def command_log(self) -> Sequence[CommandRecord]:
        return tuple(self._log)

    @property
    def commands(self) -> list[Command]:
        """Every command executed, in order (including the fake's own stale-setpoint HOLD)."""
        return [record.command for record in self._log]

    async def execute(self, cmd: Command) -> CommandResult:
        self.tick()
        problem = command_problem(cmd)
        if problem is not None:
            return self._record(cmd, CommandResult(ok=False, detail=problem, sent=False))
        is_setpoint = cmd.kind in SETPOINT_ARGS
        if not self._telemetry.link_up:
            # The adapter does not start OFFBOARD without a link; a mode command goes out but
            # cannot be confirmed without telemetry.
            if is_setpoint:
                return self._record(cmd, CommandResult(ok=False, detail="link down", sent=False))
            detail = "not confirmed (link down)"
            return self._record(cmd, CommandResult(ok=False, detail=detail, sent=True))

        if is_setpoint and self._streaming:
            # A refresh of a running stream: the adapter takes it without a mode change.
            self._setpoint, self._t_setpoint_s = cmd, self._clock()
            return self._record(cmd, CommandResult(ok=True, detail="refreshed", sent=True))

        failure = self._take_failure(cmd.kind)
        if failure is Failure.REJECT:
            return self._record(cmd, CommandResult(ok=False, detail="rejected", sent=True))
        if failure is Failure.TIMEOUT:
            await asyncio.sleep(self.timeout_delay_s)
            return self._record(cmd, CommandResult(ok=False, detail="timeout", sent=True))

        if cmd.kind is not CommandKind.STATUSTEXT:
            self._streaming = False  # any mode command ends a stream
        target = mode_after(cmd)
        if failure is Failure.UNCONFIRMED and target is not None:
            detail = f"mode {target} not confirmed"
            if is_setpoint:
                # As the adapter: never leave a setpoint PX4 might pick up later; HOLD.
                self._telemetry = dataclasses.replace(self._telemetry, flight_mode="HOLD")
                detail += "; HOLD commanded (ok=True)"
            return self._record(cmd, CommandResult(ok=False, detail=detail, sent=True))
        if target is not None:
            self._telemetry = dataclasses.replace(self._telemetry, flight_mode=target)
        if is_setpoint:
            self._streaming = True
            self._setpoint, self._t_setpoint_s = cmd, self._clock()
        return self._record(cmd, CommandResult(ok=True, detail="", sent=True))

    # --- internals ------------------------------------------------------------------------------

    def _take_failure(self, kind: CommandKind) -> Failure | None:
        for key in (kind, None):
            script = self._scripts.get(key)
            if script is None:
                continue
            if script.remaining > 0:
                script.remaining -= 1
                if script.remaining == 0:
                    del self._scripts[key]
            return script.failure
        return None

    def _record(self, cmd: Command, result: CommandResult) -> CommandResult:
        self._log.append(CommandRecord(self._clock(), cmd, result))
        return result
