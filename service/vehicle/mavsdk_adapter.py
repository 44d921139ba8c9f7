"""The MAVSDK adapter: the one module that imports mavsdk (4.x, the native ctypes binding).

`MavsdkVehicle` owns the autopilot link. It folds MAVSDK's telemetry streams into one latest
`Telemetry`, reports link loss and return, streams velocity setpoints only while the caller keeps
them fresh, and confirms every mode change from telemetry, retrying within a bound. It never
arms, takes off or lands. `HarnessOps` (arm, take off, upload a mission) exists for the test
harness (`service.vehicle.harness`) only; the service never constructs it.

MAVSDK facts this module relies on (read from the mavsdk 4.1 sources):

- Every ``*Async`` plugin call runs the blocking C call in the loop's default executor.
  Cancelling the await does not stop the thread, so calls go through `_call`, which keeps
  each one tracked until its thread returns; `close` waits for them before destroying MAVSDK
  (destroying under a running call is a use-after-free in C).
- ``subscribe_*`` generators unsubscribe in their ``finally``; they are closed before
  ``Mavsdk.destroy()``. ``destroy()`` joins MAVSDK's threads, so it runs in a worker thread.
- Offboard: ``set_velocity_*`` stores the setpoint and MAVSDK re-sends it at 20 Hz until
  ``offboard.stop()`` (which stops that re-send and then commands Hold), or until a HEARTBEAT
  shows a mode other than OFFBOARD more than 3 s after ``offboard.start()``. ``start()`` without a
  setpoint fails with NO_SETPOINT_SET. So leaving offboard always goes through ``stop()``.
- The flight mode comes from the autopilot's HEARTBEAT (1 Hz on PX4; MAVSDK reports the mode
  once per HEARTBEAT, changed or not): a mode change shows 50-1100 ms after PX4 switched, and a
  switch PX4 ACKed may still not happen. So mode changes are confirmed by a HEARTBEAT that
  arrived after the request, asked for at once with MAV_CMD_REQUEST_MESSAGE(HEARTBEAT).
- ``Mission`` progress is only reported for a mission this MAVSDK instance uploaded or
  downloaded; ``MissionRaw`` progress reports MISSION_CURRENT's raw sequence number for any
  mission, so ``Telemetry.mission_current`` is the MAVLink item sequence number.
- No plugin switches to POSCTL/ALTCTL/...; those go out as MAV_CMD_DO_SET_MODE (PX4 custom
  main mode) through ``MavlinkDirect.send_command``.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import math
import time
from collections import deque
from collections.abc import AsyncGenerator, AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final, TypeVar

import structlog
from mavsdk import LogLevel, log_subscribe
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.mission_raw import MissionItem as RawMissionItem
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.server_utility import ServerUtilityAsync, StatusTextType
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from service.config import VehicleConfig
from service.errors import ConfigError, VehicleError, VehicleTimeout
from service.messages import Command, CommandKind, Telemetry
from service.vehicle.base import (
    SETPOINT_ARGS,
    CommandRecord,
    CommandResult,
    LinkEvent,
    LinkEventHub,
    LinkState,
    command_problem,
    no_telemetry,
)

log = structlog.get_logger()
T = TypeVar("T")

URL_SCHEMES: Final = ("udpin", "udpout", "udp", "tcpin", "tcpout", "tcp", "serial")
#: PX4 COM_OBL_RC_ACT (offboard loss action) values, PX4 v1.14+.
OFFBOARD_LOSS_ACTIONS: Final = {
    0: "Position",
    1: "Altitude",
    2: "Stabilized",
    3: "Return",
    4: "Land",
    5: "Hold",
    6: "Terminate",
    7: "Disarm",
}
_LOSS_ACTION_HOLD: Final = 5
#: PX4 custom main modes for MAV_CMD_DO_SET_MODE (px4_custom_mode.h), for modes no plugin sets.
_PX4_MAIN_MODE: Final = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "ACRO": 5, "STABILIZED": 7}
_MODE_ALIASES: Final = {
    "LOITER": "HOLD",
    "AUTO.LOITER": "HOLD",
    "AUTO.MISSION": "MISSION",
    "RTL": "RETURN_TO_LAUNCH",
    "RETURN": "RETURN_TO_LAUNCH",
    "AUTO.RTL": "RETURN_TO_LAUNCH",
    "POSITION": "POSCTL",
    "ALTITUDE": "ALTCTL",
}
_MAV_CMD_DO_SET_MODE: Final = 176
_MAV_CMD_REQUEST_MESSAGE: Final = 512
_MAVLINK_MSG_HEARTBEAT: Final = 0
_AUTOPILOT_COMPONENT: Final = 1  # MAV_COMP_ID_AUTOPILOT1
_HEARTBEAT_REQUEST_TIMEOUT_S: Final = 0.5
#: On staleness, wait this long for a fresh HEARTBEAT before commanding HOLD.
_STALE_MODE_CHECK_S: Final = 0.25
#: After a mode request, ask for HEARTBEATs this long apart until the mode shows (PX4's
#: commander may switch a few ms after its ACK, so the first answer can still be the old mode).
_HEARTBEAT_REQUEST_PERIOD_S: Final = 0.15
_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: Final = 1
_STATUSTEXT_MAX_CHARS: Final = 50  # MAVLink STATUSTEXT.text is char[50]
_LINK_WATCH_PERIOD_S: Final = 0.1
_DRAIN_MARGIN_S: Final = 5.0  # MAVSDK's own command timeouts end every call well within this


def validate_url(url: str) -> str:
    """``url`` if MAVSDK can open it (udpin, udpout, udp, tcpin, ...), else ConfigError."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in URL_SCHEMES or not rest:
        reason = f"expected <scheme>://..., scheme one of {', '.join(URL_SCHEMES)}"
        raise ConfigError("vehicle", [("vehicle.url", url, reason)])
    return url


def canonical_mode(name: str) -> str:
    """A mode name as MAVSDK's FlightMode spells it ("hold", "AUTO.LOITER" -> "HOLD")."""
    key = name.strip().upper()
    return _MODE_ALIASES.get(key, key)


