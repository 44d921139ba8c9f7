"""The decision state machine: the full state x effect table, the rules, and safety properties."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.config import CameraConfig, DecisionConfig, ThreatConfig
from service.decision.events import EVENTS, Effect, Event
from service.decision.geometry import CameraModel, Vec3, norm
from service.decision.machine import (
    IN_CONTROL,
    STATUSTEXT_MAX_CHARS,
    Inputs,
    MachineState,
    State,
    deciding_event,
    failure_event,
    step,
)
from service.decision.threat import Assessment, ThreatLevel, ThreatMemory, assess
from service.messages import Command, CommandKind, Telemetry, Track, Tracks

CFG = DecisionConfig()
RIGHT: Vec3 = (0.0, 1.0, 0.0)
MOTION = frozenset(
    {
        CommandKind.VELOCITY_BODY,
        CommandKind.VELOCITY_NED,
        CommandKind.GOTO,
        CommandKind.HOLD,
        CommandKind.RESUME_MISSION,
        CommandKind.SET_MODE,
        CommandKind.RETURN_TO_LAUNCH,
    }
)
HAND_BACK = frozenset({CommandKind.RESUME_MISSION, CommandKind.SET_MODE})
_OBEY = {
    CommandKind.VELOCITY_BODY: "OFFBOARD",
    CommandKind.HOLD: "HOLD",
    CommandKind.GOTO: "HOLD",
    CommandKind.RESUME_MISSION: "MISSION",
    CommandKind.RETURN_TO_LAUNCH: "RETURN_TO_LAUNCH",
}


def _kinds(commands: Iterable[Command]) -> list[CommandKind]:
    return [c.kind for c in commands]


class Sim:
    """Drives ``step`` like the decide stage would, against a vehicle that obeys (or not)."""

    def __init__(self, cfg: DecisionConfig = CFG, now: float = 100.0) -> None:
        self.cfg = cfg
        self.state = MachineState()
        self.now = now
        self.frame = 0
        self.mode = "MISSION"  # what telemetry shows
        self.comply = True  # the vehicle takes every mode we ask for, at once
        self.last: Inputs | None = None
        self.perception_t: float | None = None  # newest valid capture time fed so far

    def tick(
        self,
        level: ThreatLevel = ThreatLevel.NONE,
        *,
        dt: float = 1 / 16,  # exact in binary, so time shifts stay exact
        mode: str | None = None,
        track_id: int = 1,
        escape: Vec3 = RIGHT,
        ttc_s: float = 4.0,
        valid: bool = True,
        fresh: bool = True,
        ego_valid: bool = True,
        camera_ok: bool = True,
        events: Iterable[Event] = (),
        armed: bool = True,
        in_air: bool = True,
        link: bool = True,
        alt_m: float = 20.0,
        position: tuple[float, float, float] | None = (47.0, 8.0, 520.0),
    ) -> tuple[Command, ...]:
        self.now += dt
        self.frame += 1
        if mode is not None:
            self.mode = mode
        telemetry = Telemetry(
            t_receive=self.now,
            valid=link,
            link_up=link,
            armed=armed,
            in_air=in_air,
            flight_mode=self.mode,
            position_ned_m=(0.0, 0.0, -alt_m),
            velocity_ned_m_s=(5.0, 0.0, 0.0),
            attitude_deg=(0.0, 0.0, 0.0),
            altitude_rel_m=alt_m,
            position_lat_lon_alt=position,
        )
        threat = level > ThreatLevel.NONE
        assessment = Assessment(
            frame_id=self.frame,
            t_capture=self.now if fresh else self.now - 10.0,
            valid=valid,
            level=level,
            ego_valid=ego_valid,
            track_id=track_id if threat else None,
            reasons=(f"trk {track_id} test",) if threat else (),
            time_to_contact_s=ttc_s if threat else None,
            escape_body=escape if threat else None,
        )
        if valid:
            self.perception_t = max(self.perception_t or -math.inf, assessment.t_capture)
        self.last = Inputs(assessment, telemetry, camera_ok, frozenset(events))
        self.state, commands = step(self.state, self.last, self.now, self.cfg)
        if self.comply:
            for c in commands:
                if c.kind is CommandKind.SET_MODE:
                    self.mode = str(c.args["mode"])
                elif c.kind in _OBEY:
                    self.mode = _OBEY[c.kind]
        return commands

    def until(self, target: State, limit: int = 400, **kwargs: Any) -> tuple[Command, ...]:
        for _ in range(limit):
            commands = self.tick(**kwargs)
            if self.state.state is target:
                return commands
        raise AssertionError(f"never reached {target}, stuck in {self.state.state}")


def reach(target: State, cfg: DecisionConfig = CFG, now: float = 100.0) -> Sim:
    """A Sim that got to ``target`` the way a flight would."""
    sim = Sim(cfg, now)
    if target is State.IDLE:
        return sim
    sim.tick()
    if target is State.MONITOR:
        return sim
    if target is State.OPERATOR_HOLD:
        sim.tick(events={Event.RETRIGGER_LIMIT})
        return sim
    # A threat whose predicted contact is within the next step: the path clear after it ends the
    # sidestep at once (a later contact keeps it going: see the pass-by tests).
    sim.tick(ThreatLevel.AVOID, ttc_s=0.05)
    started = sim.now
    while sim.now - started < cfg.min_avoid_s:  # the sidestep's shortest run, still threatened
        sim.tick(ThreatLevel.AVOID, ttc_s=0.05)
    if target is State.AVOID:
        return sim
    sim.tick()
    if target is State.HOLD:
        return sim
    if target is State.YIELDED:
        sim.tick(dt=cfg.mode_change_lag_s)
        sim.tick(mode="POSCTL")
        return sim
    sim.comply = False  # the resume request stays unconfirmed
    sim.until(State.RESUME)
    return sim


# --- the full table: state x effect -> next state ------------------------------------------------

REPRESENTATIVE: Mapping[Effect, dict[str, Any]] = {
    Effect.NONE: {},
    Effect.RESUME: {"events": {Event.CLEAR_CONFIRMED}},
    Effect.RELEASED: {"events": {Event.RESUME_CONFIRMED}},
    Effect.BLOCK_RESUME: {"level": ThreatLevel.CAUTION},
    Effect.AVOID: {"level": ThreatLevel.AVOID},
    Effect.HOLD: {"events": {Event.AVOID_TIMEOUT}},
    Effect.HOLD_FOR_OPERATOR: {"events": {Event.RETRIGGER_LIMIT}},
    Effect.BLOCK_ACT: {"events": {Event.MODE_NOT_ALLOWED}},
    Effect.BLIND: {"camera_ok": False},
    Effect.RETURN: {"events": {Event.OPERATOR_TIMEOUT}},
    Effect.YIELD: {"events": {Event.PILOT_OVERRIDE}},
    Effect.IDLE: {"in_air": False},
}
REPRESENTATIVE_EVENT: Mapping[Effect, Event] = {
    Effect.NONE: Event.PATH_CLEAR,
    Effect.RESUME: Event.CLEAR_CONFIRMED,
    Effect.RELEASED: Event.RESUME_CONFIRMED,
    Effect.BLOCK_RESUME: Event.THREAT_CAUTION,
    Effect.AVOID: Event.THREAT_AVOID,
    Effect.HOLD: Event.AVOID_TIMEOUT,
    Effect.HOLD_FOR_OPERATOR: Event.RETRIGGER_LIMIT,
    Effect.BLOCK_ACT: Event.MODE_NOT_ALLOWED,
    Effect.BLIND: Event.CAMERA_LOST,
    Effect.RETURN: Event.OPERATOR_TIMEOUT,
    Effect.YIELD: Event.PILOT_OVERRIDE,
    Effect.IDLE: Event.NOT_FLYING,
}

IGN = None  # ignored: the state does not respond; the step goes as with the path clear
S = State
E = Effect
_COLUMNS = (
    E.NONE, E.RESUME, E.RELEASED, E.BLOCK_RESUME, E.AVOID, E.HOLD,
    E.HOLD_FOR_OPERATOR, E.BLOCK_ACT, E.BLIND, E.RETURN, E.YIELD, E.IDLE,
)  # fmt: skip
_ROWS: Mapping[State, tuple[State | None, ...]] = {
    #                 NONE             RESUME    RELEASED   BLOCK_RES  AVOID      HOLD       HOLD_OP          BLOCK_ACT  BLIND      RETURN     YIELD      IDLE  # noqa: E501
    S.IDLE: (         S.MONITOR,       IGN,      IGN,       IGN,       S.AVOID,   S.HOLD,    S.OPERATOR_HOLD, S.MONITOR, S.IDLE,    IGN,       IGN,       S.IDLE),  # noqa: E501
    S.MONITOR: (      S.MONITOR,       IGN,      IGN,       IGN,       S.AVOID,   S.HOLD,    S.OPERATOR_HOLD, S.MONITOR, S.MONITOR, IGN,       IGN,       S.IDLE),  # noqa: E501
    S.AVOID: (        S.HOLD,          IGN,      IGN,       S.AVOID,   S.AVOID,   S.HOLD,    S.OPERATOR_HOLD, IGN,       S.HOLD,    S.YIELDED, S.YIELDED, S.IDLE),  # noqa: E501
    S.HOLD: (         S.HOLD,          S.RESUME, IGN,       S.HOLD,    S.AVOID,   S.HOLD,    S.OPERATOR_HOLD, IGN,       S.HOLD,    S.YIELDED, S.YIELDED, S.IDLE),  # noqa: E501
    S.RESUME: (       S.RESUME,        IGN,      S.MONITOR, S.HOLD,    S.AVOID,   S.HOLD,    S.OPERATOR_HOLD, IGN,       S.HOLD,    S.YIELDED, S.YIELDED, S.IDLE),  # noqa: E501
    S.OPERATOR_HOLD: (S.OPERATOR_HOLD, IGN,      IGN,       IGN,       IGN,       IGN,       IGN,             IGN,       IGN,       S.YIELDED, S.YIELDED, S.IDLE),  # noqa: E501
    S.YIELDED: (      S.MONITOR,       IGN,      IGN,       IGN,       S.YIELDED, S.YIELDED, S.YIELDED,       S.YIELDED, S.YIELDED, IGN,       IGN,       S.IDLE),  # noqa: E501
}  # fmt: skip
TABLE: Mapping[tuple[State, Effect], State | None] = {
    (state, effect): row[i] for state, row in _ROWS.items() for i, effect in enumerate(_COLUMNS)
}


def test_table_is_full() -> None:
    """The expected table covers every state against every effect."""
    assert set(TABLE) == {(s, e) for s in State for e in Effect}
    assert all(EVENTS[REPRESENTATIVE_EVENT[e]].effect is e for e in Effect)


@pytest.mark.parametrize(("state", "effect"), list(TABLE), ids=str)
def test_state_effect_table(state: State, effect: Effect) -> None:
    """Each state meets each effect as the table says (ignored effects: as with the path clear)."""
    sim = reach(state)
    assert sim.state.state is state
    sim.tick(**REPRESENTATIVE[effect])
    expected = TABLE[(state, effect)]
    decided = deciding_event(state, sim.state.active)
    if expected is None:
        assert decided is not REPRESENTATIVE_EVENT[effect]
        baseline = reach(state)
        baseline.tick()
        expected = baseline.state.state
    else:
        assert decided is REPRESENTATIVE_EVENT[effect]
    assert sim.state.state is expected


def test_generated_readme_table_matches_the_expected_table() -> None:
    """`python -m tools.state_table` (the README table) agrees with this table cell by cell."""
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-m", "tools.state_table"],
        cwd=root,
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    header = next(ln for ln in out.splitlines() if ln.startswith("| state \\ effect |"))
    effects = [Effect(c.strip()) for c in header.strip("|").split("|")[1:]]
    cells = {}
    for line in out.splitlines():
        parts = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| ") and parts[0] in set(State) and len(parts) == len(effects) + 1:
            for effect, cell in zip(effects, parts[1:], strict=True):
                ignored = cell.startswith("(")
                cells[(State(parts[0]), effect)] = None if ignored else State(cell.strip("*"))
    assert cells == TABLE


# --- rules, one behaviour each -------------------------------------------------------------------


def test_first_confirmed_threat_commands_in_the_same_step() -> None:
    """The step that first sees a confirmed AVOID threat already sends the sidestep setpoint."""
    sim = reach(State.MONITOR)
    commands = sim.tick(ThreatLevel.AVOID)
    assert sim.state.state is State.AVOID
    assert _kinds(commands)[0] is CommandKind.VELOCITY_BODY


@pytest.mark.parametrize(
    ("action", "first"),
    [
        ("avoid", CommandKind.VELOCITY_BODY),
        ("hold", CommandKind.HOLD),
        ("reroute", CommandKind.HOLD),
    ],
)
def test_first_stop_threat_acts_in_the_same_step(action: str, first: CommandKind) -> None:
    """The step that first sees a STOP threat already acts: the sidestep when sidestepping is
    the action (a stop leaves the vehicle on the collision course), else a hold."""
    sim = reach(State.MONITOR, DecisionConfig(action=action))
    assert first in _kinds(sim.tick(ThreatLevel.STOP))


def test_avoid_sends_a_setpoint_every_step() -> None:
    """While avoiding, every step carries a VELOCITY_BODY setpoint."""
    sim = reach(State.AVOID)
    for _ in range(5):
        assert _kinds(sim.tick(ThreatLevel.AVOID)) == [CommandKind.VELOCITY_BODY]


def test_escape_is_latched_while_avoiding() -> None:
    """The sidestep keeps the direction it started with even if the object's side flips."""
    sim = reach(State.AVOID)
    (c,) = sim.tick(ThreatLevel.AVOID, escape=(0.0, -1.0, 0.0))
    assert c.args["right_m_s"] > 0.0


