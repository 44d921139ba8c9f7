"""The vehicle boundary: what the pipeline may ask of an autopilot, and what it hears back.

Three implementations share this contract: the MAVSDK adapter (the only module that imports
mavsdk), the dry run (logs commands, sends none) and a recording fake for unit tests.

The contract, in the words the decision core relies on:

- ``telemetry()`` never blocks and never raises; it returns the latest snapshot, with
  ``valid=False`` and ``link_up=False`` while the link is down.
- ``execute()`` reports every outcome as a `CommandResult`: refused, timed out or never confirmed
  by telemetry are ``ok=False`` with a ``detail``; it raises only ``CancelledError``. ``sent``
  says whether anything reached the autopilot (False in dry run and for refused input).
- Mode changes (HOLD, GOTO, RESUME_MISSION, SET_MODE, RETURN_TO_LAUNCH, entering OFFBOARD) are
  ok only once telemetry shows the new mode.
- **Setpoints.** VELOCITY_BODY / VELOCITY_NED are setpoints, not one-shot commands: the vehicle
  streams the latest one at its setpoint rate only while the caller keeps re-issuing it. A
  setpoint older than ``setpoint_timeout_s`` is stale: streaming stops and the vehicle commands
  HOLD by itself (recorded in the command log with reason ``setpoint stale``). STOP_SETPOINTS
  stops streaming and leaves the vehicle in HOLD; so does any other mode command. If the flight
  mode leaves OFFBOARD under us (pilot, failsafe) streaming stops and nothing is commanded:
  the pilot wins.
- ``link_events()`` yields the link state now, then every change, until the vehicle closes.
"""

from __future__ import annotations

import asyncio
import enum
import math
from collections.abc import AsyncIterator, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Final, Protocol, runtime_checkable

from service.messages import Command, CommandKind, Telemetry


@dataclass(frozen=True, slots=True)
class CommandResult:
    """What became of one command: ``sent`` is True once anything went out to the autopilot."""

    ok: bool
    detail: str = ""
    sent: bool = False


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """One entry of a vehicle's command log (closed-loop checks read it)."""

    t_s: float  # monotonic seconds when the command finished
    command: Command
    result: CommandResult


class LinkState(enum.StrEnum):
    UP = "link_up"
    LOST = "link_lost"


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """The autopilot link came up or was lost (``t_s`` monotonic seconds)."""

    state: LinkState
    t_s: float
    detail: str = ""


@runtime_checkable
class Vehicle(Protocol):
    """An autopilot as the pipeline sees it; see the module docstring for the contract."""

    async def connect(self) -> None:
        """Open the link and wait for the autopilot (raises VehicleTimeout when none appears)."""
        ...

    async def close(self) -> None:
        """Stop streaming (leaving the vehicle in HOLD if we streamed) and release the link."""
        ...

    def telemetry(self) -> Telemetry:
        """The latest snapshot; never blocks."""
        ...

    async def execute(self, cmd: Command) -> CommandResult:
        """Carry out one command; every outcome is a result, never an exception."""
        ...

    def link_events(self) -> AsyncIterator[LinkEvent]:
        """The current link state, then each change, until close()."""
        ...

    @property
    def streaming(self) -> bool:
        """True while a fresh velocity setpoint is being streamed to the autopilot."""
        ...

    @property
    def command_log(self) -> Sequence[CommandRecord]:
        """Every command executed so far, in order, with its result."""
        ...


#: Setpoint kinds and the argument names each needs (units in the names).
SETPOINT_ARGS: dict[CommandKind, tuple[str, ...]] = {
    CommandKind.VELOCITY_BODY: ("forward_m_s", "right_m_s", "down_m_s", "yawspeed_deg_s"),
    CommandKind.VELOCITY_NED: ("north_m_s", "east_m_s", "down_m_s", "yaw_deg"),
}
_REQUIRED_ARGS: dict[CommandKind, tuple[str, ...]] = {
    **SETPOINT_ARGS,
    CommandKind.GOTO: ("lat_deg", "lon_deg", "alt_amsl_m", "yaw_deg"),
    CommandKind.SET_MODE: ("mode",),
    CommandKind.STATUSTEXT: ("text",),
}
STATUSTEXT_SEVERITIES = (
    "debug",
    "info",
    "notice",
    "warning",
    "error",
    "critical",
    "alert",
    "emergency",
)


