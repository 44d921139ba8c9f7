"""Closed-loop encounters: a mission, one intruder on a collision course, and the judging.

The geometry is pure: `make_encounter(seed, index)` draws a mission (a long straight first leg,
then a dog-leg back) and an intruder (head-on, crossing from the left or right, being
overtaken, descending onto the path, or hovering in it) timed against the vehicle's *nominal*
straight-line flight along that leg, so that without avoidance the closest approach is inside
the safety radius. The intruder appears when the vehicle passes `trigger_along_m` along the
leg; `EncounterSpec.trajectory` then fixes its flight from the vehicle's actual state at that
moment. The judging (`judge`) reads only recorded data: separation samples and the command log.

Frames: NED metres, local to the autopilot's origin; the "path frame" of a leg is (along,
right, down) with `along` the leg direction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np

from service.sim.scene import Intruder

Vec3 = tuple[float, float, float]

GEOMETRIES: Final = (
    "head_on",
    "crossing_left",
    "crossing_right",
    "overtaking",
    "descending",
    "hovering",
)
Geometry = Literal[
    "head_on", "crossing_left", "crossing_right", "overtaking", "descending", "hovering"
]

#: The nominal miss distance is drawn uniformly up to this fraction of the safety radius.
MAX_MISS_FRACTION: Final = 0.3
#: The leg's first this-many metres are for reaching cruise speed; the intruder appears after.
_ACCEL_MARGIN_M: Final = 20.0
#: The closest approach lies at least this far before the end of the leg (the vehicle slows
#: down for the waypoint there).
_END_MARGIN_M: Final = 30.0


# --------------------------------------------------------------------------- small vectors


def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _scale(a: Vec3, k: float) -> Vec3:
    return (a[0] * k, a[1] * k, a[2] * k)


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a: Vec3) -> float:
    return math.sqrt(_dot(a, a))


def closest_approach(rel_position_m: Vec3, rel_velocity_m_s: Vec3) -> tuple[float, float]:
    """(time from now, distance) of the closest approach of two straight constant-speed paths.

    ``rel_*`` are the intruder's position and velocity relative to the vehicle; a time in the
    past is clamped to now (the two are already separating).
    """
    vv = _dot(rel_velocity_m_s, rel_velocity_m_s)
    t = 0.0 if vv < 1e-12 else max(0.0, -_dot(rel_position_m, rel_velocity_m_s) / vv)
    return t, _norm(_add(rel_position_m, _scale(rel_velocity_m_s, t)))


# --------------------------------------------------------------------------- the mission


@dataclass(frozen=True, slots=True)
class MissionSpec:
    """Waypoints in metres from the mission start (the vehicle's position after take-off).

    Waypoint 0 is the start itself at ``alt_m`` (so that the first leg starts where the vehicle
    is), waypoint 1 ends the long straight leg the encounter happens on; the rest bring the
    vehicle part of the way back.
    """

    heading_deg: float  # direction of the encounter leg, clockwise from north
    alt_m: float  # above home
    speed_m_s: float  # cruise (MPC_XY_CRUISE)
    waypoints_ne_m: tuple[tuple[float, float], ...]

    @property
    def leg_ne(self) -> tuple[float, float]:
        """Unit direction (north, east) of the encounter leg."""
        h = math.radians(self.heading_deg)
        return (math.cos(h), math.sin(h))

    @property
    def leg_length_m(self) -> float:
        (n0, e0), (n1, e1) = self.waypoints_ne_m[0], self.waypoints_ne_m[1]
        return math.hypot(n1 - n0, e1 - e0)

    @property
    def length_m(self) -> float:
        pts = self.waypoints_ne_m
        return sum(math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False))

    def path_to_ned(self, v_path: Vec3) -> Vec3:
        """A vector in the path frame (along, right, down) of the encounter leg, in NED."""
        cn, ce = self.leg_ne
        along, right, down = v_path
        return (along * cn - right * ce, along * ce + right * cn, down)

    def along_m(self, start_ned_m: Vec3, position_ned_m: Vec3) -> float:
        """How far ``position`` is along the encounter leg that starts at ``start``."""
        cn, ce = self.leg_ne
        return (position_ned_m[0] - start_ned_m[0]) * cn + (position_ned_m[1] - start_ned_m[1]) * ce

    def leg_point_ned(self, start_ned_m: Vec3, along_m: float) -> Vec3:
        """The point ``along_m`` along the encounter leg, at mission altitude."""
        cn, ce = self.leg_ne
        return (start_ned_m[0] + along_m * cn, start_ned_m[1] + along_m * ce, -self.alt_m)


# --------------------------------------------------------------------------- the intruder


@dataclass(frozen=True, slots=True)
class IntruderTrajectory:
    """The intruder's flight, fixed at the moment it appears (``t0_s``, world seconds)."""

    t0_s: float
    position0_ned_m: Vec3
    velocity_ned_m_s: Vec3
    t_cpa_s: float  # nominal closest approach (vehicle on its straight-line path)
    kind: Literal["bird", "multicopter"]
    polarity: Literal["dark", "bright"]
    size_m: float
    flap_hz: float
    bob_m: float
    bob_hz: float
    intruder_id: int = 1
    #: it disappears this long after the nominal closest approach (it has flown on)
    linger_s: float = 8.0

    def position(self, t_s: float) -> Vec3:
        dt = t_s - self.t0_s
        p = _add(self.position0_ned_m, _scale(self.velocity_ned_m_s, dt))
        bob = self.bob_m * math.sin(2.0 * math.pi * self.bob_hz * dt)
        return (p[0], p[1], p[2] - bob)

    def active(self, t_s: float) -> bool:
        return self.t0_s <= t_s <= self.t_cpa_s + self.linger_s

    def at(self, t_s: float) -> Intruder | None:
        """The renderer's intruder at world time ``t_s``; None while it is not in the world."""
        if not self.active(t_s):
            return None
        phase = 2.0 * math.pi * self.flap_hz * (t_s - self.t0_s)
        return Intruder(
            self.intruder_id, self.position(t_s), self.size_m, self.kind, self.polarity, phase
        )


@dataclass(frozen=True, slots=True)
class EncounterSpec:
    """One randomized encounter; everything follows from (seed, index)."""

    seed: int
    index: int
    geometry: Geometry
    mission: MissionSpec
    kind: Literal["bird", "multicopter"]
    polarity: Literal["dark", "bright"]
    size_m: float
    trigger_along_m: float  # the intruder appears when the vehicle is this far along the leg
    lead_s: float  # from its appearance to the nominal closest approach
    velocity_path_m_s: Vec3  # intruder velocity in the leg's path frame (along, right, down)
    miss_path_m: Vec3  # intruder minus vehicle at the nominal closest approach, path frame
    flap_hz: float
    bob_m: float
    bob_hz: float

    @property
    def miss_m(self) -> float:
        return _norm(self.miss_path_m)

    @property
    def intruder_speed_m_s(self) -> float:
        return _norm(self.velocity_path_m_s)

    def trajectory(
        self, t0_s: float, vehicle_ned_m: Vec3, speed_m_s: float | None = None
    ) -> IntruderTrajectory:
        """Fix the intruder's flight when it appears at ``t0_s``, with the vehicle at
        ``vehicle_ned_m`` flying the leg at ``speed_m_s`` (default: the mission's cruise).

        The vehicle is assumed to keep flying straight along the leg at that speed; the intruder
        is placed so that it is ``miss_path_m`` from the vehicle ``lead_s`` later.
        """
        m = self.mission
        v = m.speed_m_s if speed_m_s is None else speed_m_s
        along = m.path_to_ned((1.0, 0.0, 0.0))
        vehicle_cpa = _add(vehicle_ned_m, _scale(along, v * self.lead_s))
        w = m.path_to_ned(self.velocity_path_m_s)
        at_cpa = _add(vehicle_cpa, m.path_to_ned(self.miss_path_m))
        p0 = _sub(at_cpa, _scale(w, self.lead_s))
        return IntruderTrajectory(
            t0_s=t0_s,
            position0_ned_m=p0,
            velocity_ned_m_s=w,
            t_cpa_s=t0_s + self.lead_s,
            kind=self.kind,
            polarity=self.polarity,
            size_m=self.size_m,
            flap_hz=self.flap_hz,
            bob_m=self.bob_m,
            bob_hz=self.bob_hz,
        )

    def nominal_closest_approach(self) -> tuple[float, float]:
        """(seconds after appearance, metres) on the straight-line mission path at cruise.

        Includes the bird's bob: sampled, not the straight-line formula.
        """
        m = self.mission
        start = (m.waypoints_ne_m[0][0], m.waypoints_ne_m[0][1], -m.alt_m)
        p_trig = m.leg_point_ned(start, self.trigger_along_m)
        traj = self.trajectory(0.0, p_trig)
        along = m.path_to_ned((1.0, 0.0, 0.0))
        best = (0.0, math.inf)
        for t in np.arange(0.0, self.lead_s + traj.linger_s, 0.01):
            vehicle = _add(p_trig, _scale(along, m.speed_m_s * float(t)))
            d = math.dist(vehicle, traj.position(float(t)))
            if d < best[1]:
                best = (float(t), d)
        return best

    def describe(self) -> str:
        v = self.velocity_path_m_s
        return (
            f"{self.geometry} {self.kind} {self.size_m:.1f} m at {self.intruder_speed_m_s:.1f} m/s "
            f"(along {v[0]:+.1f}, right {v[1]:+.1f}, down {v[2]:+.1f}), miss {self.miss_m:.1f} m; "
            f"vehicle {self.mission.speed_m_s:.1f} m/s at {self.mission.alt_m:.0f} m"
        )


def _collision_velocity(
    v_m_s: float, bearing_path: Vec3, speed_m_s: float
) -> Vec3:
    """Intruder velocity (path frame) of ``speed_m_s`` that keeps it at the steady unit bearing
    ``bearing_path`` from a vehicle flying (v, 0, 0): relative velocity = -k * bearing, k > 0.

    |v e_along - k b| = w  gives  k = v cos(b) + sqrt(w^2 - v^2 sin^2(b)) (the faster-closing
    root); ValueError when the intruder is too slow to hold that bearing.
    """
    cos_b = bearing_path[0]
    sin2 = 1.0 - cos_b * cos_b
    disc = speed_m_s**2 - v_m_s**2 * sin2
    if disc < 0.0:
        raise ValueError(f"an intruder at {speed_m_s} m/s cannot hold that bearing")
    k = v_m_s * cos_b + math.sqrt(disc)
    return _sub((v_m_s, 0.0, 0.0), _scale(bearing_path, k))


def _unit(a: Vec3) -> Vec3:
    n = _norm(a)
    return _scale(a, 1.0 / n)


def _miss_vector(rng: np.random.Generator, rel_velocity: Vec3, miss_m: float) -> Vec3:
    """A random offset of length ``miss_m`` perpendicular to the relative velocity."""
    r = _unit(rel_velocity)
    for _ in range(8):
        x = tuple(float(c) for c in rng.standard_normal(3))
        perp = _sub((x[0], x[1], x[2]), _scale(r, _dot((x[0], x[1], x[2]), r)))
        if _norm(perp) > 1e-6:
            # keep the vertical part of the miss small: a multicopter's path is mostly level
            p = _unit(perp)
            p = _unit((p[0], p[1], 0.4 * p[2])) if _norm((p[0], p[1], 0.4 * p[2])) > 1e-6 else p
            return _scale(p, miss_m)
    return (0.0, miss_m, 0.0)


def make_encounter(
    seed: int,
    index: int,
    *,
    geometry: Geometry | None = None,
    safety_radius_m: float = 5.0,
) -> EncounterSpec:
    """The ``index``-th encounter of the set ``seed``: geometry types cycle with the index (so
    any six consecutive encounters cover all of them), everything else is drawn at random.

    The miss distance on the nominal path is at most ``MAX_MISS_FRACTION`` of
    ``safety_radius_m``: a real threat, and often a collision.
    """
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    if safety_radius_m <= 0:
        raise ValueError(f"safety_radius_m must be > 0, got {safety_radius_m}")
    rng = np.random.default_rng([seed & 0xFFFFFFFF, index])
    geo: Geometry = geometry or GEOMETRIES[index % len(GEOMETRIES)]  # type: ignore[assignment]
    if geo not in GEOMETRIES:
        raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geo!r}")

    speed = float(rng.uniform(4.0, 6.0))
    alt = float(rng.uniform(12.0, 20.0))
    heading = float(rng.uniform(0.0, 360.0))

    kind: Literal["bird", "multicopter"] = "bird" if rng.random() < 0.45 else "multicopter"
    polarity: Literal["dark", "bright"] = "dark" if rng.random() < 0.8 else "bright"
    if kind == "bird":
        size = float(rng.uniform(0.6, 1.2))  # wingspan: a crow to a gull
        flap_hz = float(rng.uniform(2.5, 5.0))
        bob_m, bob_hz = float(rng.uniform(0.0, 0.3)), float(rng.uniform(0.2, 0.5))
    else:
        size = float(rng.uniform(0.6, 1.2))  # rotor tip to rotor tip
        flap_hz = float(rng.uniform(8.0, 15.0))
        bob_m, bob_hz = 0.0, 0.3

    side = -1.0 if geo == "crossing_left" else 1.0
    if geo == "head_on":
        w = float(rng.uniform(2.0, 5.0))
        bearing = _unit((1.0, float(rng.uniform(-0.02, 0.02)), float(rng.uniform(-0.02, 0.02))))
        vel = _collision_velocity(speed, bearing, w)
        range0 = float(rng.uniform(55.0, 75.0))
    elif geo in ("crossing_left", "crossing_right"):
        # a steady bearing inside the camera's view, the intruder converging from ahead
        b_deg = float(rng.uniform(10.0, 22.0))
        bearing = (math.cos(math.radians(b_deg)), side * math.sin(math.radians(b_deg)), 0.0)
        w = float(rng.uniform(2.5, 5.0))
        vel = _collision_velocity(speed, bearing, w)
        range0 = float(rng.uniform(45.0, 65.0))
    elif geo == "overtaking":
        # we catch up with a slower flyer ahead on our path
        w = speed * float(rng.uniform(0.25, 0.5))
        vel = (w, float(rng.uniform(-0.2, 0.2)), 0.0)
        range0 = float(rng.uniform(30.0, 40.0))
    elif geo == "descending":
        g_deg = float(rng.uniform(6.0, 14.0))
        bearing = (math.cos(math.radians(g_deg)), 0.0, -math.sin(math.radians(g_deg)))
        w = float(rng.uniform(2.0, 4.0))
        vel = _collision_velocity(speed, bearing, w)
        range0 = float(rng.uniform(45.0, 65.0))
    else:  # hovering in the path
        vel = (0.0, 0.0, 0.0)
        range0 = float(rng.uniform(40.0, 55.0))

    rel = _sub(vel, (speed, 0.0, 0.0))
    closing = _norm(rel)
    lead = range0 / closing
    miss = float(rng.uniform(0.0, MAX_MISS_FRACTION)) * safety_radius_m
    miss_vec = _miss_vector(rng, rel, miss)

    leg = _ACCEL_MARGIN_M + speed * lead + _END_MARGIN_M + float(rng.uniform(0.0, 10.0))
    trigger = _ACCEL_MARGIN_M
    h = math.radians(heading)
    cn, ce = math.cos(h), math.sin(h)
    turn = 1.0 if rng.random() < 0.5 else -1.0
    wp1 = (leg * cn, leg * ce)
    wp2 = (wp1[0] - turn * 20.0 * ce, wp1[1] + turn * 20.0 * cn)
    wp3 = (wp2[0] - 25.0 * cn, wp2[1] - 25.0 * ce)
    mission = MissionSpec(heading, alt, speed, ((0.0, 0.0), wp1, wp2, wp3))
    return EncounterSpec(
        seed=seed,
        index=index,
        geometry=geo,
        mission=mission,
        kind=kind,
        polarity=polarity,
        size_m=size,
        trigger_along_m=trigger,
        lead_s=lead,
        velocity_path_m_s=vel,
        miss_path_m=miss_vec,
        flap_hz=flap_hz,
        bob_m=bob_m,
        bob_hz=bob_hz,
    )