def test_avoid_times_out_into_hold() -> None:
    """After max_avoid_s the sidestep stops and the vehicle hovers."""
    sim = reach(State.AVOID)
    commands = sim.until(State.HOLD, level=ThreatLevel.AVOID)
    assert sim.state.transition is not None
    assert sim.state.transition.cause == Event.AVOID_TIMEOUT.value
    assert _kinds(commands)[:2] == [CommandKind.HOLD, CommandKind.STOP_SETPOINTS]


def test_path_clear_ends_the_sidestep_in_hold() -> None:
    """A clear path stops the sidestep: HOLD, then our setpoints stop."""
    sim = reach(State.AVOID)
    assert _kinds(sim.tick())[:2] == [CommandKind.HOLD, CommandKind.STOP_SETPOINTS]
    assert sim.state.state is State.HOLD


def test_hold_resumes_only_after_clear_s() -> None:
    """The hand-back comes after the path has been clear for clear_s, not before."""
    sim = reach(State.HOLD)
    sim.comply = False
    start = sim.now
    sim.until(State.RESUME)
    assert sim.now - start >= CFG.clear_s
    assert sim.now - start < CFG.clear_s + 0.1


def test_caution_restarts_the_clear_timer() -> None:
    """Something near the path while holding restarts the wait from zero."""
    sim = reach(State.HOLD)
    for _ in range(30):
        sim.tick()
    sim.tick(ThreatLevel.CAUTION)
    assert sim.state.clear_since_s is None