def _mavsdk_log(level: LogLevel, message: str, file: str | None, line: int) -> bool:
    """Route MAVSDK's own log lines into structlog instead of its stdout printer."""
    if level >= LogLevel.ERROR:
        log.error("mavsdk", message=message)
    elif level >= LogLevel.WARN:
        log.warning("mavsdk", message=message)
    else:
        log.debug("mavsdk", message=message, file=file, line=line)
    return True  # handled: MAVSDK prints nothing itself


@dataclass
class _State:
    """The latest value of every telemetry stream; mutated only on the event loop."""

    t_last_s: float = -math.inf  # monotonic time of the latest message of any stream
    have_position: bool = False
    armed: bool = False
    in_air: bool = False
    flight_mode: str = "UNKNOWN"
    mode_reports: int = 0  # flight-mode reports so far: MAVSDK gives one per HEARTBEAT
    position_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude_deg: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    altitude_rel_m: float = math.nan
    mission_current: int = -1
    mission_total: int = 0
    home: tuple[float, float, float] | None = None
    position: tuple[float, float, float] | None = None
    health_ok: bool = False
    landed_state: str = "UNKNOWN"


@dataclass(frozen=True, slots=True)
class _Setpoint:
    kind: CommandKind
    values: tuple[float, float, float, float]
    t_fresh_s: float  # monotonic time the caller last issued it


