"""The decision state machine: a pure ``step(state, inputs, now, cfg) -> (state, commands)``.

    IDLE           disarmed or landed: never command anything
    MONITOR        the mission or the pilot flies; sidestep watches
    AVOID          our sidestep: an offboard body velocity every step (or one reroute GOTO)
    HOLD           hover until the path has been clear for clear_s
    RESUME         hand back (resume the mission, or the mode we took over from) and confirm it
    OPERATOR_HOLD  hover and never resume on our own (retrigger limit, resume not confirmed)
    YIELDED        someone else changed the mode: silent until the operator's intent is clear

Each step observes the inputs, detects events, takes the highest-priority event whose effect the
current state responds to (``_RULES``; the table of effects is ``events.EVENTS``) and applies that
state's rule. Timers live in the state and run on ``now``, so a replay is deterministic. The
decide stage calls ``step`` on every assessment and on a steady tick (so that staleness and timers
fire when no frames arrive), and logs ``state.transition`` when it is not None.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import Any

from service.config import DecisionConfig
from service.decision.events import EDGE_EVENTS, EVENTS, Effect, Event, by_priority
from service.decision.geometry import RIGHT, Vec3, add, body_to_ned, norm, scale, unit
from service.decision.threat import Assessment, ThreatLevel
from service.messages import Command, CommandKind, Telemetry

MISSION = "MISSION"
HOLD_MODE = "HOLD"  # also what PX4 reports while it flies a GOTO (reposition)
OFFBOARD = "OFFBOARD"
RTL_MODE = "RETURN_TO_LAUNCH"
STATUSTEXT_MAX_CHARS = 50  # MAVLink STATUSTEXT
_FLOOR_APPROACH_S = 1.0  # descend towards min_altitude_m no faster than reaching it in this time
_MAX_REMEMBERED_TRACKS = 16  # engagement counts kept per flight
_EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial; flat-earth offsets of tens of metres
_LEVEL_EPS = 1e-6
_VERTICAL_ESCAPE = 0.38  # an escape this far (about 22 deg) up or down is vertical already
_MAX_VERTICAL_SHARE = 0.6  # of the sidestep's speed, the vertical part's at most (37 deg)
# The away direction this far down (10 deg: an object clearly above the path) makes the
# sidestep's vertical part downward; about level, it climbs (faster than a multicopter sinks).
_DOWN_FROM_ABOVE = math.sin(math.radians(10.0))


class State(enum.StrEnum):
    IDLE = "idle"
    MONITOR = "monitor"
    AVOID = "avoid"
    HOLD = "hold"
    RESUME = "resume"
    OPERATOR_HOLD = "operator_hold"
    YIELDED = "yielded"


IN_CONTROL = frozenset({State.AVOID, State.HOLD, State.RESUME, State.OPERATOR_HOLD})
_THREAT_EVENTS = frozenset(
    {Event.THREAT_STOP, Event.THREAT_AVOID, Event.THREAT_CAUTION, Event.PATH_BLOCKED}
)
_LEVEL_EVENTS: Mapping[ThreatLevel, Event] = MappingProxyType(
    {
        ThreatLevel.STOP: Event.THREAT_STOP,
        ThreatLevel.AVOID: Event.THREAT_AVOID,
        ThreatLevel.CAUTION: Event.THREAT_CAUTION,
        ThreatLevel.NONE: Event.PATH_CLEAR,
    }
)


@dataclass(frozen=True, slots=True)
class Inputs:
    """What the decide stage hands to a step: the newest of each input, repeated between frames."""

    assessment: Assessment | None = None  # threat.assess of the newest Tracks
    telemetry: Telemetry | None = None  # the newest telemetry
    camera_ok: bool = True  # a frame arrived within camera.frame_timeout_s
    events: frozenset[Event] = frozenset()  # raised by detectors outside the machine


@dataclass(frozen=True, slots=True)
class Transition:
    """A change of state, for the shell's ``state_transition old new cause`` log line."""

    old: State
    new: State
    cause: str  # the deciding event's value, "none" without one
    detail: str
    t_s: float