def test_clear_timer_needs_a_valid_frame() -> None:
    """An invalid frame is not a clear path: the clear timer does not run on it."""
    sim = reach(State.HOLD)
    sim.tick()
    assert sim.state.clear_since_s is not None
    sim.tick(valid=False)
    assert sim.state.clear_since_s is None


def test_resume_continues_an_interrupted_mission() -> None:
    """Taken over from MISSION, sidestep hands back with RESUME_MISSION."""
    sim = reach(State.HOLD)
    commands = sim.until(State.RESUME)
    assert CommandKind.RESUME_MISSION in _kinds(commands)


def test_resume_returns_to_the_mode_taken_over_from() -> None:
    """Taken over from POSCTL, sidestep hands back with SET_MODE POSCTL."""
    sim = Sim()
    sim.tick(mode="POSCTL")
    sim.tick(ThreatLevel.AVOID)
    sim.tick()
    commands = sim.until(State.RESUME)
    (set_mode,) = [c for c in commands if c.kind is CommandKind.SET_MODE]
    assert set_mode.args["mode"] == "POSCTL"


def test_confirmed_resume_returns_to_monitor() -> None:
    """Telemetry showing the resumed mode ends the episode."""
    sim = reach(State.HOLD)
    sim.until(State.RESUME)
    sim.tick()
    assert sim.state.state is State.MONITOR
    assert sim.state.took_from_mode is None


def test_unconfirmed_resume_is_retried_then_held_for_the_operator() -> None:
    """A resume telemetry never confirms is re-sent resume_retries times, then we hold."""
    sim = reach(State.RESUME)
    sent = 1
    while sim.state.state is State.RESUME:
        sent += sum(k in HAND_BACK for k in _kinds(sim.tick(dt=0.25)))
    assert sent == 1 + CFG.resume_retries
    assert sim.state.state is State.OPERATOR_HOLD


def test_caution_during_resume_goes_back_to_hold() -> None:
    """Never resume while something is near the path: back to HOLD."""
    sim = reach(State.RESUME)
    assert CommandKind.HOLD in _kinds(sim.tick(ThreatLevel.CAUTION))
    assert sim.state.state is State.HOLD


def test_own_old_mode_within_the_lag_is_not_an_override() -> None:
    """Right after our request, telemetry still showing the old mode is expected."""
    sim = reach(State.MONITOR)
    sim.comply = False
    sim.tick(ThreatLevel.AVOID)
    sim.tick(ThreatLevel.AVOID, dt=CFG.mode_change_lag_s - 0.2)
    assert sim.state.state is State.AVOID


def test_old_mode_after_the_lag_is_an_override() -> None:
    """Once the lag has passed, any mode but the one we asked for means someone else decided."""
    sim = reach(State.MONITOR)
    sim.comply = False
    sim.tick(ThreatLevel.AVOID)
    sim.tick(ThreatLevel.AVOID, dt=CFG.mode_change_lag_s + 0.05)
    assert sim.state.state is State.YIELDED


def test_third_mode_is_an_override_at_once() -> None:
    """A mode that is neither ours nor the one before our request needs no lag to be believed."""
    sim = reach(State.HOLD)
    sim.tick(mode="POSCTL")
    assert sim.state.state is State.YIELDED


def test_yield_stops_setpoints_once() -> None:
    """Yielding sends STOP_SETPOINTS (and a STATUSTEXT) once, then nothing."""
    sim = reach(State.AVOID)
    first = sim.tick(ThreatLevel.AVOID, mode="ALTCTL")
    assert _kinds(first) == [CommandKind.STOP_SETPOINTS, CommandKind.STATUSTEXT]
    assert all(sim.tick(ThreatLevel.AVOID) == () for _ in range(20))


def test_yielded_waits_while_a_threat_is_present() -> None:
    """Back in an allowed mode but with a threat on the path, the operator still has it."""
    sim = reach(State.YIELDED)
    sim.tick(ThreatLevel.AVOID, mode="MISSION")
    assert sim.state.state is State.YIELDED


def test_yielded_monitors_again_when_intent_is_clear() -> None:
    """An allowed mode we did not command and a clear path: back to monitoring."""
    sim = reach(State.YIELDED)
    sim.tick(mode="ALTCTL")  # not allowed: the operator is still flying
    assert sim.state.transition is None
    sim.tick(mode="MISSION")
    assert sim.state.state is State.MONITOR


def test_our_own_request_lagging_is_not_intent() -> None:
    """While yielded, telemetry at last showing our own request is not the operator's intent."""
    sim = reach(State.MONITOR)
    sim.comply = False
    sim.tick(ThreatLevel.AVOID)  # asks for OFFBOARD
    sim.tick(mode="POSCTL")  # the pilot, at once
    assert sim.state.state is State.YIELDED
    sim.tick(mode="OFFBOARD")  # our request, arriving late
    assert sim.state.state is State.YIELDED


def test_perception_stale_while_avoiding_holds() -> None:
    """No fresh perception while in control: HOLD, never carry on blind."""
    sim = reach(State.AVOID)
    sim.tick(ThreatLevel.AVOID, fresh=False, dt=CFG.perception_timeout_s + 0.1)
    assert sim.state.state is State.HOLD