class MavsdkVehicle:
    """Implements `service.vehicle.base.Vehicle` over MAVSDK (see the module docstring).

    ``read_only`` (dry run): telemetry only; ``execute`` refuses and no parameter is written.
    """

    def __init__(
        self, config: VehicleConfig, *, read_only: bool = False, command_log_size: int = 10_000
    ) -> None:
        self._cfg = config
        self._read_only = read_only
        self._url = validate_url(config.url)
        self._mavsdk: Mavsdk | None = None
        self._system: System | None = None
        self._telemetry_plugin: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._mission: Any = None
        self._param: Any = None
        self._server_utility: Any = None
        self._mavlink_direct: Any = None
        self._state = _State()
        self._mode_event = asyncio.Event()  # set (and replaced) at every flight-mode change
        self._mavsdk_connected = True
        self._link_up = False
        self._hub = LinkEventHub()
        self._log: deque[CommandRecord] = deque(maxlen=command_log_size)
        self._control = asyncio.Lock()  # one mode-changing operation at a time
        self._setpoint: _Setpoint | None = None
        self._streaming = False
        self._starting_offboard = False
        self._offboard_confirmed = False
        self._stream_task: asyncio.Task[None] | None = None
        self._inflight: set[asyncio.Future[Any]] = set()
        self._offboard_inflight: set[asyncio.Future[Any]] = set()
        self._tg: asyncio.TaskGroup | None = None
        self._runner: asyncio.Task[None] | None = None
        self._failure: str | None = None
        self._closed = False

    # --- lifecycle ------------------------------------------------------------------------------

    async def connect(self) -> None:
        """Open the link, pick the autopilot, start telemetry; VehicleTimeout if none appears."""
        if self._mavsdk is not None:
            raise VehicleError("connect() called twice")
        deadline = time.monotonic() + self._cfg.connect_timeout_s
        log_subscribe(_mavsdk_log)
        self._mavsdk = Mavsdk(
            Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        )
        try:
            try:
                await self._call(
                    "add_any_connection",
                    lambda: self._require_mavsdk().add_any_connection(self._url),
                )
            except MavsdkError as exc:
                raise VehicleError(f"cannot open {self._url}: {exc}") from exc
            self._system = await self._find_autopilot(deadline)
            self._make_plugins(self._system)
            ready = asyncio.Event()
            # One supervisor task owns every background task in a TaskGroup: connect()/close()
            # bracket the adapter's life, not one `async with`. A crash is logged, reported as
            # link lost and refuses further commands (`_on_runner_done`).
            self._runner = asyncio.create_task(self._supervise(ready), name="vehicle-supervisor")
            self._runner.add_done_callback(self._on_runner_done)
            await ready.wait()
            await self._wait_first_telemetry(deadline)
            await self._check_offboard_loss_params()
        except BaseException:
            await self._teardown()
            raise

    async def close(self) -> None:
        """Leave HOLD if we were streaming, stop background work, then destroy MAVSDK."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._offboard is not None and self._failure is None:
                async with self._control:
                    if self._streaming or await self._stale_offboard():
                        result = await self._leave_offboard(reason="closing")
                        log.info("offboard_released_on_close", ok=result.ok, detail=result.detail)
        finally:
            await self._teardown()

    async def _teardown(self) -> None:
        if self._runner is not None:
            self._runner.cancel()
            await asyncio.wait({self._runner})
        pending = set(self._inflight)
        if pending:
            _, still = await asyncio.wait(
                pending, timeout=self._cfg.command_timeout_s + _DRAIN_MARGIN_S
            )
            if still:
                # Destroying MAVSDK under a running C call would be a use-after-free; leave
                # the instance to the process exit instead.
                log.error("mavsdk_destroy_skipped", calls_still_running=len(still))
                self._mavsdk = None
        self._hub.close()
        self._plugins_release()
        mavsdk, self._mavsdk = self._mavsdk, None
        if mavsdk is not None:
            try:
                async with asyncio.timeout(_DRAIN_MARGIN_S):
                    # destroy() joins MAVSDK's threads: off the loop, and bounded.
                    await asyncio.to_thread(mavsdk.destroy)
            except TimeoutError:
                log.warning("mavsdk_destroy_slow", timeout_s=_DRAIN_MARGIN_S)

    def _plugins_release(self) -> None:
        self._telemetry_plugin = self._action = self._offboard = self._mission = None
        self._param = self._server_utility = self._mavlink_direct = None
        self._system = None

    def _require_mavsdk(self) -> Mavsdk:
        if self._mavsdk is None:
            raise VehicleError("not connected")
        return self._mavsdk

    async def _find_autopilot(self, deadline: float) -> System:
        """The system that has an autopilot component (compid 1), not the first heartbeat.

        PX4 forwards the ground station's HEARTBEAT (e.g. system 245) onto the offboard link;
        that system has no autopilot component and is never picked.
        """
        want = self._cfg.autopilot_system_id
        ignored: set[int] = set()
        while True:
            systems = await self._call("get_systems", self._require_mavsdk().get_systems)
            for system in systems:
                sysid = await system.get_system_id()
                if await system.has_autopilot() and want in (None, sysid):
                    comps = await self._call("component_ids", system.component_ids)
                    log.info("autopilot_found", system_id=sysid, component_ids=comps)
                    return system
                if sysid not in ignored:
                    ignored.add(sysid)
                    log.info("system_ignored", system_id=sysid, reason="no autopilot or not wanted")
            if time.monotonic() >= deadline:
                raise VehicleTimeout(
                    f"no autopilot on {self._url} within {self._cfg.connect_timeout_s:.1f} s"
                    + (f" (systems seen: {sorted(ignored)})" if ignored else "")
                )
            await asyncio.sleep(0.1)

    def _make_plugins(self, system: System) -> None:
        self._telemetry_plugin = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        self._mission = MissionRawAsync(system)
        self._param = ParamAsync(system)
        self._server_utility = ServerUtilityAsync(system)
        self._mavlink_direct = MavlinkDirectAsync(system)

    async def _wait_first_telemetry(self, deadline: float) -> None:
        """Until the link is up and a HEARTBEAT told the flight mode (PX4 sends it at 1 Hz)."""
        while not self._link_up or self._state.flight_mode == "UNKNOWN":
            if time.monotonic() >= deadline:
                raise VehicleTimeout(f"autopilot found on {self._url} but no telemetry arrived")
            await asyncio.sleep(0.05)

    async def _check_offboard_loss_params(self) -> None:
        """Warn loudly unless PX4 holds on offboard loss (or make it, if so configured)."""
        try:
            loss_t_s = await self._call(
                "get COM_OF_LOSS_T", lambda: self._param.get_param_float("COM_OF_LOSS_T")
            )
            action = await self._call(
                "get COM_OBL_RC_ACT", lambda: self._param.get_param_int("COM_OBL_RC_ACT")
            )
        except (MavsdkError, VehicleError) as exc:
            log.warning("offboard_loss_params_unreadable", error=str(exc))
            return
        name = OFFBOARD_LOSS_ACTIONS.get(action, f"unknown ({action})")
        if action == _LOSS_ACTION_HOLD:
            log.info("offboard_loss_action", action=name, com_of_loss_t_s=loss_t_s)
            return
        if self._cfg.set_loss_action_hold and not self._read_only:
            try:
                await self._call(
                    "set COM_OBL_RC_ACT",
                    lambda: self._param.set_param_int("COM_OBL_RC_ACT", _LOSS_ACTION_HOLD),
                )
            except (MavsdkError, VehicleError) as exc:
                log.warning("offboard_loss_action_not_set", was=name, error=str(exc))
                return
            log.warning("offboard_loss_action_set", was=name, now="Hold", com_of_loss_t_s=loss_t_s)
            return
        log.warning(
            "offboard_loss_action_not_hold",
            action=name,
            com_obl_rc_act=action,
            com_of_loss_t_s=loss_t_s,
            advice="set COM_OBL_RC_ACT=5 (Hold) or vehicle.set_loss_action_hold = true",
        )

    # --- the Vehicle contract -------------------------------------------------------------------

    def telemetry(self) -> Telemetry:
        s = self._state
        if s.t_last_s == -math.inf:
            return no_telemetry()
        return Telemetry(
            t_receive=s.t_last_s,
            valid=self._link_up and s.have_position,
            link_up=self._link_up,
            armed=s.armed,
            in_air=s.in_air,
            flight_mode=s.flight_mode,
            position_ned_m=s.position_ned_m,
            velocity_ned_m_s=s.velocity_ned_m_s,
            attitude_deg=s.attitude_deg,
            altitude_rel_m=s.altitude_rel_m,
            mission_current=s.mission_current,
            mission_total=s.mission_total,
            home_lat_lon_alt=s.home,
            position_lat_lon_alt=s.position,
            health_ok=s.health_ok,
        )

    def link_events(self) -> AsyncIterator[LinkEvent]:
        return self._hub.subscribe()

    @property
    def streaming(self) -> bool:
        return self._streaming

    @property
    def command_log(self) -> Sequence[CommandRecord]:
        return tuple(self._log)

    async def execute(self, cmd: Command) -> CommandResult:
        """Carry out ``cmd``; every outcome is a `CommandResult` (see `base` for the contract)."""
        result = await self._execute(cmd)
        self._log.append(CommandRecord(time.monotonic(), cmd, result))
        return result

    async def _execute(self, cmd: Command) -> CommandResult:
        problem = command_problem(cmd)
        if problem is not None:
            log.error("command_refused", kind=cmd.kind.value, detail=problem)
            return CommandResult(ok=False, detail=problem, sent=False)
        if self._read_only:
            return CommandResult(ok=False, detail="read-only vehicle", sent=False)
        if self._failure is not None or self._mavsdk is None or self._closed:
            return CommandResult(ok=False, detail=self._failure or "not connected", sent=False)
        if cmd.kind in SETPOINT_ARGS:
            return await self._setpoint_command(cmd)
        if cmd.kind is CommandKind.STATUSTEXT:
            return await self._statustext(cmd)
        log.info("command_sent", kind=cmd.kind.value, args=cmd.args, reason=cmd.reason)
        async with self._control:
            match cmd.kind:
                case CommandKind.STOP_SETPOINTS:
                    if self._streaming or await self._stale_offboard():
                        return await self._leave_offboard(reason=cmd.reason or "stop_setpoints")
                    # Not streaming and not in OFFBOARD (e.g. the pilot took over): no mode
                    # change, the pilot wins. MAVSDK ends any re-send at the next HEARTBEAT.
                    return CommandResult(ok=True, detail="no setpoint stream", sent=False)
                case CommandKind.HOLD:
                    if self._streaming or await self._mavsdk_resending():
                        return await self._leave_offboard(reason=cmd.reason or "hold")
                    return await self._change_mode("HOLD", self._action.hold)
                case CommandKind.GOTO:
                    return await self._goto(cmd)
                case CommandKind.RESUME_MISSION:
                    return await self._resume_mission()
                case CommandKind.RETURN_TO_LAUNCH:
                    await self._release_offboard()
                    return await self._change_mode(
                        "RETURN_TO_LAUNCH", self._action.return_to_launch
                    )
                case CommandKind.SET_MODE:
                    return await self._set_mode(str(cmd.args["mode"]))
                case _:
                    return CommandResult(ok=False, detail=f"unsupported {cmd.kind}", sent=False)

    # --- commands -------------------------------------------------------------------------------

    async def _goto(self, cmd: Command) -> CommandResult:
        a = cmd.args
        await self._release_offboard()
        # PX4 flies a reposition (MAV_CMD_DO_REPOSITION) in Hold, so Hold is the mode to see.
        return await self._change_mode(
            "HOLD",
            lambda: self._action.goto_location(
                float(a["lat_deg"]),
                float(a["lon_deg"]),
                float(a["alt_amsl_m"]),
                float(a["yaw_deg"]),
            ),
        )

    async def _resume_mission(self) -> CommandResult:
        await self._release_offboard()
        # start_mission only switches to MISSION (MAV_CMD_DO_SET_MODE); PX4 continues at its
        # current item, which an interruption does not reset. Never set the current item here.
        result = await self._change_mode("MISSION", self._mission.start_mission)
        s = self._state
        log.info(
            "mission_resumed" if result.ok else "mission_resume_failed",
            mission_current=s.mission_current,
            mission_total=s.mission_total,
            detail=result.detail,
        )
        return result

    async def _set_mode(self, requested: str) -> CommandResult:
        mode = canonical_mode(requested)
        if mode == "HOLD":
            if self._streaming or await self._mavsdk_resending():
                return await self._leave_offboard(reason="set_mode HOLD")
            return await self._change_mode("HOLD", self._action.hold)
        if mode == "MISSION":
            return await self._resume_mission()
        if mode == "RETURN_TO_LAUNCH":
            await self._release_offboard()
            return await self._change_mode("RETURN_TO_LAUNCH", self._action.return_to_launch)
        if mode in _PX4_MAIN_MODE:
            await self._release_offboard()
            return await self._change_mode(mode, lambda: self._do_set_mode(_PX4_MAIN_MODE[mode]))
        if mode == "OFFBOARD":
            detail = "OFFBOARD is entered by sending a velocity setpoint, not by set_mode"
        elif mode in ("LAND", "TAKEOFF"):
            detail = f"sidestep never commands {mode}"
        else:
            detail = f"no way to set mode {requested!r}"
        return CommandResult(ok=False, detail=detail, sent=False)

    async def _command_long(self, command: int, *params: float) -> MavlinkMessage:
        """A COMMAND_LONG to the autopilot component for MavlinkDirect (params 1-7, zero-filled)."""
        system = self._system
        sysid = await system.get_system_id() if system is not None else 1
        values = [*params, *[0.0] * (7 - len(params))]
        fields: dict[str, float | int] = {
            "target_system": sysid,
            "target_component": _AUTOPILOT_COMPONENT,
            "command": command,
            "confirmation": 0,
        }
        fields.update({f"param{i + 1}": float(v) for i, v in enumerate(values)})
        return MavlinkMessage(
            message_name="COMMAND_LONG",
            target_system_id=sysid,
            target_component_id=_AUTOPILOT_COMPONENT,
            fields_json=json.dumps(fields),
        )

    async def _do_set_mode(self, main_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE with a PX4 custom main mode; raises VehicleError unless ACCEPTED."""
        message = await self._command_long(
            _MAV_CMD_DO_SET_MODE, _MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main_mode
        )
        ack = await self._mavlink_direct.send_command(message)
        result = json.loads(ack.fields_json or "{}").get("result")
        if result != 0:
            raise VehicleError(f"DO_SET_MODE {main_mode}: MAV_RESULT {result}")

    async def _request_heartbeat(self) -> None:
        """Ask for a HEARTBEAT now (MAV_CMD_REQUEST_MESSAGE) instead of waiting up to 1 s.

        Fire and forget: if the request or its answer is lost, PX4's 1 Hz beat still comes.
        """
        try:
            message = await self._command_long(_MAV_CMD_REQUEST_MESSAGE, _MAVLINK_MSG_HEARTBEAT)
            await self._call(
                "request HEARTBEAT",
                lambda: self._mavlink_direct.send_message(message),
                _HEARTBEAT_REQUEST_TIMEOUT_S,
            )
        except (MavsdkError, VehicleError) as exc:
            log.debug("heartbeat_request_failed", error=str(exc))

    async def _fresh_mode(self, timeout_s: float) -> str | None:
        """The flight mode from a HEARTBEAT requested now, or None if none came in time."""
        reports_before = self._state.mode_reports
        await self._request_heartbeat()
        try:
            async with asyncio.timeout(timeout_s):
                while self._state.mode_reports <= reports_before:
                    await self._mode_event.wait()
        except TimeoutError:
            return None
        return self._state.flight_mode

    async def _statustext(self, cmd: Command) -> CommandResult:
        if not self._cfg.statustext:
            return CommandResult(ok=True, detail="statustext disabled", sent=False)
        severity = StatusTextType[str(cmd.args.get("severity", "info")).upper()]
        text = str(cmd.args["text"])[:_STATUSTEXT_MAX_CHARS]
        log.info("command_sent", kind=cmd.kind.value, args=cmd.args, reason=cmd.reason)
        try:
            await self._call(
                "send_status_text", lambda: self._server_utility.send_status_text(severity, text)
            )
        except (MavsdkError, VehicleError) as exc:
            return CommandResult(ok=False, detail=f"statustext: {exc}", sent=True)
        return CommandResult(ok=True, detail="", sent=True)

    # --- mode changes ---------------------------------------------------------------------------

    async def _change_mode(
        self,
        target: str,
        send: Callable[[], Awaitable[Any]],
        *,
        retry: Callable[[], Awaitable[Any]] | None = None,
        track: set[asyncio.Future[Any]] | None = None,
    ) -> CommandResult:
        """Send, then wait for telemetry to show ``target``; resend until mode_confirm_timeout_s.

        PX4 can ACK a mode change and then not make it (its commander rejects it a few ms
        later, or start_mission right after an upload), and MAVSDK reports success; only the
        HEARTBEAT's mode tells. Only a HEARTBEAT that arrived after the first send confirms: one
        from before could show a mode the pilot has already left. ``retry`` replaces ``send``
        after the first attempt; ``track`` collects the sends (see `_halt_streamer`).
        """
        reports_before = self._state.mode_reports
        t0 = time.monotonic()
        deadline = t0 + self._cfg.mode_confirm_timeout_s
        attempts = 0
        detail = ""
        while True:
            attempts += 1
            attempt = send if attempts == 1 or retry is None else retry
            remaining = deadline - time.monotonic()
            errored = False
            try:
                await self._call(
                    f"mode {target}", attempt, min(self._cfg.command_timeout_s, remaining), track
                )
            except (MavsdkError, VehicleError) as exc:
                detail, errored = str(exc), True
                log.info("mode_request_failed", mode=target, attempt=attempts, error=detail)
            # After an error the mode may still have changed; a short look, then resend.
            wait_s = self._cfg.mode_retry_interval_s * (0.4 if errored else 1.0)
            remaining = deadline - time.monotonic()
            if await self._confirm_mode(target, max(0.0, min(wait_s, remaining)), reports_before):
                latency_s = round(time.monotonic() - t0, 3)
                log.info("mode_confirmed", mode=target, attempts=attempts, latency_s=latency_s)
                return CommandResult(ok=True, detail=f"confirmed after {attempts}", sent=True)
            if time.monotonic() >= deadline:
                seen = self._state.flight_mode
                detail = f"mode {target} not confirmed (telemetry shows {seen}) " + (
                    f"after {attempts} attempt(s)" + (f"; last error: {detail}" if detail else "")
                )
                log.warning("mode_change_failed", mode=target, attempts=attempts, detail=detail)
                return CommandResult(ok=False, detail=detail, sent=True)

    async def _confirm_mode(self, target: str, timeout_s: float, after_reports: int) -> bool:
        """Wait for ``target`` as `_wait_mode`, asking for HEARTBEATs instead of waiting for
        PX4's 1 Hz one: twice, then the regular beat."""
        end = time.monotonic() + timeout_s
        for _ in range(2):
            await self._request_heartbeat()
            step_s = min(_HEARTBEAT_REQUEST_PERIOD_S, end - time.monotonic())
            if await self._wait_mode(target, max(0.0, step_s), after_reports):
                return True
        return await self._wait_mode(target, max(0.0, end - time.monotonic()), after_reports)

    async def _wait_mode(self, target: str, timeout_s: float, after_reports: int) -> bool:
        """Whether a flight-mode report newer than ``after_reports`` shows ``target`` in time."""

        def seen() -> bool:
            s = self._state
            return s.mode_reports > after_reports and s.flight_mode == target

        try:
            async with asyncio.timeout(timeout_s):
                while not seen():
                    await self._mode_event.wait()
        except TimeoutError:
            return seen()
        return True

    # --- setpoints ------------------------------------------------------------------------------

    async def _setpoint_command(self, cmd: Command) -> CommandResult:
        names = SETPOINT_ARGS[cmd.kind]
        values = (
            float(cmd.args[names[0]]),
            float(cmd.args[names[1]]),
            float(cmd.args[names[2]]),
            float(cmd.args[names[3]]),
        )
        self._setpoint = _Setpoint(cmd.kind, values, time.monotonic())
        if self._streaming:
            log.debug("setpoint_refreshed", kind=cmd.kind.value, values=values)
            return CommandResult(ok=True, detail="refreshed", sent=True)
        if not self._link_up:
            return CommandResult(ok=False, detail="link down", sent=False)
        async with self._control:
            if self._streaming:
                return CommandResult(ok=True, detail="refreshed", sent=True)
            log.info("command_sent", kind=cmd.kind.value, args=cmd.args, reason=cmd.reason)
            return await self._enter_offboard()

    async def _enter_offboard(self) -> CommandResult:
        """Setpoint first (else NO_SETPOINT_SET), stream it, then offboard.start() until seen."""
        self._starting_offboard = True
        self._offboard_confirmed = False
        try:
            await self._send_setpoint()
            self._streaming = True
            self._start_streamer()

            async def start() -> None:
                await self._send_setpoint()  # MAVSDK may have dropped it; start() needs one
                await self._offboard.start()

            # Tracked: a start() still running after we gave up must finish before the
            # offboard.stop() in _leave_offboard, or it would switch to OFFBOARD after it.
            result = await self._change_mode("OFFBOARD", start, track=self._offboard_inflight)
        except (MavsdkError, VehicleError) as exc:
            result = CommandResult(ok=False, detail=f"setpoint: {exc}", sent=True)
        finally:
            self._starting_offboard = False
        if result.ok:
            self._offboard_confirmed = True
            if self._setpoint is not None:
                # The caller was blocked in execute() while we waited for OFFBOARD; give it a
                # full timeout from now to send the next setpoint.
                sp = self._setpoint
                self._setpoint = _Setpoint(sp.kind, sp.values, time.monotonic())
            log.info("setpoint_stream_started", rate_hz=self._cfg.setpoint_rate_hz)
            return result
        # Never leave a setpoint that PX4 might still pick up: stop MAVSDK's re-send (Hold).
        held = await self._leave_offboard(reason="offboard not confirmed")
        return CommandResult(
            ok=False, detail=f"{result.detail}; HOLD commanded (ok={held.ok})", sent=True
        )

    async def _send_setpoint(self) -> None:
        sp = self._setpoint
        if sp is None:
            raise VehicleError("no setpoint")
        a, b, c, d = sp.values
        if sp.kind is CommandKind.VELOCITY_BODY:
            body = VelocityBodyYawspeed(forward_m_s=a, right_m_s=b, down_m_s=c, yawspeed_deg_s=d)
            send: Callable[[], Awaitable[Any]] = lambda: self._offboard.set_velocity_body(body)  # noqa: E731
        else:
            ned = VelocityNedYaw(north_m_s=a, east_m_s=b, down_m_s=c, yaw_deg=d)
            send = lambda: self._offboard.set_velocity_ned(ned)  # noqa: E731
        await self._call("set_velocity", send, self._cfg.command_timeout_s, self._offboard_inflight)

    def _start_streamer(self) -> None:
        if self._tg is None:
            raise VehicleError("adapter not running")
        self._stream_task = self._tg.create_task(self._stream(), name="vehicle-setpoints")

    async def _stream(self) -> None:
        """Re-send the setpoint at setpoint_rate_hz while it is fresh; on staleness, HOLD."""
        period_s = 1.0 / self._cfg.setpoint_rate_hz
        next_s = time.monotonic()
        failures = 0
        while self._streaming:
            next_s += period_s
            await asyncio.sleep(max(0.0, next_s - time.monotonic()))
            if not self._streaming:
                return
            sp = self._setpoint
            now = time.monotonic()
            if not self._starting_offboard and (
                sp is None or now - sp.t_fresh_s > self._cfg.setpoint_timeout_s
            ):
                await self._on_stale()
                return
            if self._offboard_confirmed and self._state.flight_mode not in ("OFFBOARD", "UNKNOWN"):
                # The pilot or a failsafe took the vehicle out of OFFBOARD: command nothing.
                # MAVSDK stops its own re-send at the next non-OFFBOARD HEARTBEAT (3 s after
                # start at the earliest).
                self._streaming = False
                log.warning("offboard_left", mode=self._state.flight_mode)
                return
            try:
                await self._send_setpoint()
                failures = 0
            except (MavsdkError, VehicleError) as exc:
                failures += 1
                if failures in (1, 10) or failures % 100 == 0:
                    log.warning("setpoint_send_failed", error=str(exc), failures=failures)
            if time.monotonic() - next_s > period_s:
                next_s = time.monotonic()  # fell behind (busy loop or executor): do not burst

    async def _on_stale(self) -> None:
        async with self._control:
            sp = self._setpoint
            fresh = (
                sp is not None and time.monotonic() - sp.t_fresh_s <= self._cfg.setpoint_timeout_s
            )
            if not self._streaming or fresh:
                if self._streaming and self._tg is not None:
                    self._start_streamer()  # refreshed while we waited for the lock
                return
            age_s = None if sp is None else round(time.monotonic() - sp.t_fresh_s, 3)
            log.warning("setpoint_stale", age_s=age_s, timeout_s=self._cfg.setpoint_timeout_s)
            # HOLD only a vehicle that is still ours: the pilot may have switched modes since
            # the last 1 Hz HEARTBEAT, and the pilot wins. MAVSDK re-sends meanwhile (bounded).
            mode = await self._fresh_mode(_STALE_MODE_CHECK_S)
            if mode is not None and mode != "OFFBOARD":
                self._streaming = False
                log.warning("offboard_left", mode=mode, seen="when the setpoint went stale")
                return
            cmd = Command(CommandKind.HOLD, reason="setpoint stale")
            log.info("command_sent", kind=cmd.kind.value, args={}, reason=cmd.reason)
            result = await self._leave_offboard(reason="setpoint stale")
            self._log.append(CommandRecord(time.monotonic(), cmd, result))

    async def _halt_streamer(self) -> None:
        """Stop our stream; wait out setpoint and start() calls in flight (they would re-arm
        MAVSDK's re-send, or enter OFFBOARD, after the offboard.stop() that follows)."""
        self._streaming = False
        task = self._stream_task
        if task is not None and task is not asyncio.current_task() and not task.done():
            task.cancel()
            await asyncio.wait({task})
        self._stream_task = None
        if self._offboard_inflight:
            # MAVSDK's own command timeout ends these; the bound only guards against a hang.
            await asyncio.wait(
                set(self._offboard_inflight), timeout=self._cfg.command_timeout_s + _DRAIN_MARGIN_S
            )

    async def _leave_offboard(self, *, reason: str) -> CommandResult:
        """End streaming: offboard.stop() stops MAVSDK's re-send and commands Hold; confirm Hold."""
        await self._halt_streamer()
        self._offboard_confirmed = False
        result = await self._change_mode("HOLD", self._offboard.stop, retry=self._action.hold)
        # offboard.stop() drops MAVSDK's re-send before it sends anything, so even when Hold
        # was not confirmed, no setpoint is going out any more.
        log.info("setpoint_stream_stopped", reason=reason, hold_ok=result.ok)
        return result

    async def _release_offboard(self) -> None:
        """Before another mode command: make sure no setpoint is still being re-sent."""
        await self._halt_streamer()
        self._offboard_confirmed = False
        if await self._mavsdk_resending():
            try:
                await self._call("offboard.stop", self._offboard.stop)
            except (MavsdkError, VehicleError) as exc:
                log.info("offboard_stop_failed", error=str(exc))  # the next command decides

    async def _mavsdk_resending(self) -> bool:
        """Whether MAVSDK still re-sends a setpoint (offboard.is_active); True if unsure."""
        try:
            return bool(await self._call("offboard.is_active", self._offboard.is_active))
        except (MavsdkError, VehicleError):
            return True

    async def _stale_offboard(self) -> bool:
        """In OFFBOARD on a setpoint only MAVSDK's re-send keeps alive: a stale setpoint."""
        return self._state.flight_mode == "OFFBOARD" and await self._mavsdk_resending()

    # --- MAVSDK calls ---------------------------------------------------------------------------

    async def _call(
        self,
        what: str,
        make: Callable[[], Awaitable[T]],
        timeout_s: float | None = None,
        track: set[asyncio.Future[Any]] | None = None,
    ) -> T:
        """Await one MAVSDK call under a timeout, keeping it tracked until its thread returns.

        The plugin runs the C call in an executor thread that cancellation cannot stop, so the
        call is shielded and its future kept in ``_inflight``: close() waits for those before
        destroying MAVSDK. Raises VehicleTimeout when the timeout passes first.
        """
        limit_s = self._cfg.command_timeout_s if timeout_s is None else timeout_s
        future: asyncio.Future[T] = asyncio.ensure_future(make())
        for bag in (self._inflight, track):
            if bag is not None:
                bag.add(future)
                future.add_done_callback(bag.discard)
        future.add_done_callback(_consume_result)
        try:
            async with asyncio.timeout(max(limit_s, 0.0)):
                return await asyncio.shield(future)
        except TimeoutError:
            raise VehicleTimeout(f"{what}: no answer within {limit_s:.2f} s") from None

    # --- background -----------------------------------------------------------------------------

    async def _supervise(self, ready: asyncio.Event) -> None:
        t = self._telemetry_plugin
        system = self._system
        if system is None:
            raise VehicleError("no system")  # connect() sets it before starting this task
        async with asyncio.TaskGroup() as tg:
            self._tg = tg
            streams: list[tuple[str, Callable[[], AsyncGenerator[Any]], Callable[[Any], None]]] = [
                ("position_velocity_ned", t.subscribe_position_velocity_ned, self._on_pos_vel),
                ("attitude_euler", t.subscribe_attitude_euler, self._on_attitude),
                ("flight_mode", t.subscribe_flight_mode, self._on_flight_mode),
                ("armed", t.subscribe_armed, self._on_armed),
                ("in_air", t.subscribe_in_air, self._on_in_air),
                ("landed_state", t.subscribe_landed_state, self._on_landed_state),
                ("health", t.subscribe_health, self._on_health),
                ("home", t.subscribe_home, self._on_home),
                ("position", t.subscribe_position, self._on_position),
                ("mission_progress", self._mission.subscribe_mission_progress, self._on_mission),
                ("status_text", t.subscribe_status_text, self._on_status_text),
            ]
            for name, subscribe, apply in streams:
                tg.create_task(self._consume(subscribe, apply), name=f"vehicle-{name}")
            tg.create_task(self._watch_connection(system), name="vehicle-connection")
            tg.create_task(self._watch_mission_changes(), name="vehicle-mission-changed")
            tg.create_task(self._watch_link(), name="vehicle-link")
            ready.set()

    def _on_runner_done(self, task: asyncio.Task[None]) -> None:
        if task.cancelled():
            return
        exc = task.exception()
        if exc is None:
            return
        self._failure = f"vehicle adapter failed: {exc!r}"
        log.error("vehicle_adapter_failed", error=repr(exc))
        self._link_up = False
        self._hub.publish(LinkEvent(LinkState.LOST, time.monotonic(), self._failure))

    async def _consume(
        self, subscribe: Callable[[], AsyncGenerator[Any]], apply: Callable[[Any], None]
    ) -> None:
        stream = subscribe()
        # aclosing: the generator's finally unsubscribes from MAVSDK, before destroy().
        async with contextlib.aclosing(stream):
            async for item in stream:
                self._state.t_last_s = time.monotonic()
                apply(item)

    async def _watch_connection(self, system: System) -> None:
        stream = system.is_connected_state()
        async with contextlib.aclosing(stream):
            async for connected in stream:
                self._mavsdk_connected = bool(connected)
                log.debug("mavsdk_connection_state", connected=self._mavsdk_connected)

    async def _watch_link(self) -> None:
        """Link up = MAVSDK sees the autopilot and telemetry is younger than link_timeout_s."""
        while True:
            age_s = time.monotonic() - self._state.t_last_s
            up = self._mavsdk_connected and age_s <= self._cfg.link_timeout_s
            if up != self._link_up:
                self._link_up = up
                now = time.monotonic()
                if up:
                    log.info("link_up", url=self._url)
                    self._hub.publish(LinkEvent(LinkState.UP, now, self._url))
                    if self._tg is not None:
                        self._tg.create_task(self._on_link_up(), name="vehicle-link-up")
                else:
                    detail = (
                        f"no telemetry for {age_s:.1f} s"
                        if self._mavsdk_connected
                        else "MAVSDK: heartbeats timed out"
                    )
                    log.warning("link_lost", detail=detail)
                    self._hub.publish(LinkEvent(LinkState.LOST, now, detail))
            await asyncio.sleep(_LINK_WATCH_PERIOD_S)

    async def _on_link_up(self) -> None:
        """After (re)connecting: ask for our telemetry rates and learn the mission size.

        An autopilot that rebooted forgot the rates we asked for; a failure is only logged.
        """
        await self._refresh_mission_total()
        if self._read_only:
            return  # a dry run sends nothing, not even SET_MESSAGE_INTERVAL
        rate_hz = self._cfg.telemetry_rate_hz
        t = self._telemetry_plugin
        for name, set_rate in (
            ("position_velocity_ned", t.set_rate_position_velocity_ned),
            ("attitude_euler", t.set_rate_attitude_euler),
            ("position", t.set_rate_position),
        ):
            try:
                await self._call(f"set_rate_{name}", functools.partial(set_rate, rate_hz))
            except (MavsdkError, VehicleError) as exc:
                log.info("telemetry_rate_not_set", stream=name, rate_hz=rate_hz, error=str(exc))

    async def _watch_mission_changes(self) -> None:
        stream = self._mission.subscribe_mission_changed()
        async with contextlib.aclosing(stream):
            async for _changed in stream:
                await self._refresh_mission_total()

    async def _refresh_mission_total(self) -> None:
        """MissionRaw reports a total only for a mission it transferred, so download it."""
        try:
            items: list[RawMissionItem] = await self._call(
                "download_mission", self._mission.download_mission, 2 * self._cfg.command_timeout_s
            )
        except (MavsdkError, VehicleError) as exc:
            log.info("mission_download_failed", error=str(exc))
            return
        self._state.mission_total = len(items)
        log.info("mission_known", total=len(items), current=self._state.mission_current)

    # --- telemetry folding (on the event loop) --------------------------------------------------

    def _on_pos_vel(self, pv: Any) -> None:
        p, v = pv.position, pv.velocity
        self._state.position_ned_m = (p.north_m, p.east_m, p.down_m)
        self._state.velocity_ned_m_s = (v.north_m_s, v.east_m_s, v.down_m_s)
        self._state.have_position = all(math.isfinite(x) for x in self._state.position_ned_m)

    def _on_attitude(self, e: Any) -> None:
        self._state.attitude_deg = (e.roll_deg, e.pitch_deg, e.yaw_deg)

    def _on_flight_mode(self, mode: Any) -> None:
        name = getattr(mode, "name", str(mode))
        if name != self._state.flight_mode:
            log.info("flight_mode", old=self._state.flight_mode, new=name)
            self._state.flight_mode = name
        self._state.mode_reports += 1
        event, self._mode_event = self._mode_event, asyncio.Event()
        event.set()  # wakes every _wait_mode; they re-check and wait on the new event

    def _on_armed(self, armed: Any) -> None:
        if bool(armed) != self._state.armed:
            log.info("armed" if armed else "disarmed")
        self._state.armed = bool(armed)

    def _on_in_air(self, in_air: Any) -> None:
        self._state.in_air = bool(in_air)

    def _on_landed_state(self, state: Any) -> None:
        name = getattr(state, "name", str(state))
        if name != self._state.landed_state:
            log.info("landed_state", old=self._state.landed_state, new=name)
            self._state.landed_state = name
        if name in ("IN_AIR", "TAKING_OFF", "LANDING"):
            self._state.in_air = True
        elif name == "ON_GROUND":
            self._state.in_air = False

    def _on_health(self, h: Any) -> None:
        ok = bool(h.is_local_position_ok and h.is_global_position_ok)
        if ok != self._state.health_ok:
            log.info("health", position_ok=ok, home_ok=bool(h.is_home_position_ok))
        self._state.health_ok = ok

    def _on_home(self, h: Any) -> None:
        home = (h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)
        if all(math.isfinite(x) for x in home):
            self._state.home = home

    def _on_position(self, p: Any) -> None:
        pos = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m)
        if all(math.isfinite(x) for x in pos):
            self._state.position = pos
        self._state.altitude_rel_m = p.relative_altitude_m

    def _on_status_text(self, status: Any) -> None:
        # PX4 explains refusals here ("Mode change to ... rejected"); log on arrival.
        severity = getattr(status.type, "name", str(status.type))
        log.info("autopilot_statustext", severity=severity, text=status.text)

    def _on_mission(self, progress: Any) -> None:
        current, total = int(progress.current), int(progress.total)
        if current != self._state.mission_current:
            log.info("mission_current", current=current, total=total)
        self._state.mission_current = current
        if total >= 0:
            self._state.mission_total = max(self._state.mission_total, total)