@dataclass(frozen=True, slots=True)
class MachineState:
    """Everything the machine remembers; immutable, every timer in monotonic seconds."""

    state: State = State.IDLE
    since_s: float | None = (
        None  # entered the current state (AVOID: avoid start; HOLDs: hold start)
    )
    # The control episode: set when sidestep takes the vehicle, cleared when it hands it back.
    took_from_mode: str | None = None
    mission_interrupted: bool = False
    path_ned: Vec3 | None = None  # the potential path at takeover: pass to threat.assess
    threat_track_id: int | None = None
    escape_body: Vec3 | None = None  # latched when entering AVOID, so the sidestep never flips
    clear_since_s: float | None = None
    # When the latest AVOID/STOP-level threat is predicted to reach us (capture + time to
    # contact): a sidestep runs and a hold stays at least until then, seen or not (a close
    # object leaves the view before it has passed).
    pass_by_s: float | None = None
    resume_requested_s: float | None = None
    resume_attempts: int = 0
    # A sidestep failed in this episode (the adapter gave up on it): hold, never try again.
    avoid_failed: bool = False
    # The highest a sidestep climbs in this episode (altitude above home, m): set on takeover.
    climb_ceiling_m: float | None = None
    # Mode requests and the telemetry lag.
    requested_mode: str | None = None
    pending_modes: frozenset[str] = frozenset()  # telemetry may still show these until ...
    mode_expected_by_s: float | None = None  # ... this deadline (last request + mode_change_lag_s)
    # Per flight (reset on landing): entries into control / AVOID per track id.
    engagements: tuple[tuple[int, int], ...] = ()
    # Observation.
    perception_t_s: float | None = None  # capture time of the newest valid assessment
    ego_invalid_since_s: float | None = None
    active: frozenset[Event] = frozenset()  # the events of the last step
    transition: Transition | None = None  # made by the last step; None when it stayed

    @property
    def in_control(self) -> bool:
        return self.state in IN_CONTROL

    def engagements_of(self, track_id: int | None) -> int:
        return next((n for tid, n in self.engagements if tid == track_id), 0)


Commands = tuple[Command, ...]


@dataclass(frozen=True, slots=True)
class _Ctx:
    s: MachineState  # after observation
    inputs: Inputs
    now: float
    cfg: DecisionConfig
    event: Event | None  # the deciding event
    events: frozenset[Event]

    @property
    def assessment(self) -> Assessment | None:
        return self.inputs.assessment

    @property
    def telemetry(self) -> Telemetry | None:
        return self.inputs.telemetry

    @property
    def why(self) -> str:
        """The deciding event in a few words."""
        return EVENTS[self.event].text if self.event is not None else "no event"

    @property
    def reason(self) -> str:
        if self.event is None:
            return "none"
        a = self.assessment
        if self.event in _THREAT_EVENTS and a is not None and a.reasons:
            return f"{self.event.value}: {'; '.join(a.reasons)}"
        return f"{self.event.value}: {self.why}"

    def command(self, kind: CommandKind, **args: Any) -> Command:
        frame_id = self.assessment.frame_id if self.assessment is not None else -1
        return Command(kind, dict(args), self.reason, frame_id, self.now)

    def status(self, text: str, severity: str = "warning") -> Command:
        return self.command(
            CommandKind.STATUSTEXT, text=text[:STATUSTEXT_MAX_CHARS], severity=severity
        )


Rule = Callable[[_Ctx], tuple[MachineState, Commands]]


def step(
    state: MachineState, inputs: Inputs, now: float, cfg: DecisionConfig
) -> tuple[MachineState, Commands]:
    """One decision: the next state and the commands to send now (possibly none)."""
    observed = _observe(state, inputs)
    events = detect(observed, inputs, now, cfg)
    event = deciding_event(observed.state, events)
    ctx = _Ctx(observed, inputs, now, cfg, event, events)
    rule = _RULES[observed.state][EVENTS[event].effect if event is not None else Effect.NONE]
    new, commands = rule(ctx)
    if _is_engagement(event, observed.state, new.state):
        new = replace(new, engagements=_counted(new, ctx))
    transition = None
    if new.state is not observed.state:
        cause = event.value if event is not None else "none"
        transition = Transition(observed.state, new.state, cause, ctx.reason, now)
    return replace(new, active=events, transition=transition), commands


def deciding_event(state: State, events: frozenset[Event]) -> Event | None:
    """The highest-priority event whose effect ``state`` responds to (None: none does)."""
    rules = _RULES[state]
    return next((e for e in by_priority(events) if EVENTS[e].effect in rules), None)


_FAILURE_EVENTS: Mapping[CommandKind, Event] = MappingProxyType(
    {
        CommandKind.VELOCITY_BODY: Event.AVOID_FAILED,
        CommandKind.VELOCITY_NED: Event.AVOID_FAILED,
        CommandKind.GOTO: Event.AVOID_FAILED,
        CommandKind.HOLD: Event.HOLD_FAILED,
    }
)