def test_camera_lost_while_monitoring_blocks_acting() -> None:
    """Without the camera, a threat in the last assessment starts nothing."""
    sim = reach(State.MONITOR)
    assert sim.tick(ThreatLevel.AVOID, camera_ok=False) == ()
    assert sim.state.state is State.MONITOR


def test_ego_motion_invalid_for_long_holds() -> None:
    """Ego-motion invalid for longer than ego_invalid_timeout_s is blindness: HOLD."""
    sim = reach(State.AVOID)
    sim.until(State.HOLD, level=ThreatLevel.AVOID, ego_valid=False, dt=0.1, limit=15)
    assert Event.EGO_MOTION_LOST in sim.state.active


def test_link_lost_while_avoiding_holds() -> None:
    """Telemetry lost while in control: HOLD."""
    sim = reach(State.AVOID)
    sim.tick(ThreatLevel.AVOID, link=False)
    assert sim.state.state is State.HOLD


def test_mode_not_allowed_blocks_acting() -> None:
    """In a mode outside allowed_modes (e.g. LAND) sidestep does not act on a threat."""
    sim = reach(State.MONITOR)
    assert sim.tick(ThreatLevel.AVOID, mode="LAND") == ()
    assert Event.MODE_NOT_ALLOWED in sim.state.active


def test_landing_goes_idle_without_a_command() -> None:
    """Landed while avoiding: IDLE and no command at all."""
    sim = reach(State.AVOID)
    assert sim.tick(ThreatLevel.AVOID, in_air=False) == ()
    assert sim.state.state is State.IDLE


def test_no_downward_escape_below_min_altitude() -> None:
    """Near the floor the sidestep does not descend; it goes sideways instead."""
    sim = reach(State.MONITOR)
    (v, _) = sim.tick(ThreatLevel.AVOID, escape=(0.0, 0.1, 0.995), alt_m=CFG.min_altitude_m + 1)
    assert v.args["down_m_s"] <= 0.0
    assert v.args["right_m_s"] == pytest.approx(CFG.max_speed_m_s)


def test_downward_escape_allowed_high_above_the_floor() -> None:
    """With room below, an object above the path is escaped downwards (and across)."""
    sim = reach(State.MONITOR)
    (v, _) = sim.tick(ThreatLevel.AVOID, escape=(0.0, 0.0, 1.0), alt_m=100.0)
    assert v.args["down_m_s"] == pytest.approx(CFG.vertical_m_s)


def test_descent_stops_at_the_floor() -> None:
    """A latched downward escape stops descending once the floor is reached."""
    sim = reach(State.MONITOR)
    sim.tick(ThreatLevel.AVOID, escape=(0.0, 0.0, 1.0), alt_m=100.0)
    (v,) = sim.tick(ThreatLevel.AVOID, alt_m=CFG.min_altitude_m)
    assert v.args["down_m_s"] <= 0.0


def test_a_level_sidestep_climbs() -> None:
    """An object level with the path: across at sqrt(max^2 - vertical^2), up at vertical_m_s,
    the speed within max_speed_m_s; the ground station is told which way."""
    sim = reach(State.MONITOR)
    v, text = sim.tick(ThreatLevel.AVOID)
    across = math.sqrt(CFG.max_speed_m_s**2 - CFG.vertical_m_s**2)
    assert v.args["right_m_s"] == pytest.approx(across)
    assert v.args["down_m_s"] == pytest.approx(-CFG.vertical_m_s)
    assert v.args["forward_m_s"] == pytest.approx(0.0)
    assert "right+up" in text.args["text"]
    (again,) = sim.tick(ThreatLevel.AVOID)  # the latched escape keeps climbing
    assert again.args["down_m_s"] == pytest.approx(-CFG.vertical_m_s)


@pytest.mark.parametrize(
    ("away", "right", "down"),
    [
        ((0.0, 0.3, -0.954), 4.0, -3.0),  # below the path: across and up, not straight up
        ((0.0, 0.95, 0.31), 4.0, 3.0),  # above: across and down, never up at it
        ((0.0, 0.99, 0.1), 4.0, -3.0),  # within 10 deg of level: climbs (it sinks slowly)
        ((0.0, 0.0, 1.0), 4.0, 3.0),  # straight above: to the right, and down
        ((0.0, -1.0, 0.0), -4.0, -3.0),  # level, right of the path: left and up
    ],
)
def test_the_sidestep_is_across_with_a_vertical_part(away: Vec3, right: float, down: float) -> None:
    """Mostly across the path, away from the object; the vertical part down from an object
    above, else up (high above the floor and far below the climb ceiling)."""
    sim = reach(State.MONITOR)
    v, _ = sim.tick(ThreatLevel.AVOID, escape=away, alt_m=100.0)
    got = (v.args["forward_m_s"], v.args["right_m_s"], v.args["down_m_s"])
    assert got == pytest.approx((0.0, right, down))


def test_vertical_m_s_zero_keeps_the_sidestep_level() -> None:
    """vertical_m_s = 0: straight across at max_speed_m_s, even from an object above."""
    sim = reach(State.MONITOR, DecisionConfig(vertical_m_s=0.0))
    v, _ = sim.tick(ThreatLevel.AVOID, escape=(0.0, 0.6, 0.8), alt_m=100.0)
    got = (v.args["forward_m_s"], v.args["right_m_s"], v.args["down_m_s"])
    assert got == pytest.approx((0.0, CFG.max_speed_m_s, 0.0))


@pytest.mark.parametrize("max_speed", [2.0, 3.0, 5.0, 15.0])
def test_the_vertical_part_never_takes_over_the_sidestep(max_speed: float) -> None:
    """Whatever the speed bound, the vertical part is at most 0.6 of it: the sidestep stays
    across."""
    cfg = DecisionConfig(max_speed_m_s=max_speed, vertical_m_s=15.0)
    sim = reach(State.MONITOR, cfg)
    v, _ = sim.tick(ThreatLevel.AVOID)
    assert -v.args["down_m_s"] == pytest.approx(0.6 * max_speed)
    assert v.args["right_m_s"] == pytest.approx(0.8 * max_speed)


def test_the_climb_stops_at_max_climb_m_above_the_takeover() -> None:
    """Climbing at the ceiling (max_climb_m over the altitude sidestep took the vehicle at), the
    sidestep goes on level at full speed; below it, it climbs no faster than reaching it in a
    second, and what the climb gives up goes across."""
    sim = reach(State.MONITOR)
    v, _ = sim.tick(ThreatLevel.AVOID, alt_m=20.0)
    assert v.args["down_m_s"] == pytest.approx(-CFG.vertical_m_s)
    (near,) = sim.tick(ThreatLevel.AVOID, alt_m=20.0 + CFG.max_climb_m - 1.0)
    assert near.args["down_m_s"] == pytest.approx(-1.0)
    assert near.args["right_m_s"] == pytest.approx(math.sqrt(CFG.max_speed_m_s**2 - 1.0))
    (at,) = sim.tick(ThreatLevel.AVOID, alt_m=20.0 + CFG.max_climb_m)
    assert at.args["down_m_s"] == pytest.approx(0.0)
    assert at.args["right_m_s"] == pytest.approx(CFG.max_speed_m_s)