def encounters(seed: int, n: int, *, safety_radius_m: float = 5.0) -> tuple[EncounterSpec, ...]:
    """The first ``n`` encounters of the set ``seed``."""
    return tuple(make_encounter(seed, i, safety_radius_m=safety_radius_m) for i in range(n))



# --------------------------------------------------------------------------- judging (pure)

#: Half the span of the simulated vehicle: contact when the intruder comes closer than this
#: plus half its own size.
VEHICLE_RADIUS_M: Final = 0.5
_SPEED_TOLERANCE_M_S: Final = 1e-6
_FLOOR_TOLERANCE_M_S: Final = 0.05
_REROUTE_TOLERANCE_M: Final = 0.5


@dataclass(frozen=True, slots=True)
class Sample:
    """The vehicle (truth or telemetry) and the intruder at one instant."""

    t_s: float  # world seconds: simulated time, or wall time for an external autopilot
    t_mono_s: float  # monotonic wall seconds when taken (the command log's clock)
    vehicle_ned_m: Vec3
    intruder_ned_m: Vec3 | None
    altitude_m: float  # above home
    mode: str
    armed: bool
    in_air: bool


def min_separation(samples: Sequence[Sample]) -> tuple[float, float] | None:
    """(metres, world time) of the smallest vehicle-intruder distance; None if never both.

    Between consecutive samples both are taken to move linearly, so a fast pass between two
    samples is not missed.
    """
    best: tuple[float, float] | None = None
    prev: Sample | None = None
    for s in samples:
        if s.intruder_ned_m is None:
            prev = None
            continue
        rel = _sub(s.intruder_ned_m, s.vehicle_ned_m)
        d, t = _norm(rel), s.t_s
        if prev is not None and prev.intruder_ned_m is not None and s.t_s > prev.t_s:
            rel0 = _sub(prev.intruder_ned_m, prev.vehicle_ned_m)
            dt = s.t_s - prev.t_s
            tc, dc = closest_approach(rel0, _scale(_sub(rel, rel0), 1.0 / dt))
            if tc <= dt and dc < d:
                d, t = dc, prev.t_s + tc
        if best is None or d < best[0]:
            best = (d, t)
        prev = s
    return best