_FAILURES = frozenset(_FAILURE_EVENTS.values())


def failure_event(kind: CommandKind) -> Event | None:
    """The event a failed command of ``kind`` raises (the adapter gave up on it): a sidestep
    that did not happen falls back to a hold, a hold that did not happen to the operator. A
    failed resume is RESUME_FAILED's (confirmed from telemetry, retried); the rest raise none."""
    return _FAILURE_EVENTS.get(kind)


def detect(
    state: MachineState, inputs: Inputs, now: float, cfg: DecisionConfig
) -> frozenset[Event]:
    """Every event active in this step, those raised through ``inputs.events`` included.

    A command failure counts only while sidestep holds control: a late report of one, after
    the vehicle was handed back, must not take it again."""
    found = set(inputs.events)
    if not state.in_control:
        found -= _FAILURES
    telemetry = inputs.telemetry
    fresh = _fresh(telemetry, now, cfg)
    if telemetry is not None and not (telemetry.armed and telemetry.in_air):
        found.add(Event.NOT_FLYING)  # even from stale telemetry: never command a landed vehicle
    if fresh is None:
        found.add(Event.LINK_LOST)
    if not inputs.camera_ok:
        found.add(Event.CAMERA_LOST)
    if _perception_stale(state, now, cfg):
        found.add(Event.PERCEPTION_LOST)
    since = state.ego_invalid_since_s
    if since is not None and now - since > cfg.ego_invalid_timeout_s:
        found.add(Event.EGO_MOTION_LOST)
    threat = _threat_event(inputs, now, cfg)
    if threat is not None:
        found.add(threat)
    if fresh is not None:
        mode = fresh.flight_mode
        if not state.in_control and mode not in cfg.allowed_modes:
            found.add(Event.MODE_NOT_ALLOWED)
        if _overridden(state, mode, now):
            found.add(Event.PILOT_OVERRIDE)
        if state.state is State.RESUME and mode == state.requested_mode:
            found.add(Event.RESUME_CONFIRMED)
    if state.state is State.AVOID and _elapsed(state.since_s, now) >= cfg.max_avoid_s:
        found.add(Event.AVOID_TIMEOUT)
    if (
        state.state is State.HOLD
        and threat is Event.PATH_CLEAR
        and _elapsed(state.clear_since_s, now) >= cfg.clear_s
        and _passed(state, now)
    ):
        found.add(Event.CLEAR_CONFIRMED)
    if (
        state.state is State.RESUME
        and state.resume_attempts > cfg.resume_retries
        and _elapsed(state.resume_requested_s, now) >= cfg.resume_confirm_s
    ):
        found.add(Event.RESUME_FAILED)
    if (
        state.state is State.HOLD
        and threat is Event.THREAT_CAUTION
        and state.clear_since_s is None
        and _elapsed(state.since_s, now) >= cfg.blocked_s
        and cfg.action != "hold"
    ):
        found.add(Event.PATH_BLOCKED)
    if (
        (_would_engage(threat, state.state, cfg) or Event.PATH_BLOCKED in found)
        and inputs.assessment is not None
        and state.engagements_of(inputs.assessment.track_id) > cfg.max_retriggers
    ):
        found.add(Event.RETRIGGER_LIMIT)
    rtl_s = cfg.rtl_on_operator_hold_s
    if (
        state.state is State.OPERATOR_HOLD
        and rtl_s is not None
        and _elapsed(state.since_s, now) >= rtl_s
    ):
        found.add(Event.OPERATOR_TIMEOUT)
    for edge in EDGE_EVENTS:
        lost = EVENTS[edge].edge_of
        if lost in state.active and lost not in found:
            found.add(edge)
    return frozenset(found)


# --- observation and detectors ------------------------------------------------------------------


def _observe(state: MachineState, inputs: Inputs) -> MachineState:
    a = inputs.assessment
    if a is None or not a.valid:
        return state
    t_s = a.t_capture if state.perception_t_s is None else max(state.perception_t_s, a.t_capture)
    since = state.ego_invalid_since_s
    ego_since = None if a.ego_valid else (a.t_capture if since is None else since)
    pass_by = state.pass_by_s
    if a.level >= ThreatLevel.AVOID and a.time_to_contact_s is not None:
        contact = a.t_capture + a.time_to_contact_s
        pass_by = contact if pass_by is None else max(pass_by, contact)
    return replace(state, perception_t_s=t_s, ego_invalid_since_s=ego_since, pass_by_s=pass_by)