def test_a_reroute_climbs_no_higher_than_max_climb_m() -> None:
    """The reroute's offset point is within the episode's climb ceiling too."""
    sim = reach(State.MONITOR, DecisionConfig(action="reroute", max_climb_m=4.0))
    goto, _ = sim.tick(ThreatLevel.AVOID, escape=(0.0, 0.0, -1.0), alt_m=20.0)
    assert goto.kind is CommandKind.GOTO
    assert goto.args["alt_amsl_m"] == pytest.approx(520.0 + 4.0)


def test_retriggers_are_limited_per_track() -> None:
    """The same track can retrigger AVOID max_retriggers times; then we hold for the operator."""
    sim = reach(State.MONITOR)
    entries = 0
    for _ in range(CFG.max_retriggers + 2):
        sim.tick(ThreatLevel.AVOID, track_id=5)
        if sim.state.state is not State.AVOID:
            break
        entries += 1
        sim.tick()  # clear: hold
        sim.until(State.MONITOR)  # resume and confirm
    assert entries == 1 + CFG.max_retriggers
    assert sim.state.state is State.OPERATOR_HOLD


def test_another_track_is_not_a_retrigger() -> None:
    """The retrigger count is per track id."""
    sim = reach(State.MONITOR)
    for track_id in range(1, CFG.max_retriggers + 4):
        sim.tick(ThreatLevel.AVOID, track_id=track_id)
        assert sim.state.state is State.AVOID
        sim.tick()
        sim.until(State.MONITOR)


def test_action_hold_stops_instead_of_sidestepping() -> None:
    """With action "hold" an AVOID threat stops the vehicle."""
    sim = reach(State.MONITOR, DecisionConfig(action="hold"))
    commands = sim.tick(ThreatLevel.AVOID)
    assert sim.state.state is State.HOLD
    assert _kinds(commands) == [CommandKind.HOLD, CommandKind.STATUSTEXT]


def test_action_reroute_sends_one_goto_offset_along_the_escape() -> None:
    """With action "reroute", one GOTO reroute_offset_m to the escape side, then no more."""
    sim = reach(State.MONITOR, DecisionConfig(action="reroute"))
    goto, _ = sim.tick(ThreatLevel.AVOID)  # nose north, escape right: east
    assert goto.kind is CommandKind.GOTO
    east_m = math.radians(goto.args["lon_deg"] - 8.0) * 6_378_137.0 * math.cos(math.radians(47.0))
    assert east_m == pytest.approx(CFG.reroute_offset_m, rel=1e-6)
    assert goto.args["lat_deg"] == pytest.approx(47.0)
    assert goto.args["alt_amsl_m"] == pytest.approx(520.0)
    assert sim.tick(ThreatLevel.AVOID) == ()


def test_reroute_without_position_stops() -> None:
    """No global position to reroute from: stop and hover instead."""
    sim = reach(State.MONITOR, DecisionConfig(action="reroute"))
    sim.tick(ThreatLevel.AVOID, position=None)
    assert sim.state.state is State.HOLD


def test_operator_hold_returns_to_launch_after_the_timeout() -> None:
    """With rtl_on_operator_hold_s set, a long operator hold ends in RETURN_TO_LAUNCH."""
    sim = reach(State.OPERATOR_HOLD, DecisionConfig(rtl_on_operator_hold_s=3.0))
    commands = sim.until(State.YIELDED)
    assert CommandKind.RETURN_TO_LAUNCH in _kinds(commands)


def test_old_mode_echo_after_rtl_is_not_intent() -> None:
    """Right after our RTL, telemetry still showing HOLD does not hand the vehicle back to us."""
    sim = reach(State.OPERATOR_HOLD, DecisionConfig(rtl_on_operator_hold_s=1.0))
    sim.comply = False
    sim.until(State.YIELDED)
    sim.tick()  # telemetry still shows HOLD, allowed, but it is our own old request
    assert sim.state.state is State.YIELDED


def test_operator_hold_never_resumes_by_itself() -> None:
    """A clear path does not end an operator hold."""
    sim = reach(State.OPERATOR_HOLD)
    for _ in range(200):
        assert sim.tick() == ()
    assert sim.state.state is State.OPERATOR_HOLD


@pytest.mark.parametrize(
    ("state", "kwargs"),
    [
        (State.MONITOR, {"level": ThreatLevel.AVOID}),
        (State.MONITOR, {"level": ThreatLevel.STOP}),
        (State.AVOID, {}),
        (State.AVOID, {"level": ThreatLevel.AVOID, "fresh": False, "dt": 1.0}),
        (State.HOLD, {"events": {Event.CLEAR_CONFIRMED}}),
        (State.MONITOR, {"events": {Event.RETRIGGER_LIMIT}}),
    ],
)
def test_every_decision_tells_the_ground_station(state: State, kwargs: dict[str, Any]) -> None:
    """Each avoidance decision and each resume sends one STATUSTEXT of at most 50 characters."""
    sim = reach(state)
    commands = sim.tick(**kwargs)
    texts = [c for c in commands if c.kind is CommandKind.STATUSTEXT]
    assert len(texts) == 1
    assert 0 < len(texts[0].args["text"]) <= STATUSTEXT_MAX_CHARS


def test_commands_carry_frame_time_and_reason() -> None:
    """Every command names its frame, the decision time and why."""
    sim = reach(State.MONITOR)
    for c in sim.tick(ThreatLevel.AVOID):
        assert c.frame_id == sim.frame
        assert c.t_decided == sim.now
        assert c.reason.startswith("threat_avoid")


def test_transition_is_recorded_with_its_cause() -> None:
    """A step that changes state says from what, to what and why; a step that stays says None."""
    sim = reach(State.MONITOR, DecisionConfig(action="hold"))
    sim.tick(ThreatLevel.STOP)
    t = sim.state.transition
    assert t is not None
    assert (t.old, t.new, t.cause) == (State.MONITOR, State.HOLD, "threat_stop")
    sim.tick(ThreatLevel.STOP)
    assert sim.state.transition is None


def test_back_event_fires_once_after_a_loss() -> None:
    """CAMERA_BACK is active on the one step after CAMERA_LOST ends."""
    sim = reach(State.MONITOR)
    sim.tick(camera_ok=False)
    sim.tick()
    assert Event.CAMERA_BACK in sim.state.active
    sim.tick()
    assert Event.CAMERA_BACK not in sim.state.active


def test_external_events_are_read_through_the_table() -> None:
    """An event raised outside the machine acts through its effect."""
    sim = reach(State.AVOID)
    sim.tick(ThreatLevel.AVOID, events={Event.AVOID_TIMEOUT})
    assert sim.state.state is State.HOLD