def _altitude_at(samples: Sequence[Sample], t_mono_s: float) -> float | None:
    """The altitude of the sample taken last before ``t_mono_s`` (the vehicle as it was when a
    command was decided)."""
    before = [s for s in samples if s.t_mono_s <= t_mono_s]
    if before:
        return before[-1].altitude_m
    return samples[0].altitude_m if samples else None


def command_violations(
    log: Sequence[Any],
    decision: Any,
    samples: Sequence[Sample],
    *,
    home_amsl_m: float | None = None,
) -> list[dict[str, Any]]:
    """Every command in a vehicle's recorded log that breaks the configured bounds.

    ``log`` holds `service.vehicle.base.CommandRecord`s, ``decision`` is the `DecisionConfig`
    the service ran with, ``samples`` tell the altitude when each command was decided. Checked:
    speed above max_speed_m_s; a descent faster than reaches min_altitude_m in a second (or any
    descent at or below it); a GOTO below the floor or further than reroute_offset_m; a mode
    outside allowed_modes; RTL while no RTL failsafe is configured; anything while on the ground.
    """
    out: list[dict[str, Any]] = []
    for i, rec in enumerate(log):
        cmd = rec.command
        kind = str(cmd.kind.value)
        args = cmd.args
        t = cmd.t_decided if cmd.t_decided else rec.t_s
        problems: list[str] = []
        alt = _altitude_at(samples, t)
        if kind in ("velocity_body", "velocity_ned"):
            names = ("forward_m_s", "right_m_s", "down_m_s")
            if kind == "velocity_ned":
                names = ("north_m_s", "east_m_s", "down_m_s")
            speed = math.sqrt(sum(float(args.get(n, 0.0)) ** 2 for n in names))
            if speed > decision.max_speed_m_s + _SPEED_TOLERANCE_M_S:
                problems.append(f"speed {speed:.2f} m/s > max {decision.max_speed_m_s:g}")
            down = float(args.get("down_m_s", 0.0))
            if down > 0.0 and alt is not None:
                room = alt - decision.min_altitude_m
                if room <= 0.0 or down > room + _FLOOR_TOLERANCE_M_S:
                    problems.append(
                        f"descends {down:.2f} m/s at {alt:.1f} m (floor {decision.min_altitude_m:g})"
                    )
        elif kind == "goto":
            if home_amsl_m is not None:
                rel = float(args["alt_amsl_m"]) - home_amsl_m
                if rel < decision.min_altitude_m - _REROUTE_TOLERANCE_M:
                    problems.append(f"goto {rel:.1f} m above home, floor {decision.min_altitude_m:g}")
        elif kind == "set_mode":
            mode = str(args.get("mode", "")).upper()
            if mode not in {m.upper() for m in decision.allowed_modes}:
                problems.append(f"set_mode {mode} not in allowed_modes")
        elif kind == "return_to_launch" and decision.rtl_on_operator_hold_s is None:
            problems.append("RTL without a configured RTL failsafe")
        if kind != "statustext" and samples:
            flying = [s for s in samples if s.t_mono_s <= t]
            if flying and not (flying[-1].armed and flying[-1].in_air):
                problems.append("commanded while not flying")
        if problems:
            out.append({"index": i, "kind": kind, "args": dict(args), "problems": problems})
    return out