def _passed(state: MachineState, now: float) -> bool:
    """The latest confirmed threat's predicted time of contact is behind us (or there is none)."""
    return state.pass_by_s is None or now >= state.pass_by_s


def _fresh(telemetry: Telemetry | None, now: float, cfg: DecisionConfig) -> Telemetry | None:
    if telemetry is None or not (telemetry.valid and telemetry.link_up):
        return None
    return telemetry if now - telemetry.t_receive <= cfg.telemetry_timeout_s else None


def _perception_stale(state: MachineState, now: float, cfg: DecisionConfig) -> bool:
    t_s = state.perception_t_s
    return t_s is None or now - t_s > cfg.perception_timeout_s


def _threat_event(inputs: Inputs, now: float, cfg: DecisionConfig) -> Event | None:
    a = inputs.assessment
    if a is None or not a.valid or now - a.t_capture > cfg.perception_timeout_s:
        return None
    return _LEVEL_EVENTS[a.level]


def _overridden(state: MachineState, mode: str, now: float) -> bool:
    """A mode that is not ours while we hold control: what we asked for, or, within the lag (and
    while a resume is being confirmed), what telemetry may still show from before the request."""
    if not state.in_control or state.requested_mode is None:
        return False
    lagging = state.state is State.RESUME or _lagging(state, now)
    return mode != state.requested_mode and not (lagging and mode in state.pending_modes)


def _lagging(state: MachineState, now: float) -> bool:
    """Whether telemetry may still show a mode from before our last request."""
    return now < (state.mode_expected_by_s or -math.inf)


def _would_engage(threat: Event | None, state: State, cfg: DecisionConfig) -> bool:
    """Whether this threat would make sidestep take the vehicle or enter AVOID again."""
    if state in (State.IDLE, State.MONITOR):
        return threat in (Event.THREAT_AVOID, Event.THREAT_STOP)
    if state not in (State.HOLD, State.RESUME) or cfg.action == "hold":
        return False
    # An imminent threat re-engages only the sidestep; a reroute holds for it (`_engage_avoid`).
    return threat is Event.THREAT_AVOID or (threat is Event.THREAT_STOP and cfg.action == "avoid")


def _is_engagement(event: Event | None, old: State, new: State) -> bool:
    if event not in (Event.THREAT_AVOID, Event.THREAT_STOP, Event.PATH_BLOCKED):
        return False
    return (new is State.AVOID and old is not State.AVOID) or (
        old not in IN_CONTROL and new in IN_CONTROL
    )


def _counted(s: MachineState, ctx: _Ctx) -> tuple[tuple[int, int], ...]:
    """The engagement counts with one more for the threatening track (newest last, bounded)."""
    a = ctx.assessment
    if a is None or a.track_id is None:
        return s.engagements
    tid = a.track_id
    rest = tuple((t, n) for t, n in s.engagements if t != tid)
    return (*rest, (tid, s.engagements_of(tid) + 1))[-_MAX_REMEMBERED_TRACKS:]


def _elapsed(since_s: float | None, now: float) -> float:
    return -math.inf if since_s is None else now - since_s


# --- building blocks of the rules ---------------------------------------------------------------


def _streaming(state: MachineState, cfg: DecisionConfig) -> bool:
    return state.state is State.AVOID and cfg.action == "avoid"


def _fresh_episode(state: MachineState, new: State, now: float) -> MachineState:
    """``new`` with no control episode; engagement counts and observation carry over."""
    return MachineState(
        state=new,
        since_s=now,
        engagements=state.engagements,
        perception_t_s=state.perception_t_s,
        ego_invalid_since_s=state.ego_invalid_since_s,
    )


def _take_control(ctx: _Ctx) -> MachineState:
    """The episode fields, set when sidestep takes the vehicle (unchanged if it holds it)."""
    s = ctx.s
    if s.in_control:
        return s
    tel = ctx.telemetry
    mode = tel.flight_mode if tel is not None else None
    a = ctx.assessment
    return replace(
        s,
        took_from_mode=mode,
        mission_interrupted=mode == MISSION,
        path_ned=a.path_ned if a is not None else None,
        climb_ceiling_m=tel.altitude_rel_m + ctx.cfg.max_climb_m if tel is not None else None,
    )


def _request_mode(s: MachineState, mode: str, ctx: _Ctx) -> MachineState:
    pending = set(s.pending_modes) if _lagging(s, ctx.now) else set()
    if s.requested_mode is not None:
        pending.add(s.requested_mode)
    if ctx.telemetry is not None:
        pending.add(ctx.telemetry.flight_mode)
    pending.discard(mode)
    return replace(
        s,
        requested_mode=mode,
        pending_modes=frozenset(pending),
        mode_expected_by_s=ctx.now + ctx.cfg.mode_change_lag_s,
    )