def command_problem(cmd: Command) -> str | None:
    """Why ``cmd`` cannot be carried out as given, or None; all implementations agree on this.

    A malformed command is a decision-core bug; it is refused (``ok=False, sent=False``) rather
    than half-executed.
    """
    missing = [name for name in _REQUIRED_ARGS.get(cmd.kind, ()) if name not in cmd.args]
    if missing:
        return f"{cmd.kind.value}: missing argument(s) {', '.join(missing)}"
    if cmd.kind in SETPOINT_ARGS or cmd.kind is CommandKind.GOTO:
        for name in _REQUIRED_ARGS[cmd.kind]:
            value = cmd.args[name]
            if not isinstance(value, int | float) or not math.isfinite(value):
                return f"{cmd.kind.value}: {name}={value!r} is not a finite number"
    if cmd.kind is CommandKind.SET_MODE and not isinstance(cmd.args["mode"], str):
        return f"set_mode: mode={cmd.args['mode']!r} is not a string"
    if cmd.kind is CommandKind.STATUSTEXT:
        severity = cmd.args.get("severity", "info")
        if str(severity).lower() not in STATUSTEXT_SEVERITIES:
            return f"statustext: severity={severity!r} is not one of {STATUSTEXT_SEVERITIES}"
    return None


#: The flight mode (MAVSDK FlightMode name) each command leaves an obeying PX4 in.
_MODE_AFTER: Final[Mapping[CommandKind, str]] = MappingProxyType(
    {
        CommandKind.VELOCITY_BODY: "OFFBOARD",
        CommandKind.VELOCITY_NED: "OFFBOARD",
        CommandKind.STOP_SETPOINTS: "HOLD",
        CommandKind.HOLD: "HOLD",
        CommandKind.GOTO: "HOLD",  # PX4 flies a reposition in Hold (AUTO.LOITER)
        CommandKind.RESUME_MISSION: "MISSION",
        CommandKind.RETURN_TO_LAUNCH: "RETURN_TO_LAUNCH",
    }
)


def mode_after(cmd: Command) -> str | None:
    """The flight mode ``cmd`` leaves an obeying autopilot in (None: it changes no mode)."""
    if cmd.kind is CommandKind.SET_MODE:
        return str(cmd.args["mode"]).upper()
    return _MODE_AFTER.get(cmd.kind)


def no_telemetry(t_receive: float = 0.0) -> Telemetry:
    """The snapshot before anything was heard: invalid, link down, nothing known."""
    return Telemetry(
        t_receive=t_receive,
        valid=False,
        link_up=False,
        armed=False,
        in_air=False,
        flight_mode="UNKNOWN",
        position_ned_m=(math.nan, math.nan, math.nan),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_deg=(math.nan, math.nan, math.nan),
        altitude_rel_m=math.nan,
    )


class LinkEventHub:
    """Fan-out of link events: every ``subscribe()`` gets the current state, then each change.

    Link events are rare (a handful per flight), so each subscriber's queue is unbounded; a
    subscriber that never reads only costs a few objects.
    """

    def __init__(self) -> None:
        self._queues: list[asyncio.Queue[LinkEvent | None]] = []
        self._last: LinkEvent | None = None
        self._closed = False

    @property
    def last(self) -> LinkEvent | None:
        return self._last

    def publish(self, event: LinkEvent) -> None:
        """Deliver ``event`` to every subscriber, unless it repeats the current state."""
        if self._closed or (self._last is not None and self._last.state is event.state):
            return
        self._last = event
        for queue in self._queues:
            queue.put_nowait(event)

    def close(self) -> None:
        """End every subscription (their iterators finish)."""
        self._closed = True
        for queue in self._queues:
            queue.put_nowait(None)

    async def subscribe(self) -> AsyncIterator[LinkEvent]:
        queue: asyncio.Queue[LinkEvent | None] = asyncio.Queue()
        if self._last is not None:
            queue.put_nowait(self._last)
        if self._closed:
            queue.put_nowait(None)
        self._queues.append(queue)
        try:
            while (event := await queue.get()) is not None:
                yield event
        finally:
            self._queues.remove(queue)