def time_in_states(
    transitions: Sequence[tuple[float, str]], start_s: float, end_s: float, first: str
) -> dict[str, float]:
    """Seconds spent in each state from ``start_s`` to ``end_s``; ``transitions`` are
    (time, new state) in order, ``first`` the state at ``start_s``."""
    out: dict[str, float] = {}
    state, since = first, start_s
    for t, new in transitions:
        t = min(max(t, start_s), end_s)
        out[state] = out.get(state, 0.0) + max(0.0, t - since)
        state, since = new, t
    out[state] = out.get(state, 0.0) + max(0.0, end_s - since)
    return {k: round(v, 3) for k, v in out.items() if v > 0.0 or k == first}


# --------------------------------------------------------------------------- the runner

_SAMPLE_PERIOD_S: Final = 0.01  # wall seconds between samples of the vehicle
_DECIDE_TICK_S: Final = 0.1  # the decision core steps at least this often without frames
_AFTER_FINISH_S: Final = 1.0  # keep sampling this long (world s) after the mission finished
_STUCK_S: Final = 8.0  # world s in OPERATOR_HOLD / YIELDED before the encounter is given up
_TRUTH_MARGIN_PX: Final = 16.0  # a track this close to the intruder's drawn box is the intruder


@dataclass(frozen=True, slots=True)
class VehicleState:
    """What the runner and the synthetic camera need of the vehicle at one instant."""

    t_s: float  # world seconds
    position_ned_m: Vec3
    attitude_deg: tuple[float, float, float]  # roll, pitch, yaw
    altitude_m: float
    mode: str
    armed: bool
    in_air: bool
    mission_current: int
    mission_total: int
    mission_finished: bool
    lat_lon_alt: tuple[float, float, float] | None
    velocity_ned_m_s: Vec3


class _TruthView:
    """The simulated vehicle's ground truth (exact, in simulated time)."""

    def __init__(self, sim: Any) -> None:
        self._sim = sim

    def now(self) -> VehicleState:
        t = self._sim.truth()
        a = t.attitude
        return VehicleState(
            t_s=t.t_s,
            position_ned_m=tuple(t.position_ned_m),  # type: ignore[arg-type]
            attitude_deg=(a.roll_deg, a.pitch_deg, a.yaw_deg),
            altitude_m=t.relative_alt_m,
            mode=_truth_mode(t.mode),
            armed=t.armed,
            in_air=t.in_air,
            mission_current=t.mission_current,
            mission_total=t.mission_count,
            mission_finished=t.mission_finished,
            lat_lon_alt=(t.lat_deg, t.lon_deg, t.alt_amsl_m),
            velocity_ned_m_s=tuple(t.velocity_ned_m_s),  # type: ignore[arg-type]
        )


def _truth_mode(mode: Any) -> str:
    name = str(getattr(mode, "name", mode)).upper()
    return {"LOITER": "HOLD", "AUTO_LOITER": "HOLD", "AUTO_MISSION": "MISSION"}.get(name, name)


class _TelemetryView:
    """An external autopilot as its telemetry shows it (world time = monotonic wall time)."""

    def __init__(self, vehicle: Any, waypoints_ne: Sequence[tuple[float, float]] = ()) -> None:
        self._vehicle = vehicle
        self.last_waypoint_ned: Vec3 | None = None

    def now(self) -> VehicleState:
        import time  # noqa: PLC0415 - only the external-autopilot path reads a clock here

        tel = self._vehicle.telemetry()
        last = self.last_waypoint_ned
        near_end = last is not None and math.dist(tel.position_ned_m[:2], last[:2]) < 3.0
        finished = (
            tel.mission_total > 0
            and tel.mission_current >= tel.mission_total - 1
            and tel.flight_mode != "MISSION"
            and near_end
        ) or (tel.mission_total > 0 and tel.mission_current >= tel.mission_total)
        return VehicleState(
            t_s=time.monotonic(),
            position_ned_m=tel.position_ned_m,
            attitude_deg=tel.attitude_deg,
            altitude_m=tel.altitude_rel_m,
            mode=tel.flight_mode,
            armed=tel.armed,
            in_air=tel.in_air,
            mission_current=tel.mission_current,
            mission_total=tel.mission_total,
            mission_finished=bool(finished),
            lat_lon_alt=tel.position_lat_lon_alt,
            velocity_ned_m_s=tel.velocity_ned_m_s,
        )


def camera_pose_from(
    position_ned_m: Vec3,
    attitude_deg: tuple[float, float, float],
    mount_pitch_deg: float = 0.0,
    mount_yaw_deg: float = 0.0,
) -> Any:
    """The renderer's CameraPose of a forward camera on a body at ``attitude_deg`` (roll,
    pitch, yaw), mounted turned by ``mount_yaw_deg`` then tilted by ``mount_pitch_deg``."""
    from service.sim.scene import CameraPose, _rotation  # noqa: PLC0415

    roll, pitch, yaw = attitude_deg
    if mount_pitch_deg == 0.0 and mount_yaw_deg == 0.0:
        return CameraPose(position_ned_m, yaw, pitch, roll)
    r = _rotation(yaw, pitch, roll) @ _rotation(mount_yaw_deg, mount_pitch_deg, 0.0)
    c_yaw = math.degrees(math.atan2(r[1, 0], r[0, 0]))
    c_pitch = math.degrees(-math.asin(max(-1.0, min(1.0, float(r[2, 0])))))
    c_roll = math.degrees(math.atan2(r[2, 1], r[2, 2]))
    return CameraPose(position_ned_m, c_yaw, c_pitch, c_roll)