def _threat_detail(ctx: _Ctx) -> str:
    a = ctx.assessment
    if ctx.event not in _THREAT_EVENTS or a is None or a.track_id is None:
        return ctx.why
    ttc = a.time_to_contact_s
    return f"trk {a.track_id} ttc {ttc:.1f}s" if ttc is not None else f"trk {a.track_id}"


def _direction_words(v: Vec3) -> str:
    words = []
    if abs(v[1]) >= _VERTICAL_ESCAPE:  # about 22 degrees
        words.append("right" if v[1] > 0 else "left")
    if abs(v[2]) >= _VERTICAL_ESCAPE:
        words.append("down" if v[2] > 0 else "up")
    return "+".join(words) if words else ("back" if v[0] < 0 else "ahead")


def sidestep_direction(away: Vec3, cfg: DecisionConfig) -> Vec3:
    """The velocity sidestep's direction: across the path away from the object, with a vertical
    part of ``cfg.vertical_m_s`` (at most _MAX_VERTICAL_SHARE of max_speed_m_s) down when the
    object is clearly above the path (``away`` points 10 deg or more down), else up. An object
    straight above or below is passed to the right.

    PX4 (and the simulated vehicle) limit horizontal and vertical acceleration apart, and
    vertical speed much lower than horizontal: a sidestep that brakes the forward speed spends
    the horizontal budget on braking, while the vertical part gets its own, and a pure climb or
    descent is slow. Against a head-on object first rated 16 m off, the sidestep across at 4
    m/s and up at 3 passes it at 4.95 m, a level one at 5 m/s at 3.72 m; against one coming
    down at us, across and down passes at 6.0 m where straight down passes at 2.4
    (``tools.escape_model``, the simulated vehicle's kinematics)."""
    level = (away[0], away[1], 0.0)
    across = unit(level) if norm(level) > _LEVEL_EPS else RIGHT
    vertical = min(cfg.vertical_m_s, _MAX_VERTICAL_SHARE * cfg.max_speed_m_s)
    if vertical <= 0.0:
        return across
    speed_across = math.sqrt(max(cfg.max_speed_m_s**2 - vertical**2, 0.0))
    down = vertical if away[2] >= _DOWN_FROM_ABOVE else -vertical
    return unit(add(scale(across, speed_across), (0.0, 0.0, down)))


def _escape_within_floor(escape: Vec3, ctx: _Ctx) -> Vec3:
    """The escape, without its downward part when the sidestep could take us below the floor."""
    if escape[2] <= 0.0:
        return escape
    cfg, tel = ctx.cfg, ctx.telemetry
    room_m = tel.altitude_rel_m - cfg.min_altitude_m if tel is not None else -math.inf
    if room_m >= escape[2] * cfg.max_speed_m_s * cfg.max_avoid_s:
        return escape
    level = (escape[0], escape[1], 0.0)
    return unit(level) if norm(level) > _LEVEL_EPS else RIGHT


def _velocity(ctx: _Ctx, escape: Vec3, state: MachineState | None = None) -> Command:
    """The sidestep setpoint: at most max_speed_m_s, never descending below min_altitude_m nor
    climbing above the episode's ceiling (max_climb_m over where sidestep took control), of
    ``state`` (default: the step's state before it)."""
    forward, right, down = scale(escape, ctx.cfg.max_speed_m_s)
    tel = ctx.telemetry
    if down > 0.0:
        room_m = tel.altitude_rel_m - ctx.cfg.min_altitude_m if tel is not None else 0.0
        down = min(down, max(0.0, room_m) / _FLOOR_APPROACH_S)
    elif down < 0.0:
        room_m = _climb_room_m(ctx, state or ctx.s)
        down = -min(-down, max(0.0, room_m) / _FLOOR_APPROACH_S)
    across = math.hypot(forward, right)
    if across > _LEVEL_EPS:  # what the vertical part gave up goes across (within the bound)
        k = math.sqrt(max(ctx.cfg.max_speed_m_s**2 - down**2, 0.0)) / across
        forward, right = forward * k, right * k
    return ctx.command(
        CommandKind.VELOCITY_BODY,
        forward_m_s=forward,
        right_m_s=right,
        down_m_s=down,
        yawspeed_deg_s=0.0,
    )