def test_assess_and_step_act_on_the_confirming_frame() -> None:
    """Through the real threat assessment: the frame that confirms the threat gets the setpoint."""
    camera = CameraModel.from_config(CameraConfig())
    threat_cfg = ThreatConfig()
    memory = ThreatMemory()
    state = MachineState()
    acted_at = None
    for k in range(10):
        t_s = 100.0 + k / 30.0
        track = Track(1, (315, 235, 10, 10), (320.0, 240.0), (0.0, 0.0), True, 10, 10, 0,
                      1.0 / (4.0 * 30.0), 4.0, None)  # fmt: skip
        tracks = Tracks(k, t_s, True, (track,), (480, 640), fps=30.0)
        telemetry = Telemetry(t_s, True, True, True, True, "MISSION", (0.0, 0.0, -20.0),
                              (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), 20.0)  # fmt: skip
        assessment, memory = assess(
            tracks, telemetry, camera, threat_cfg, memory, path_ned=state.path_ned
        )
        state, commands = step(state, Inputs(assessment, telemetry), t_s, CFG)
        if commands and acted_at is None:
            acted_at = k
            assert commands[0].kind is CommandKind.VELOCITY_BODY
            assert commands[0].frame_id == k
    assert acted_at == threat_cfg.confirm_frames - 1
    assert state.path_ned == pytest.approx((1.0, 0.0, 0.0))


# --- properties ----------------------------------------------------------------------------------

MODES = ("MISSION", "POSCTL", "HOLD", "OFFBOARD", "LAND", "ALTCTL", "RETURN_TO_LAUNCH")


def _mostly(usual: Any, *rare: Any, weight: int = 8) -> st.SearchStrategy[Any]:
    """Usually ``usual``: flights are mostly nominal, so that the rare faults meet every state."""
    return st.sampled_from((usual,) * weight + rare)


_unit = st.tuples(*(st.floats(-1.0, 1.0),) * 3).filter(lambda v: norm(v) > 0.1)
_tick = st.fixed_dictionaries(
    {
        "dt": st.integers(1, 24).map(lambda k: k / 64.0),  # exact in binary: shifts stay exact
        "level": _mostly(ThreatLevel.NONE, *ThreatLevel, weight=4),
        "mode": _mostly("follow", *MODES),
        "track_id": st.integers(1, 2),
        "escape": _unit.map(lambda v: tuple(x / norm(v) for x in v)),
        "valid": _mostly(True, False),
        "fresh": _mostly(True, False),
        "camera_ok": _mostly(True, False),
        "ego_valid": _mostly(True, False),
        "link": _mostly(True, False),
        "armed": _mostly(True, False, weight=20),
        "in_air": _mostly(True, False, weight=20),
        "alt_m": st.floats(0.0, 40.0),
    }
)
# A flight is a few stretches of steady conditions, each held for a while: timers get to expire.
_flight = st.lists(st.tuples(_tick, st.integers(1, 40)), min_size=1, max_size=10).map(
    lambda stretches: [tick for tick, n in stretches for _ in range(n)]
)
_configs = st.sampled_from(
    (
        CFG,
        DecisionConfig(action="hold"),
        DecisionConfig(action="reroute"),
        DecisionConfig(max_retriggers=0, rtl_on_operator_hold_s=1.0, clear_s=0.5),
        DecisionConfig(max_speed_m_s=2.0),  # slower than the vertical part's default
        DecisionConfig(max_speed_m_s=8.0, vertical_m_s=0.0),
    )
)
_settings = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _fly(sim: Sim, tick: dict[str, Any]) -> tuple[Command, ...]:
    kwargs = dict(tick)
    mode = kwargs.pop("mode")
    sim.comply = mode == "follow"
    return sim.tick(**kwargs, mode=None if mode == "follow" else mode)


def _start(cfg: DecisionConfig, data: st.DataObject) -> Sim:
    return reach(data.draw(st.sampled_from(State)), cfg)


@_settings
@given(cfg=_configs, flight=_flight, data=st.data())
def test_never_resume_while_a_threat_is_present(
    cfg: DecisionConfig, flight: list[dict[str, Any]], data: st.DataObject
) -> None:
    """A hand-back is only ever sent on a fresh, valid assessment of a clear path."""
    sim = _start(cfg, data)
    for tick in flight:
        commands = _fly(sim, tick)
        if HAND_BACK & set(_kinds(commands)):
            assert sim.last is not None
            a = sim.last.assessment
            assert a is not None
            assert a.valid
            assert tick["fresh"]
            assert a.level is ThreatLevel.NONE
            assert tick["camera_ok"]
            assert Event.PATH_CLEAR in sim.state.active


@_settings
@given(cfg=_configs, flight=_flight, data=st.data())
def test_every_velocity_command_is_within_bounds(
    cfg: DecisionConfig, flight: list[dict[str, Any]], data: st.DataObject
) -> None:
    """Setpoints never exceed max_speed_m_s, never descend at or below the altitude floor nor
    climb at or above the episode's ceiling, and always go across at least 0.8 of their speed
    (the vertical part never takes over)."""
    sim = _start(cfg, data)
    for tick in flight:
        for c in _fly(sim, tick):
            if c.kind is CommandKind.VELOCITY_BODY:
                v = (c.args["forward_m_s"], c.args["right_m_s"], c.args["down_m_s"])
                assert norm(v) <= cfg.max_speed_m_s + 1e-9
                assert math.hypot(v[0], v[1]) >= 0.8 * norm(v) - 1e-9
                ceiling = sim.state.climb_ceiling_m
                if ceiling is not None and tick["alt_m"] >= ceiling:
                    assert c.args["down_m_s"] >= 0.0
                if tick["alt_m"] <= cfg.min_altitude_m:
                    assert c.args["down_m_s"] <= 0.0
                assert c.args["yawspeed_deg_s"] == 0.0


@_settings
@given(cfg=_configs, flight=_flight, data=st.data())
def test_never_a_command_while_disarmed_or_landed(
    cfg: DecisionConfig, flight: list[dict[str, Any]], data: st.DataObject
) -> None:
    """Telemetry saying disarmed or landed silences the machine completely."""
    sim = _start(cfg, data)
    for tick in flight:
        commands = _fly(sim, tick)
        if not (tick["armed"] and tick["in_air"]):
            assert commands == ()
            assert sim.state.state is State.IDLE