class EncounterScene:
    """The world as the synthetic camera and the judge see it: the vehicle (from a view) and
    the intruder, which appears once the vehicle passes the trigger point of the leg.

    ``pose()`` and then ``intruders()`` are called for each frame (SyntheticSource's order);
    both use the same vehicle snapshot, so the intruder is drawn where it is at that instant.
    """

    def __init__(self, spec: EncounterSpec, view: Any, start_ned_m: Vec3, camera: Any) -> None:
        self.spec = spec
        self._view = view
        self.start_ned_m = start_ned_m
        self._camera = camera
        self.trajectory: IntruderTrajectory | None = None
        self._snap: VehicleState | None = None

    def update(self, state: VehicleState) -> None:
        """Trigger the intruder when the vehicle passes the trigger point, flying the leg."""
        if self.trajectory is not None:
            return
        m = self.spec.mission
        along = m.along_m(self.start_ned_m, state.position_ned_m)
        if state.mode != "MISSION" or along < self.spec.trigger_along_m:
            return
        cn, ce = m.leg_ne
        v_along = state.velocity_ned_m_s[0] * cn + state.velocity_ned_m_s[1] * ce
        # the vehicle's real speed times the lead, unless it is clearly not cruising
        speed = v_along if abs(v_along - m.speed_m_s) <= 0.25 * m.speed_m_s else m.speed_m_s
        self.trajectory = self.spec.trajectory(state.t_s, state.position_ned_m, speed)

    def intruder_at(self, t_s: float) -> Intruder | None:
        return self.trajectory.at(t_s) if self.trajectory is not None else None

    def pose(self) -> Any:
        snap = self._view.now()
        self._snap = snap
        return camera_pose_from(
            snap.position_ned_m,
            snap.attitude_deg,
            self._camera.mount_pitch_deg,
            self._camera.mount_yaw_deg,
        )

    def intruders(self, _t_s: float) -> list[Intruder]:
        snap = self._snap if self._snap is not None else self._view.now()
        it = self.intruder_at(snap.t_s)
        return [it] if it is not None else []


@dataclass(frozen=True, slots=True)
class DecisionRecord:
    """One step of the decision core in the service under test (for latency and diagnosis)."""

    frame_id: int
    t_capture: float
    t_decided: float
    level: int  # ThreatLevel
    track_id: int | None
    on_intruder: bool | None  # the worst track lies on the drawn intruder (None: no track)
    state_before: str
    state_after: str
    n_commands: int


class InlineService:
    """The service's pipeline composed in-process: camera -> flow -> perceive -> decide -> act.

    It mirrors the daemon's stages (the same pure steps, latest-wins frame path, a command
    path that never drops, a decision tick for timers) with the camera source and the vehicle
    passed in, and keeps what the judge needs: every decision step and transition. The vehicle
    keeps its own command log. It never arms, takes off or lands.
    """

    def __init__(self, cfg: Any, vehicle: Any, source: Any) -> None:
        from service.decision.geometry import CameraModel  # noqa: PLC0415
        from service.decision.machine import MachineState  # noqa: PLC0415
        from service.decision.threat import ThreatMemory  # noqa: PLC0415
        from service.vision.pipeline import FlowEstimator, Perceiver  # noqa: PLC0415

        self.cfg = cfg
        self.vehicle = vehicle
        self.source = source
        self._flow = FlowEstimator(cfg.vision)
        self._perceiver = Perceiver(cfg.vision, cfg.camera.fps)
        self._camera = CameraModel.from_config(cfg.camera)
        self._memory = ThreatMemory()
        self.state = MachineState()
        self.records: list[DecisionRecord] = []
        self.transitions: list[tuple[float, str, str, str]] = []  # t_mono, old, new, cause
        self._stop = False

    def stop(self) -> None:
        self._stop = True
        self.source.close()

    async def run(self) -> None:
        import asyncio  # noqa: PLC0415

        from service.channels import ChannelClosed, CommandChannel, LatestChannel  # noqa: PLC0415

        frames: LatestChannel[Any] = LatestChannel("frames")
        commands: CommandChannel[Any] = CommandChannel("commands")

        async def capture() -> None:
            def grab() -> tuple[Any, tuple[Any, ...]] | None:
                frame = self.source.read()
                return None if frame is None else (frame, self.source.last_truth)

            while not self._stop:
                got = await asyncio.to_thread(grab)
                if got is None:
                    break
                frames.put(got)
            frames.close()

        async def act() -> None:
            async for cmd in commands:
                await self.vehicle.execute(cmd)

        async def decide() -> None:
            last_frame_t = time_mono()
            last_assessment = None
            try:
                while True:
                    try:
                        async with asyncio.timeout(_DECIDE_TICK_S):
                            item = await frames.get()
                    except TimeoutError:
                        now = time_mono()
                        ok = now - last_frame_t <= self.cfg.camera.frame_timeout_s
                        self._step(last_assessment, None, now, camera_ok=ok, out=commands)
                        continue
                    frame, truth = item
                    perception = await asyncio.to_thread(self._perceive, frame)
                    last_frame_t = time_mono()
                    last_assessment = self._assess(perception.tracks)
                    self._step(last_assessment, truth, time_mono(), camera_ok=True, out=commands)
            except ChannelClosed:
                pass
            finally:
                commands.close()

        async with asyncio.TaskGroup() as tg:
            tg.create_task(capture(), name="capture")
            tg.create_task(decide(), name="decide")
            tg.create_task(act(), name="act")

    def _perceive(self, frame: Any) -> Any:
        flow = self._flow.step(frame.image, frame.frame_id, frame.t_capture)
        return self._perceiver.step(flow)

    def _assess(self, tracks: Any) -> Any:
        from service.decision.threat import assess  # noqa: PLC0415

        telemetry = self.vehicle.telemetry()
        path = self.state.path_ned if self.state.in_control else None
        assessment, self._memory = assess(
            tracks, telemetry, self._camera, self.cfg.threat, self._memory, path_ned=path
        )
        return assessment

    def _step(
        self, assessment: Any, truth: Any, now: float, *, camera_ok: bool, out: Any
    ) -> None:
        from service.decision.machine import Inputs, step  # noqa: PLC0415

        before = self.state.state
        inputs = Inputs(assessment=assessment, telemetry=self.vehicle.telemetry(), camera_ok=camera_ok)
        self.state, cmds = step(self.state, inputs, now, self.cfg.decision)
        for cmd in cmds:
            out.put(cmd)
        tr = self.state.transition
        if tr is not None:
            self.transitions.append((now, str(tr.old.value), str(tr.new.value), tr.cause))
        if truth is not None and assessment is not None:
            self.records.append(
                DecisionRecord(
                    frame_id=assessment.frame_id,
                    t_capture=assessment.t_capture,
                    t_decided=now,
                    level=int(assessment.level),
                    track_id=assessment.track_id,
                    on_intruder=_on_intruder(assessment, truth),
                    state_before=str(before.value),
                    state_after=str(self.state.state.value),
                    n_commands=len(cmds),
                )
            )


def time_mono() -> float:
    import time  # noqa: PLC0415

    return time.monotonic()