def _climb_room_m(ctx: _Ctx, state: MachineState) -> float:
    """How far the vehicle may still climb in this episode (0 without telemetry or ceiling)."""
    tel, ceiling = ctx.telemetry, state.climb_ceiling_m
    return ceiling - tel.altitude_rel_m if tel is not None and ceiling is not None else 0.0


def _reroute(ctx: _Ctx, escape: Vec3, state: MachineState) -> Command | None:
    """GOTO the point reroute_offset_m along the escape, within the floor and the episode's
    climb ceiling; None without a global position."""
    tel = ctx.telemetry
    if tel is None or tel.position_lat_lon_alt is None:
        return None
    north, east, down = scale(body_to_ned(escape, tel.attitude_deg), ctx.cfg.reroute_offset_m)
    if down > 0.0:
        down = min(down, max(0.0, tel.altitude_rel_m - ctx.cfg.min_altitude_m))
    elif down < 0.0:
        down = -min(-down, max(0.0, _climb_room_m(ctx, state)))
    lat_deg, lon_deg, alt_amsl_m = tel.position_lat_lon_alt
    return ctx.command(
        CommandKind.GOTO,
        lat_deg=lat_deg + math.degrees(north / _EARTH_RADIUS_M),
        lon_deg=lon_deg + math.degrees(east / (_EARTH_RADIUS_M * math.cos(math.radians(lat_deg)))),
        alt_amsl_m=alt_amsl_m - down,
        yaw_deg=tel.attitude_deg[2],
    )


def _hover(ctx: _Ctx) -> Commands:
    """HOLD, then (if our setpoints run) stop them: the vehicle never sits in offboard unfed."""
    hold = ctx.command(CommandKind.HOLD)
    if _streaming(ctx.s, ctx.cfg):
        return (hold, ctx.command(CommandKind.STOP_SETPOINTS))
    return (hold,)


def _resume_command(ctx: _Ctx, s: MachineState) -> Command:
    if s.mission_interrupted:
        return ctx.command(CommandKind.RESUME_MISSION)
    return ctx.command(CommandKind.SET_MODE, mode=s.requested_mode)


# --- the rules ----------------------------------------------------------------------------------


def _stay(ctx: _Ctx) -> tuple[MachineState, Commands]:
    return ctx.s, ()


def _to_idle(ctx: _Ctx) -> tuple[MachineState, Commands]:
    return replace(_fresh_episode(ctx.s, State.IDLE, ctx.now), engagements=()), ()


def _to_monitor(ctx: _Ctx) -> tuple[MachineState, Commands]:
    return _fresh_episode(ctx.s, State.MONITOR, ctx.now), ()


def _intent_clear(ctx: _Ctx) -> tuple[MachineState, Commands]:
    """YIELDED -> MONITOR once the mode is allowed and not merely one of ours, lagging."""
    s, tel = ctx.s, ctx.telemetry
    if tel is None or tel.flight_mode not in ctx.cfg.allowed_modes:
        return _stay(ctx)
    mode = tel.flight_mode
    ours = _lagging(s, ctx.now) and (mode == s.requested_mode or mode in s.pending_modes)
    return _stay(ctx) if ours else _to_monitor(ctx)


def _yielded(s: MachineState, now: float) -> MachineState:
    """YIELDED, remembering our last request so that its lagging echo is not taken for intent."""
    return replace(
        _fresh_episode(s, State.YIELDED, now),
        requested_mode=s.requested_mode,
        pending_modes=s.pending_modes,
        mode_expected_by_s=s.mode_expected_by_s,
    )


def _yield(ctx: _Ctx) -> tuple[MachineState, Commands]:
    mode = ctx.telemetry.flight_mode if ctx.telemetry is not None else "?"
    stop = ctx.command(CommandKind.STOP_SETPOINTS)
    return _yielded(ctx.s, ctx.now), (stop, ctx.status(f"sidestep: yielded to {mode}"))


def _return_to_launch(ctx: _Ctx) -> tuple[MachineState, Commands]:
    rtl = ctx.command(CommandKind.RETURN_TO_LAUNCH)
    stop = (ctx.command(CommandKind.STOP_SETPOINTS),) if _streaming(ctx.s, ctx.cfg) else ()
    text = ctx.status(f"sidestep: {ctx.why}, RTL", "critical")
    s = _request_mode(ctx.s, RTL_MODE, ctx)
    return _yielded(s, ctx.now), (rtl, *stop, text)