@_settings
@given(cfg=_configs, flight=_flight, data=st.data())
def test_perception_loss_in_control_ends_in_hold(
    cfg: DecisionConfig, flight: list[dict[str, Any]], data: st.DataObject
) -> None:
    """Blind while in control: the next state hovers (HOLD or operator hold), never carries on."""
    sim = _start(cfg, data)
    overriding = {Event.NOT_FLYING, Event.PILOT_OVERRIDE, Event.OPERATOR_TIMEOUT}
    for tick in flight:
        was = sim.state.state
        commands = _fly(sim, tick)
        seen = sim.perception_t
        stale = seen is None or sim.now - seen > cfg.perception_timeout_s
        blind = stale or not tick["camera_ok"] or not tick["link"]
        if was in IN_CONTROL and blind and not (overriding & sim.state.active):
            assert sim.state.state in (State.HOLD, State.OPERATOR_HOLD)
            assert not {CommandKind.VELOCITY_BODY, CommandKind.GOTO} & set(_kinds(commands))
            assert not HAND_BACK & set(_kinds(commands))


@_settings
@given(
    cfg=_configs,
    start=st.sampled_from(sorted(IN_CONTROL)),
    pilot_mode=st.sampled_from(("POSCTL", "ALTCTL", "LAND", "MISSION", "RETURN_TO_LAUNCH")),
    after=_flight,
)
def test_pilot_override_always_yields_and_stays_silent(
    cfg: DecisionConfig, start: State, pilot_mode: str, after: list[dict[str, Any]]
) -> None:
    """A mode someone else chose leads to YIELDED; after its one STOP_SETPOINTS, no motion
    command until the operator's intent is clear (then only MONITOR or IDLE follow)."""
    sim = reach(start, cfg)
    sim.comply = False
    requested = sim.state.requested_mode
    if pilot_mode == requested:
        pilot_mode = "ALTCTL"
    sim.tick(mode=pilot_mode, dt=cfg.mode_change_lag_s + 1 / 64)
    assert sim.state.state is State.YIELDED
    for tick in after:
        kwargs = dict(tick, mode=tick["mode"] if tick["mode"] != "follow" else None)
        commands = sim.tick(**kwargs)
        if sim.state.state is not State.YIELDED:
            assert sim.state.state in (State.MONITOR, State.IDLE)
            assert commands == ()
            if sim.state.state is State.MONITOR:
                assert sim.mode in cfg.allowed_modes
            break
        assert not MOTION & set(_kinds(commands))
        assert commands == ()


def _trace(
    cfg: DecisionConfig, flight: list[dict[str, Any]], start: State, shift: float
) -> list[tuple[State, list[tuple[CommandKind, list[tuple[str, Any]], str]]]]:
    sim = reach(start, cfg, now=100.0 + shift)
    out = []
    for tick in flight:
        commands = _fly(sim, tick)
        out.append(
            (sim.state.state, [(c.kind, sorted(c.args.items()), c.reason) for c in commands])
        )
    return out


@_settings
@given(cfg=_configs, flight=_flight, start=st.sampled_from(State))
def test_timers_are_deterministic_given_now(
    cfg: DecisionConfig, flight: list[dict[str, Any]], start: State
) -> None:
    """The same inputs give the same states and commands; shifting every time changes nothing."""
    first = _trace(cfg, flight, start, 0.0)
    assert first == _trace(cfg, flight, start, 0.0)
    assert first == _trace(cfg, flight, start, 4096.0)


@_settings
@given(cfg=_configs, flight=_flight, data=st.data())
def test_statustext_fits_and_commands_are_stamped(
    cfg: DecisionConfig, flight: list[dict[str, Any]], data: st.DataObject
) -> None:
    """Every STATUSTEXT fits 50 characters; every command carries t_decided=now and a reason."""
    sim = _start(cfg, data)
    for tick in flight:
        for c in _fly(sim, tick):
            assert c.t_decided == sim.now
            assert c.reason
            if c.kind is CommandKind.STATUSTEXT:
                assert len(c.args["text"]) <= STATUSTEXT_MAX_CHARS


def test_min_avoid_keeps_the_sidestep_going_through_an_early_clear() -> None:
    """With min_avoid_s set, a clear path right after the sidestep starts does not end it."""
    sim = reach(State.AVOID, DecisionConfig(min_avoid_s=1.0))
    started = sim.state.since_s
    assert started is not None
    while sim.now - started < 0.9:
        commands = sim.tick(ThreatLevel.NONE)
        assert sim.state.state is State.AVOID
        assert CommandKind.VELOCITY_BODY in _kinds(commands)
    sim.until(State.HOLD, limit=40)
    assert sim.now - started >= 1.0


def test_sidestep_runs_until_the_threats_predicted_contact() -> None:
    """A clear path before the threat's time to contact is the object out of view beside us, not
    gone: the sidestep goes on until the contact time has passed, then hovers."""
    sim = Sim(DecisionConfig(min_avoid_s=0.0))  # the contact alone sets the sidestep's length
    sim.tick()
    sim.tick(ThreatLevel.AVOID, ttc_s=1.5)
    assert sim.state.state is State.AVOID
    contact = sim.now + 1.5
    while sim.now + 1 / 16 < contact:
        commands = sim.tick()
        assert sim.state.state is State.AVOID
        assert CommandKind.VELOCITY_BODY in _kinds(commands)
    sim.until(State.HOLD, limit=4)
    assert sim.now >= contact


def test_hold_waits_out_the_predicted_contact_before_resuming() -> None:
    """A stop with a contact further off than clear_s hovers until that contact has passed and
    the path has been clear for clear_s: a close object that left the view has not passed yet."""
    sim = Sim(DecisionConfig(action="hold"))
    sim.tick()
    ttc_s = CFG.clear_s + 2.0
    sim.tick(ThreatLevel.STOP, ttc_s=ttc_s)
    assert sim.state.state is State.HOLD
    contact = sim.now + ttc_s
    sim.comply = False
    sim.until(State.RESUME)
    assert sim.now >= contact


def test_later_sightings_move_the_predicted_contact_on() -> None:
    """Each AVOID/STOP assessment moves the pass-by time to its own contact, never earlier."""
    sim = Sim()
    sim.tick()
    sim.tick(ThreatLevel.AVOID, ttc_s=3.0)
    first = sim.state.pass_by_s
    assert first == pytest.approx(sim.now + 3.0)
    sim.tick(ThreatLevel.AVOID, ttc_s=0.5)  # a noisy, nearer reading does not shorten it
    assert sim.state.pass_by_s == first
    sim.tick(ThreatLevel.AVOID, ttc_s=4.0)
    assert sim.state.pass_by_s == pytest.approx(sim.now + 4.0)
    sim.tick(ThreatLevel.CAUTION, ttc_s=9.0)  # below AVOID: no contact is predicted
    assert sim.state.pass_by_s == pytest.approx(sim.now - 1 / 16 + 4.0)


def test_a_path_blocked_for_blocked_s_is_gone_around() -> None:
    """Something that stays in the path without closing in (a drone hovering there) holds us
    for blocked_s; then sidestep goes around it instead of hovering until the battery ends."""
    sim = reach(State.HOLD)
    start = sim.now
    while sim.now - start < CFG.blocked_s - 0.1:
        sim.tick(ThreatLevel.CAUTION)
        assert sim.state.state is State.HOLD
    commands = sim.until(State.AVOID, limit=8, level=ThreatLevel.CAUTION)
    assert sim.state.transition is not None
    assert sim.state.transition.cause == Event.PATH_BLOCKED.value
    assert CommandKind.VELOCITY_BODY in _kinds(commands)
    assert CommandKind.STATUSTEXT in _kinds(commands)