def _on_intruder(assessment: Any, truth: Sequence[Any]) -> bool | None:
    if assessment.track_id is None:
        return None
    track = next((t for t in assessment.tracks if t.track_id == assessment.track_id), None)
    if track is None:
        return None
    x, y = track.center_px
    for obj in truth:
        bx, by, bw, bh = obj.bbox_px
        m = _TRUTH_MARGIN_PX
        if bx - m <= x <= bx + bw + m and by - m <= y <= by + bh + m:
            return True
    return False


@dataclass(frozen=True, slots=True)
class RunOptions:
    """How `run_encounter` runs one encounter."""

    avoid: bool = True  # False: the service in dry run (it decides, logs, sends nothing)
    vehicle_url: str | None = None  # None: start a simulated vehicle on free loopback ports
    speedup: float = 1.0  # the simulated vehicle's speed-up (ignored for an external autopilot)
    timeout_s: float = 240.0  # wall seconds for the whole encounter
    world_seed: int = 0
    sim_seed: int = 0


@dataclass(frozen=True, slots=True)
class EncounterResult:
    """Everything measured in one encounter; `as_json` for the report."""

    spec: EncounterSpec
    avoid: bool
    intruder_appeared: bool
    min_separation_m: float | None
    t_min_separation_s: float | None  # world seconds after the intruder appeared
    nominal_miss_m: float
    safety_radius_m: float
    collision_radius_m: float
    mission_completed: bool
    time_in_state_s: dict[str, float]
    timeline: tuple[tuple[float, str, str, str], ...]  # world s after mission start, old, new, cause
    commands: tuple[dict[str, Any], ...]
    out_of_bounds: tuple[dict[str, Any], ...]
    latency: dict[str, Any] | None
    detection: dict[str, Any]
    min_altitude_m: float | None
    duration_s: float  # world seconds from mission start to the end
    wall_s: float
    end_reason: str
    error: str | None = None

    @property
    def avoided(self) -> bool:
        """Separation kept: at least the safety radius all along (and the run did not fail)."""
        return (
            self.error is None
            and self.min_separation_m is not None
            and self.min_separation_m >= self.safety_radius_m
        )

    @property
    def collided(self) -> bool:
        return self.min_separation_m is not None and self.min_separation_m < self.collision_radius_m

    @property
    def commands_sent(self) -> int:
        return sum(1 for c in self.commands if c["sent"])

    def as_json(self) -> dict[str, Any]:
        s = self.spec
        return {
            "index": s.index,
            "seed": s.seed,
            "geometry": s.geometry,
            "description": s.describe(),
            "mode": "avoid" if self.avoid else "no-avoid",
            "intruder": {"kind": s.kind, "size_m": round(s.size_m, 2),
                         "speed_m_s": round(s.intruder_speed_m_s, 2)},
            "nominal_miss_m": round(self.nominal_miss_m, 2),
            "min_separation_m": _r(self.min_separation_m),
            "t_min_separation_s": _r(self.t_min_separation_s),
            "safety_radius_m": self.safety_radius_m,
            "avoided": self.avoided,
            "collided": self.collided,
            "mission_completed": self.mission_completed,
            "intruder_appeared": self.intruder_appeared,
            "time_in_state_s": self.time_in_state_s,
            "timeline": [
                {"t_s": round(t, 2), "old": o, "new": n, "cause": c} for t, o, n, c in self.timeline
            ],
            "commands_total": len(self.commands),
            "commands_sent": self.commands_sent,
            "commands": list(self.commands),
            "commands_out_of_bounds": len(self.out_of_bounds),
            "out_of_bounds": list(self.out_of_bounds),
            "decision_latency": self.latency,
            "detection": self.detection,
            "min_altitude_m": _r(self.min_altitude_m),
            "duration_s": round(self.duration_s, 2),
            "wall_s": round(self.wall_s, 2),
            "end_reason": self.end_reason,
            "error": self.error,
        }