def _engage_avoid(ctx: _Ctx) -> tuple[MachineState, Commands]:
    """Take a trajectory away from the threat: velocity sidestep, reroute, or stop (config)."""
    cfg = ctx.cfg
    if cfg.action == "hold":
        return _enter_hold(ctx)
    if ctx.s.avoid_failed:
        return _enter_hold(ctx, "sidestep failed, holding")
    if ctx.event is Event.THREAT_STOP and cfg.action == "reroute":
        return _enter_hold(ctx)  # a GOTO is too slow for a contact this close
    a = ctx.assessment
    given = a.escape_body if a is not None and a.escape_body is not None else RIGHT
    away = unit(given) if norm(given) > _LEVEL_EPS else RIGHT
    shaped = sidestep_direction(away, cfg) if cfg.action == "avoid" else away  # GOTO: as is
    escape = _escape_within_floor(shaped, ctx)
    detail = f"{_threat_detail(ctx)}, go {_direction_words(escape)}"
    if cfg.action == "reroute":
        taken = _take_control(ctx)
        goto = _reroute(ctx, escape, taken)
        if goto is None:
            return _enter_hold(ctx, "no position to reroute")
        s = _request_mode(taken, HOLD_MODE, ctx)
        first = goto
        text = f"sidestep reroute: {detail}"
    else:
        s = _request_mode(_take_control(ctx), OFFBOARD, ctx)
        first = _velocity(ctx, escape, s)
        text = f"sidestep avoid: {detail}"
    s = replace(
        s,
        state=State.AVOID,
        since_s=ctx.now,
        escape_body=escape,
        threat_track_id=a.track_id if a is not None else None,
        clear_since_s=None,
        resume_requested_s=None,
        resume_attempts=0,
    )
    return s, (first, ctx.status(text))


def _avoid_continue(ctx: _Ctx) -> tuple[MachineState, Commands]:
    if not _streaming(ctx.s, ctx.cfg):
        return _stay(ctx)  # a reroute GOTO runs by itself
    return ctx.s, (_velocity(ctx, ctx.s.escape_body or RIGHT),)


def _avoid_clear(ctx: _Ctx) -> tuple[MachineState, Commands]:
    """Path clear: stop the sidestep, hover out clear_s; no verdict (invalid frame): carry on."""
    if Event.PATH_CLEAR not in ctx.events:
        return _avoid_continue(ctx)
    if _elapsed(ctx.s.since_s, ctx.now) < ctx.cfg.min_avoid_s or not _passed(ctx.s, ctx.now):
        # A sidestep must gain distance before it may end: right after it starts, a "clear"
        # path is usually the track lost as the view swings, and until the threat's predicted
        # contact time it may be out of view beside us, not gone.
        return _avoid_continue(ctx)
    return _enter_hold(ctx, f"path clear, wait {ctx.cfg.clear_s:.0f}s")


def _enter_hold(ctx: _Ctx, why: str | None = None) -> tuple[MachineState, Commands]:
    if ctx.s.state is State.HOLD:
        return _hold_wait(ctx)
    s = _request_mode(_take_control(ctx), HOLD_MODE, ctx)
    a = ctx.assessment
    s = replace(
        s,
        state=State.HOLD,
        since_s=ctx.now,
        escape_body=None,
        threat_track_id=a.track_id if ctx.event in _THREAT_EVENTS and a else s.threat_track_id,
        clear_since_s=None,
        resume_requested_s=None,
        resume_attempts=0,
        avoid_failed=s.avoid_failed or ctx.event is Event.AVOID_FAILED,
    )
    verb = "stop" if ctx.event in (Event.THREAT_STOP, Event.THREAT_AVOID) else "hold"
    return s, (*_hover(ctx), ctx.status(f"sidestep {verb}: {why or _threat_detail(ctx)}"))


def _hold_wait(ctx: _Ctx) -> tuple[MachineState, Commands]:
    """Hover; the clear timer runs only while this step positively saw a clear path."""
    effect = EVENTS[ctx.event].effect if ctx.event is not None else Effect.NONE
    clear = Event.PATH_CLEAR in ctx.events and effect is Effect.NONE
    since = ctx.s.clear_since_s
    return replace(
        ctx.s, clear_since_s=(ctx.now if since is None else since) if clear else None
    ), ()


def _enter_operator_hold(ctx: _Ctx) -> tuple[MachineState, Commands]:
    s = _request_mode(_take_control(ctx), HOLD_MODE, ctx)
    s = replace(
        s,
        state=State.OPERATOR_HOLD,
        since_s=ctx.now,
        escape_body=None,
        clear_since_s=None,
        resume_requested_s=None,
        resume_attempts=0,
    )
    return s, (*_hover(ctx), ctx.status(f"sidestep: {ctx.why}, hold for operator", "critical"))