def test_going_around_is_bounded_by_the_retrigger_limit() -> None:
    """A blockage that is still there after each detour ends in a hold for the operator."""
    sim = reach(State.HOLD)
    detours = 0
    for _ in range(4000):
        sim.tick(ThreatLevel.CAUTION)
        t = sim.state.transition
        if t is not None and t.new is State.AVOID:
            assert t.cause == Event.PATH_BLOCKED.value
            detours += 1
        if sim.state.state is State.OPERATOR_HOLD:
            break
    assert sim.state.state is State.OPERATOR_HOLD
    assert 1 <= detours <= CFG.max_retriggers + 1


def test_action_hold_never_goes_around() -> None:
    """With action = "hold" a blocked path keeps us hovering (for the operator to decide)."""
    cfg = DecisionConfig(action="hold")
    sim = reach(State.MONITOR, cfg)
    sim.tick(ThreatLevel.STOP)
    assert sim.state.state is State.HOLD
    for _ in range(int(2 * cfg.blocked_s * 16)):
        sim.tick(ThreatLevel.CAUTION)
        assert sim.state.state is State.HOLD


def test_a_failed_sidestep_falls_back_to_a_hold() -> None:
    """The adapter gave up on the sidestep's setpoints (offboard refused): still threatened,
    sidestep stops the stream and holds, instead of flying on towards the object."""
    sim = reach(State.AVOID)
    commands = sim.tick(ThreatLevel.AVOID, events={Event.AVOID_FAILED})
    assert sim.state.state is State.HOLD
    kinds = _kinds(commands)
    assert CommandKind.HOLD in kinds
    assert CommandKind.STOP_SETPOINTS in kinds
    assert not any(k in kinds for k in (CommandKind.VELOCITY_BODY, CommandKind.VELOCITY_NED))
    assert sim.state.transition is not None
    assert sim.state.transition.cause == Event.AVOID_FAILED.value


def test_a_failed_hold_is_held_for_the_operator() -> None:
    """A hold that did not take: hold again and tell the operator (critical), never resume."""
    sim = reach(State.HOLD)
    commands = sim.tick(events={Event.HOLD_FAILED})
    assert sim.state.state is State.OPERATOR_HOLD
    kinds = _kinds(commands)
    assert CommandKind.HOLD in kinds
    status = [c for c in commands if c.kind is CommandKind.STATUSTEXT]
    assert status
    assert status[0].args["severity"] == "critical"


@pytest.mark.parametrize("event", [Event.AVOID_FAILED, Event.HOLD_FAILED])
def test_a_command_failure_reported_after_the_hand_back_is_ignored(event: Event) -> None:
    """Not in control (the failure report came late): monitoring goes on, nothing is sent."""
    sim = reach(State.MONITOR)
    commands = sim.tick(events={event})
    assert sim.state.state is State.MONITOR
    assert commands == ()


def test_failed_commands_raise_their_events() -> None:
    """The sidestep's commands raise AVOID_FAILED, a hold HOLD_FAILED; the rest none."""
    assert failure_event(CommandKind.VELOCITY_BODY) is Event.AVOID_FAILED
    assert failure_event(CommandKind.VELOCITY_NED) is Event.AVOID_FAILED
    assert failure_event(CommandKind.GOTO) is Event.AVOID_FAILED
    assert failure_event(CommandKind.HOLD) is Event.HOLD_FAILED
    for kind in (CommandKind.STATUSTEXT, CommandKind.STOP_SETPOINTS, CommandKind.RESUME_MISSION):
        assert failure_event(kind) is None


def test_after_a_failed_sidestep_the_threat_is_held_for_not_sidestepped_again() -> None:
    """The same threat (or a blocked path) after the failure: hold, no new setpoints, until the
    control episode ends; the next episode may sidestep again."""
    sim = reach(State.AVOID)
    sim.tick(ThreatLevel.AVOID, events={Event.AVOID_FAILED})
    assert sim.state.state is State.HOLD
    for _ in range(10):
        commands = sim.tick(ThreatLevel.AVOID, ttc_s=0.05)
        assert sim.state.state is State.HOLD
        assert CommandKind.VELOCITY_BODY not in _kinds(commands)
    sim.until(State.MONITOR)  # clear: resume, then monitor
    sim.tick(ThreatLevel.AVOID, track_id=2)
    assert sim.state.state is State.AVOID


def test_an_imminent_threat_mid_sidestep_keeps_the_sidestep_going() -> None:
    """STOP-level while already escaping: keep escaping (a hold would throw the lateral speed
    away where the object is heading); the sidestep's time limit still ends it in a hold."""
    sim = reach(State.AVOID)
    commands = sim.tick(ThreatLevel.STOP, ttc_s=0.5)
    assert sim.state.state is State.AVOID
    assert CommandKind.VELOCITY_BODY in _kinds(commands)
    assert CommandKind.HOLD not in _kinds(commands)
    sim.until(State.HOLD, level=ThreatLevel.STOP, ttc_s=0.5)
    assert sim.state.transition is not None
    assert sim.state.transition.cause == Event.AVOID_TIMEOUT.value
    # A threat that stays: a few more sidesteps (re-triggers), then a hold for the operator,
    # never climbing past the episode's ceiling.
    ceiling = sim.state.climb_ceiling_m
    assert ceiling is not None
    sim.until(State.OPERATOR_HOLD, limit=4000, level=ThreatLevel.STOP, ttc_s=0.5)
    assert sim.state.climb_ceiling_m == ceiling


@pytest.mark.parametrize("state", [State.MONITOR, State.HOLD])
def test_an_imminent_threat_is_sidestepped_when_sidestepping_is_the_action(state: State) -> None:
    """Monitoring or hovering, an imminent threat starts the sidestep: hovering in its way is
    what a collision course needs, not what it avoids. The log still says it was imminent."""
    sim = reach(state)
    commands = sim.tick(ThreatLevel.STOP, ttc_s=0.5)
    assert sim.state.state is State.AVOID
    assert sim.state.transition is not None
    assert sim.state.transition.cause == Event.THREAT_STOP.value
    assert CommandKind.VELOCITY_BODY in _kinds(commands)


def test_an_imminent_threat_while_monitoring_stops_a_reroute() -> None:
    """With the reroute as the action (a GOTO is too slow for a contact this close), an
    imminent threat is a full stop."""
    sim = reach(State.MONITOR, DecisionConfig(action="reroute"))
    sim.tick(ThreatLevel.STOP, ttc_s=0.5)
    assert sim.state.state is State.HOLD