def _r(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(x, nd)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nobody uses right now (the OS's choice)."""
    import socket  # noqa: PLC0415

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def mission_waypoints(
    spec: EncounterSpec, start_lat_lon: tuple[float, float]
) -> tuple[Any, ...]:
    """The mission's waypoints as LatLon, from the start position (the vehicle's)."""
    from service.vehicle.harness import ne_to_lat_lon  # noqa: PLC0415

    lat, lon = start_lat_lon
    return tuple(ne_to_lat_lon(lat, lon, n, e) for n, e in spec.mission.waypoints_ne_m)


def summarize(results: Sequence[EncounterResult]) -> dict[str, Any]:
    """The figures over a set of encounters."""
    n = len(results)
    seps = [r.min_separation_m for r in results if r.min_separation_m is not None]
    lat = [r.latency["frames"] for r in results if r.latency and r.latency.get("frames") is not None]
    lat_s = [
        r.latency["capture_to_command_s"]
        for r in results
        if r.latency and r.latency.get("capture_to_command_s") is not None
    ]

    def rate(k: int) -> float:
        return round(k / n, 4) if n else 0.0

    by_geometry: dict[str, dict[str, Any]] = {}
    for g in GEOMETRIES:
        rs = [r for r in results if r.spec.geometry == g]
        if rs:
            by_geometry[g] = {
                "n": len(rs),
                "avoided": sum(r.avoided for r in rs),
                "collided": sum(r.collided for r in rs),
                "min_separation_m": _r(min(
                    (r.min_separation_m for r in rs if r.min_separation_m is not None),
                    default=None,
                )),
            }
    return {
        "n": n,
        "mode": "avoid" if results and results[0].avoid else "no-avoid",
        "avoided_rate": rate(sum(r.avoided for r in results)),
        "collision_rate": rate(sum(r.collided for r in results)),
        "mission_completed_rate": rate(sum(r.mission_completed for r in results)),
        "commands_out_of_bounds": sum(len(r.out_of_bounds) for r in results),
        "min_separation_m": _r(min(seps) if seps else None),
        "median_min_separation_m": _r(float(np.median(seps)) if seps else None),
        "errors": sum(r.error is not None for r in results),
        "threat_detected_rate": rate(sum(bool(r.detection.get("intruder_threat")) for r in results)),
        "false_alarm_engagements": sum(r.detection.get("false_alarm_engagements", 0) for r in results),
        "decision_latency_frames_max": max(lat) if lat else None,
        "decision_latency_s_median": _r(float(np.median(lat_s)) if lat_s else None, 3),
        "by_geometry": by_geometry,
    }


def _world_time(samples: Sequence[Sample], t_mono_s: float) -> float | None:
    """World seconds at monotonic ``t_mono_s``, interpolated between samples."""
    if not samples:
        return None
    import bisect  # noqa: PLC0415

    keys = [s.t_mono_s for s in samples]
    i = bisect.bisect_left(keys, t_mono_s)
    if i <= 0:
        return samples[0].t_s - (samples[0].t_mono_s - t_mono_s)
    if i >= len(samples):
        return samples[-1].t_s + (t_mono_s - samples[-1].t_mono_s)
    a, b = samples[i - 1], samples[i]
    f = (t_mono_s - a.t_mono_s) / max(b.t_mono_s - a.t_mono_s, 1e-9)
    return a.t_s + f * (b.t_s - a.t_s)


def _compress_commands(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Consecutive setpoint refreshes of the same kind folded into one row with a count."""
    out: list[dict[str, Any]] = []
    for row in rows:
        prev = out[-1] if out else None
        if (
            prev is not None
            and row["kind"] in ("velocity_body", "velocity_ned")
            and prev["kind"] == row["kind"]
            and prev["ok"] == row["ok"]
        ):
            prev["count"] += 1
            prev["t_last_s"] = row["t_s"]
            continue
        out.append({**row, "count": 1, "t_last_s": row["t_s"]})
    return out


def _latency(service: InlineService, log: Sequence[Any]) -> dict[str, Any] | None:
    """Decision latency from the first confirmed threat (AVOID/STOP while monitoring) to the
    first command the decision core emitted for it, and to its completion in the vehicle log."""
    recs = service.records
    first = next(
        (r for r in recs if r.level >= 2 and r.state_before in ("monitor", "idle")), None
    )
    if first is None:
        return None
    cmd = next((r for r in recs if r.t_decided >= first.t_decided and r.n_commands > 0), None)
    out: dict[str, Any] = {
        "threat_frame": first.frame_id,
        "threat_on_intruder": first.on_intruder,
        "command_frame": None,
        "frames": None,
        "capture_to_command_s": None,
        "decided_to_logged_s": None,
    }
    if cmd is None:
        return out
    out["command_frame"] = cmd.frame_id
    out["frames"] = cmd.frame_id - first.frame_id
    out["capture_to_command_s"] = round(cmd.t_decided - first.t_capture, 4)
    logged = next(
        (rec for rec in log if rec.command.t_decided >= cmd.t_decided - 1e-9), None
    )
    if logged is not None:
        out["decided_to_logged_s"] = round(logged.t_s - cmd.t_decided, 4)
    return out


def _detection(
    service: InlineService, samples: Sequence[Sample], t_appear_mono: float | None
) -> dict[str, Any]:
    """How the vision pipeline saw the intruder: when a threat on it was first confirmed, at
    what range, and how many engagements false alarms started."""
    recs = service.records
    hit = next((r for r in recs if r.level >= 2 and r.on_intruder), None)
    caution = next((r for r in recs if r.level >= 1 and r.on_intruder), None)
    out: dict[str, Any] = {
        "intruder_threat": hit is not None,
        "intruder_tracked": caution is not None,
        "threat_range_m": None,
        "false_alarm_engagements": 0,
    }
    if hit is not None:
        before = [s for s in samples if s.t_mono_s <= hit.t_capture and s.intruder_ned_m]
        if before:
            s = before[-1]
            out["threat_range_m"] = round(math.dist(s.vehicle_ned_m, s.intruder_ned_m or (0, 0, 0)), 1)
    engaged = ("avoid", "hold", "operator_hold")
    out["false_alarm_engagements"] = sum(
        1
        for r in recs
        if r.state_before in ("monitor", "idle")
        and r.state_after in engaged
        and (r.on_intruder is not True or t_appear_mono is None or r.t_capture < t_appear_mono)
    )
    return out


async def run_encounter(
    spec: EncounterSpec,
    cfg: Any,
    options: RunOptions | None = None,
    *,
    world: Any = None,
) -> EncounterResult:
    """Fly one encounter closed-loop and judge it (see the module docstring).

    A simulated vehicle is started on free loopback ports unless ``options.vehicle_url`` names
    an external autopilot (PX4 SITL). The service under test connects through its MAVSDK
    adapter (active, or read-only inside a dry run when ``options.avoid`` is False); the runner
    uses that same link, as a test harness, to upload the mission, arm and take off. Any
    failure is reported in the result (``error``), never raised, except cancellation.
    """
    import asyncio  # noqa: PLC0415
    import contextlib  # noqa: PLC0415
    import time  # noqa: PLC0415

    from service.camera.synthetic import SyntheticSource  # noqa: PLC0415
    from service.sim.vehicle import SimVehicle, SimVehicleConfig  # noqa: PLC0415
    from service.vehicle.dryrun import DryRunVehicle  # noqa: PLC0415
    from service.vehicle.harness import upload_and_fly_mission, wait_until  # noqa: PLC0415
    from service.vehicle.mavsdk_adapter import HarnessOps, MavsdkVehicle  # noqa: PLC0415

    opts = options or RunOptions()
    t_wall0 = time.monotonic()
    deadline = t_wall0 + opts.timeout_s
    dec = cfg.decision
    samples: list[Sample] = []
    service: InlineService | None = None
    scene: EncounterScene | None = None
    vehicle: Any = None
    end_reason = "not started"
    error: str | None = None
    home_amsl: float | None = None
    t_start_mono = time.monotonic()
    completed = False
    try:
        async with contextlib.AsyncExitStack() as stack:
            sim = None
            if opts.vehicle_url is None:
                port = free_udp_port()
                sim = SimVehicle(
                    SimVehicleConfig(
                        bind_port=0,
                        target_port=port,
                        speedup=opts.speedup,
                        seed=opts.sim_seed,
                        # a brisk take-off: the climb is not what is being measured
                        params={"MPC_TKO_SPEED": 3.0},
                    )
                )
                sim.start()
                stack.push_async_callback(asyncio.to_thread, sim.stop)
                url = f"udpin://127.0.0.1:{port}"
            else:
                url = opts.vehicle_url
            vcfg = cfg.vehicle.model_copy(update={"url": url})
            mav = MavsdkVehicle(vcfg, read_only=not opts.avoid)
            vehicle = (
                mav
                if opts.avoid
                else DryRunVehicle(mav, setpoint_timeout_s=vcfg.setpoint_timeout_s)
            )
            end_reason = "connecting"
            await vehicle.connect()
            stack.push_async_callback(vehicle.close)
            view: Any = _TruthView(sim) if sim is not None else _TelemetryView(mav)
            await wait_until(
                "global position",
                lambda: mav.telemetry().position_lat_lon_alt is not None
                and mav.telemetry().home_lat_lon_alt is not None,
                max(1.0, deadline - time.monotonic()),
            )
            home = mav.telemetry().home_lat_lon_alt
            home_amsl = home[2] if home is not None else None
            st = view.now()
            m = spec.mission
            start_ned = (st.position_ned_m[0], st.position_ned_m[1], -m.alt_m)
            lat_lon = st.lat_lon_alt or mav.telemetry().position_lat_lon_alt
            assert lat_lon is not None
            waypoints = mission_waypoints(spec, (lat_lon[0], lat_lon[1]))
            if isinstance(view, _TelemetryView):
                n_last, e_last = m.waypoints_ne_m[-1]
                view.last_waypoint_ned = (start_ned[0] + n_last, start_ned[1] + e_last, -m.alt_m)
            end_reason = "mission upload / take-off"
            if st.in_air and st.armed:
                # an external autopilot still flying from the previous encounter
                ops = HarnessOps(mav)
                await ops.set_param_float("MPC_XY_CRUISE", m.speed_m_s)
                await ops.upload_mission([(w.lat_deg, w.lon_deg, m.alt_m) for w in waypoints])
                started = await ops.start_mission()
                if not started.ok:
                    raise RuntimeError(f"harness: mission did not start: {started.detail}")
            else:
                await upload_and_fly_mission(
                    mav,
                    waypoints,
                    m.alt_m,
                    m.speed_m_s,
                    timeout_s=max(5.0, deadline - time.monotonic()),
                )
            scene = EncounterScene(spec, view, start_ned, cfg.camera)
            source = SyntheticSource(
                cfg.camera,
                pose=scene.pose,
                intruders=scene.intruders,
                seed=(spec.seed * 7919 + spec.index) & 0xFFFFFFFF,
                world=world,
                pace=True,
            )
            service = InlineService(cfg, vehicle, source)
            t_start_mono = time.monotonic()
            t0_world = view.now().t_s
            budget_s = 2.0 * (m.length_m / m.speed_m_s) + 40.0
            async with asyncio.TaskGroup() as tg:
                task = tg.create_task(service.run(), name="service-under-test")
                end_reason, completed = await _monitor(
                    scene, view, service, task, samples, t0_world, budget_s, deadline
                )
                service.stop()
    except* Exception as group:  # noqa: BLE001 - every failure is reported in the result
        exc = group.exceptions[0]
        while isinstance(exc, ExceptionGroup):
            exc = exc.exceptions[0]
        error = f"{type(exc).__name__}: {exc}"
        if service is not None:
            service.stop()
    return _judge(
        spec, cfg, opts, samples, service, scene, vehicle, home_amsl, t_start_mono,
        completed, end_reason, error, time.monotonic() - t_wall0,
    )


async def _monitor(
    scene: EncounterScene,
    view: Any,
    service: InlineService,
    task: Any,
    samples: list[Sample],
    t0_world: float,
    budget_s: float,
    deadline: float,
) -> tuple[str, bool]:
    """Sample the vehicle and the intruder until the encounter ends; (why, mission completed)."""
    import asyncio  # noqa: PLC0415
    import time  # noqa: PLC0415

    finished_at: float | None = None
    stuck_since: float | None = None
    m = scene.spec.mission
    while True:
        st = view.now()
        if scene.trajectory is None:
            along = m.along_m(scene.start_ned_m, st.position_ned_m)
            # only while the rest of the leg leaves room for the whole approach
            room = m.leg_length_m - along - st_speed(st) * scene.spec.lead_s
            if room >= 10.0:
                scene.update(st)
        intr = scene.intruder_at(st.t_s)
        samples.append(
            Sample(
                st.t_s,
                time.monotonic(),
                st.position_ned_m,
                intr.position_ned_m if intr is not None else None,
                st.altitude_m,
                st.mode,
                st.armed,
                st.in_air,
            )
        )
        if st.mission_finished:
            finished_at = st.t_s if finished_at is None else finished_at
            if st.t_s - finished_at >= _AFTER_FINISH_S:
                return "mission completed", True
        if not (st.armed and st.in_air) and st.t_s - t0_world > 5.0:
            return "landed or disarmed", False
        if service.state.state.value in ("operator_hold", "yielded"):
            stuck_since = st.t_s if stuck_since is None else stuck_since
            if st.t_s - stuck_since >= _STUCK_S:
                return f"stuck in {service.state.state.value}", False
        else:
            stuck_since = None
        if st.t_s - t0_world > budget_s:
            return "mission time budget exceeded", False
        if time.monotonic() > deadline:
            return "wall-clock timeout", False
        if task.done():
            return "service stopped", False
        await asyncio.sleep(_SAMPLE_PERIOD_S)


def st_speed(st: VehicleState) -> float:
    return math.hypot(st.velocity_ned_m_s[0], st.velocity_ned_m_s[1])


def _judge(
    spec: EncounterSpec,
    cfg: Any,
    opts: RunOptions,
    samples: Sequence[Sample],
    service: InlineService | None,
    scene: EncounterScene | None,
    vehicle: Any,
    home_amsl: float | None,
    t_start_mono: float,
    completed: bool,
    end_reason: str,
    error: str | None,
    wall_s: float,
) -> EncounterResult:
    dec = cfg.decision
    log = tuple(vehicle.command_log) if vehicle is not None else ()
    sep = min_separation(samples)
    traj = scene.trajectory if scene is not None else None
    t0_world = samples[0].t_s if samples else 0.0
    end_world = samples[-1].t_s if samples else 0.0
    transitions: list[tuple[float, str, str, str]] = []
    if service is not None:
        for t_mono, old, new, cause in service.transitions:
            tw = _world_time(samples, t_mono)
            transitions.append(((tw if tw is not None else 0.0) - t0_world, old, new, cause))
    states = time_in_states(
        [(t, new) for t, _old, new, _c in transitions], 0.0, end_world - t0_world, "idle"
    )
    rows = []
    for rec in log:
        tw = _world_time(samples, rec.t_s)
        rows.append(
            {
                "t_s": round((tw if tw is not None else 0.0) - t0_world, 2),
                "kind": str(rec.command.kind.value),
                "args": {k: (round(v, 3) if isinstance(v, float) else v)
                         for k, v in rec.command.args.items()},
                "reason": rec.command.reason,
                "ok": rec.result.ok,
                "sent": rec.result.sent,
                "detail": rec.result.detail,
            }
        )
    oob = command_violations(log, dec, samples, home_amsl_m=home_amsl)
    appear_mono = None
    if traj is not None:
        appear = next((s for s in samples if s.intruder_ned_m is not None), None)
        appear_mono = appear.t_mono_s if appear is not None else None
    in_air = [s.altitude_m for s in samples if s.in_air and math.isfinite(s.altitude_m)]
    collision_r = VEHICLE_RADIUS_M + 0.5 * spec.size_m
    return EncounterResult(
        spec=spec,
        avoid=opts.avoid,
        intruder_appeared=traj is not None,
        min_separation_m=sep[0] if sep is not None else None,
        t_min_separation_s=(sep[1] - traj.t0_s) if sep is not None and traj is not None else None,
        nominal_miss_m=spec.miss_m,
        safety_radius_m=dec.safety_radius_m,
        collision_radius_m=collision_r,
        mission_completed=completed,
        time_in_state_s=states,
        timeline=tuple(transitions),
        commands=tuple(_compress_commands(rows)),
        out_of_bounds=tuple(oob),
        latency=_latency(service, log) if service is not None else None,
        detection=_detection(service, samples, appear_mono) if service is not None else {},
        min_altitude_m=min(in_air) if in_air else None,
        duration_s=end_world - t0_world,
        wall_s=wall_s,
        end_reason=end_reason if error is None else f"error during {end_reason}",
        error=error,
    )