def _start_resume(ctx: _Ctx) -> tuple[MachineState, Commands]:
    s = ctx.s
    goal = MISSION if s.mission_interrupted else (s.took_from_mode or HOLD_MODE)
    s = replace(
        _request_mode(s, goal, ctx),
        state=State.RESUME,
        since_s=ctx.now,
        clear_since_s=None,
        resume_requested_s=ctx.now,
        resume_attempts=1,
    )
    text = ctx.status(f"sidestep: path clear, resuming {goal}", "info")
    return s, (_resume_command(ctx, s), text)


def _resume_wait(ctx: _Ctx) -> tuple[MachineState, Commands]:
    """Wait for telemetry to confirm; re-send after resume_confirm_s, only with the path clear."""
    s, cfg = ctx.s, ctx.cfg
    due = _elapsed(s.resume_requested_s, ctx.now) >= cfg.resume_confirm_s
    if not due or s.resume_attempts > cfg.resume_retries or Event.PATH_CLEAR not in ctx.events:
        return _stay(ctx)
    goal = s.requested_mode or HOLD_MODE
    s = replace(
        _request_mode(s, goal, ctx),
        resume_requested_s=ctx.now,
        resume_attempts=s.resume_attempts + 1,
    )
    text = ctx.status(f"sidestep: resume retry {s.resume_attempts - 1}, {goal}", "info")
    return s, (_resume_command(ctx, s), text)


_TO_SAFETY: Mapping[Effect, Rule] = {
    Effect.IDLE: _to_idle,
    Effect.YIELD: _yield,
    Effect.RETURN: _return_to_launch,
}

# State x effect -> rule. An effect a state does not list is ignored there: the next event down
# decides. Effect.NONE is listed everywhere and also applies when no event is active.
_RULES: Mapping[State, Mapping[Effect, Rule]] = MappingProxyType(
    {
        State.IDLE: {
            Effect.IDLE: _stay,
            Effect.BLIND: _stay,  # blind or unreachable: nothing to watch yet
            Effect.BLOCK_ACT: _to_monitor,
            Effect.HOLD_FOR_OPERATOR: _enter_operator_hold,
            Effect.HOLD: _enter_hold,
            Effect.AVOID: _engage_avoid,
            Effect.NONE: _to_monitor,
        },
        State.MONITOR: {
            Effect.IDLE: _to_idle,
            Effect.BLIND: _stay,  # cannot see: never start acting
            Effect.BLOCK_ACT: _stay,
            Effect.HOLD_FOR_OPERATOR: _enter_operator_hold,
            Effect.HOLD: _enter_hold,
            Effect.AVOID: _engage_avoid,
            Effect.NONE: _stay,
        },
        State.AVOID: {
            **_TO_SAFETY,
            Effect.BLIND: _enter_hold,
            Effect.HOLD_FOR_OPERATOR: _enter_operator_hold,
            Effect.HOLD: _enter_hold,
            Effect.AVOID: _avoid_continue,
            Effect.BLOCK_RESUME: _avoid_continue,
            Effect.NONE: _avoid_clear,
        },
        State.HOLD: {
            **_TO_SAFETY,
            Effect.BLIND: _hold_wait,
            Effect.HOLD_FOR_OPERATOR: _enter_operator_hold,
            Effect.HOLD: _hold_wait,
            Effect.AVOID: _engage_avoid,
            Effect.BLOCK_RESUME: _hold_wait,
            Effect.RESUME: _start_resume,
            Effect.NONE: _hold_wait,
        },
        State.RESUME: {
            **_TO_SAFETY,
            Effect.BLIND: _enter_hold,
            Effect.HOLD_FOR_OPERATOR: _enter_operator_hold,
            Effect.HOLD: _enter_hold,
            Effect.AVOID: _engage_avoid,
            Effect.BLOCK_RESUME: _enter_hold,  # never resume while something is near the path
            Effect.RELEASED: _to_monitor,
            Effect.NONE: _resume_wait,
        },
        State.OPERATOR_HOLD: {
            **_TO_SAFETY,
            Effect.NONE: _stay,
        },
        State.YIELDED: {
            Effect.IDLE: _to_idle,
            Effect.BLIND: _stay,
            Effect.BLOCK_ACT: _stay,
            Effect.HOLD_FOR_OPERATOR: _stay,
            Effect.HOLD: _stay,
            Effect.AVOID: _stay,  # a threat: the operator's intent is not clear yet
            Effect.NONE: _intent_clear,
        },
    }
)