# MAVLink constants for the harness's raw mission items.
_MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: Final = 6
_MAV_CMD_NAV_WAYPOINT: Final = 16
_MAV_MISSION_TYPE_MISSION: Final = 0


class HarnessOps:
    """What a test harness does and the service never does: arm, take off, load a mission.

    Built on a connected `MavsdkVehicle` (its link, plugins and mode confirmation); used by
    `service.vehicle.harness` for closed-loop runs. The composition root never constructs it.
    """

    def __init__(self, vehicle: MavsdkVehicle) -> None:
        if vehicle._system is None:
            raise VehicleError("HarnessOps needs a connected MavsdkVehicle")
        self._v = vehicle

    async def set_param_float(self, name: str, value: float) -> None:
        param = self._v._param
        await self._v._call(f"set {name}", lambda: param.set_param_float(name, value))

    async def set_param_int(self, name: str, value: int) -> None:
        param = self._v._param
        await self._v._call(f"set {name}", lambda: param.set_param_int(name, value))

    async def arm(self) -> None:
        await self._v._call("arm", self._v._action.arm)

    async def takeoff(self, alt_m: float) -> CommandResult:
        """Take off to ``alt_m`` above home; ok once telemetry shows TAKEOFF (retried like any
        mode change). A short climb may end in HOLD before a HEARTBEAT shows TAKEOFF, so the
        caller also watches the altitude."""
        action = self._v._action
        await self._v._call("set_takeoff_altitude", lambda: action.set_takeoff_altitude(alt_m))
        return await self._v._change_mode("TAKEOFF", action.takeoff)

    async def upload_mission(
        self, waypoints_lat_lon_alt: Sequence[tuple[float, float, float]]
    ) -> None:
        """Plain NAV_WAYPOINTs, one MAVLink item each, so item k is sequence number k."""
        items = [
            RawMissionItem(
                seq=seq,
                frame=_MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                command=_MAV_CMD_NAV_WAYPOINT,
                current=1 if seq == 0 else 0,
                autocontinue=1,
                param1=0.0,  # hold time, s
                param2=1.0,  # acceptance radius, m
                param3=0.0,
                param4=math.nan,  # yaw: keep PX4's heading logic
                x=round(lat * 1e7),
                y=round(lon * 1e7),
                z=float(rel_alt_m),
                mission_type=_MAV_MISSION_TYPE_MISSION,
            )
            for seq, (lat, lon, rel_alt_m) in enumerate(waypoints_lat_lon_alt)
        ]
        mission = self._v._mission
        await self._v._call(
            "upload_mission",
            lambda: mission.upload_mission(items),
            4 * self._v._cfg.command_timeout_s,
        )

    async def start_mission(self) -> CommandResult:
        """MISSION, confirmed from telemetry and retried (PX4 may drop it right after upload)."""
        return await self._v._change_mode("MISSION", self._v._mission.start_mission)


def _consume_result(future: asyncio.Future[Any]) -> None:
    """Retrieve the outcome of a call nobody awaits any more (it timed out), so asyncio does
    not report it as never retrieved; the timeout was already reported to the caller."""
    if not future.cancelled():
        future.exception()
