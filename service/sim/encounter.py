"""Closed-loop encounters: a mission, one intruder on a collision course, and the judging.

Geometry (pure): `make_encounter(seed, index)` draws a mission (a long straight first leg,
then a dog-leg) and an intruder (head-on, crossing from the left or right, being overtaken,
descending onto the path, or hovering in it) timed against the vehicle's *nominal*
straight-line flight along that leg, so that without avoidance the closest approach is inside
the safety radius. The intruder appears when the vehicle, flying the mission, passes
``trigger_along_m`` along the leg; `EncounterSpec.trajectory` then fixes its flight from the
vehicle's actual position and speed at that moment, and it stays in the world from then on.

Runner: `run_encounter` starts a simulated PX4 vehicle (or uses an external autopilot), flies
the mission as a test harness over the service's own MAVSDK link, and runs the service
(`service.app.App`) with a `SyntheticSource` posed from the vehicle's truth (or telemetry):
the intruder reaches the decision core only through the rendered frames and the vision
pipeline. The judge reads recorded data only: separation from 100 Hz samples of the vehicle
and the intruder, commands from the vehicle adapter's command log, transitions from the
service's flight recorder, and the per-frame threat levels re-derived from exactly the tracks
and telemetry the decide stage had (`DecisionProbe`, `replay_verdicts`).

Frames: NED metres, local to the autopilot's origin; the "path frame" of a leg is (along,
right, down) with ``along`` the leg direction.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import functools
import itertools
import math
import socket
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

from service.messages import Command, Frame, Telemetry
from service.sim.scene import CameraPose, Intruder, ObjectTruth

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

#: A descending intruder levels off this high above the ground.
INTRUDER_FLOOR_M: Final = 3.0
#: The nominal miss distance is drawn uniformly up to this fraction of the safety radius.
MAX_MISS_FRACTION: Final = 0.2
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
        return sum(math.dist(a, b) for a, b in itertools.pairwise(pts))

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

    def position(self, t_s: float) -> Vec3:
        """Where it is at ``t_s``: a straight line (a hoverer stays put, an overtaken flyer
        keeps going) that levels off ``INTRUDER_FLOOR_M`` above the ground."""
        dt = t_s - self.t0_s
        p = _add(self.position0_ned_m, _scale(self.velocity_ned_m_s, dt))
        bob = self.bob_m * math.sin(2.0 * math.pi * self.bob_hz * dt)
        return (p[0], p[1], min(p[2] - bob, -INTRUDER_FLOOR_M))

    def active(self, t_s: float) -> bool:
        """In the world from its appearance on; it never vanishes (the vehicle has to get by)."""
        return t_s >= self.t0_s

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
        for t in np.arange(0.0, 2.0 * self.lead_s + 5.0, 0.01):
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


def _collision_velocity(v_m_s: float, bearing_path: Vec3, speed_m_s: float) -> Vec3:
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
    compact: bool = False,
) -> EncounterSpec:
    """The ``index``-th encounter of the set ``seed``: geometry types cycle with the index (so
    any six consecutive encounters cover all of them), everything else is drawn at random.

    The miss distance on the nominal path is at most ``MAX_MISS_FRACTION`` of
    ``safety_radius_m``: a real threat, and often a collision. ``compact`` makes a shorter
    flight (lower, the intruder appearing closer, one short waypoint after the leg) for the demo
    and the CI test; the geometry keeps its kind.
    """
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    if safety_radius_m <= 0:
        raise ValueError(f"safety_radius_m must be > 0, got {safety_radius_m}")
    rng = np.random.default_rng([seed & 0xFFFFFFFF, index])
    geo: Geometry = geometry or GEOMETRIES[index % len(GEOMETRIES)]
    if geo not in GEOMETRIES:
        raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geo!r}")

    speed = float(rng.uniform(4.0, 6.0))
    alt = float(rng.uniform(12.0, 20.0))
    heading = float(rng.uniform(0.0, 360.0))

    kind: Literal["bird", "multicopter"] = "bird" if rng.random() < 0.45 else "multicopter"
    if geo == "hovering":
        kind = "multicopter"  # birds do not hold station in the air (a kestrel aside)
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
    if compact:
        alt = 10.0 + 0.25 * (alt - 12.0)  # 10-12 m: a short climb
        range0 *= 0.9
    lead = range0 / closing
    miss = float(rng.uniform(0.0, MAX_MISS_FRACTION)) * safety_radius_m
    miss_vec = _miss_vector(rng, rel, miss)

    end_margin = 0.7 * _END_MARGIN_M if compact else _END_MARGIN_M
    leg = _ACCEL_MARGIN_M + speed * lead + end_margin + float(rng.uniform(0.0, 10.0))
    trigger = _ACCEL_MARGIN_M
    h = math.radians(heading)
    cn, ce = math.cos(h), math.sin(h)
    turn = 1.0 if rng.random() < 0.5 else -1.0
    wp1 = (leg * cn, leg * ce)
    if compact:
        wp2 = (wp1[0] - turn * 10.0 * ce, wp1[1] + turn * 10.0 * cn)
        waypoints: tuple[tuple[float, float], ...] = ((0.0, 0.0), wp1, wp2)
    else:
        wp2 = (wp1[0] - turn * 20.0 * ce, wp1[1] + turn * 20.0 * cn)
        wp3 = (wp2[0] - 25.0 * cn, wp2[1] - 25.0 * ce)
        waypoints = ((0.0, 0.0), wp1, wp2, wp3)
    mission = MissionSpec(heading, alt, speed, waypoints)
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


def _sample_at(samples: Sequence[Sample], times: Sequence[float], t_mono_s: float) -> Sample | None:
    """The sample taken last at or before ``t_mono_s`` (the first one if none was)."""
    i = bisect.bisect_right(times, t_mono_s) - 1
    if i >= 0:
        return samples[i]
    return samples[0] if samples else None


def command_violations(
    log: Sequence[Any],
    decision: Any,
    samples: Sequence[Sample],
    *,
    home_amsl_m: float | None = None,
) -> list[dict[str, Any]]:
    """Every command in a vehicle's recorded log that breaks the configured bounds.

    ``log`` holds `service.vehicle.base.CommandRecord`s, ``decision`` is the `DecisionConfig`
    the service ran with, ``samples`` tell the vehicle's altitude and state when each command
    was decided. Checked: a setpoint faster than max_speed_m_s; a descent faster than reaches
    min_altitude_m in a second (or any descent at or below it); a GOTO below the floor; a mode
    outside allowed_modes; RTL while no RTL failsafe is configured; any command but a
    STATUSTEXT while the vehicle is not flying.
    """
    times = [s.t_mono_s for s in samples]
    out: list[dict[str, Any]] = []
    for i, rec in enumerate(log):
        cmd = rec.command
        kind = str(cmd.kind.value)
        args = cmd.args
        at = _sample_at(samples, times, cmd.t_decided if cmd.t_decided else rec.t_s)
        alt = at.altitude_m if at is not None else None
        problems: list[str] = []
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
                    floor = decision.min_altitude_m
                    problems.append(f"descends {down:.2f} m/s at {alt:.1f} m (floor {floor:g})")
        elif kind == "goto":
            if home_amsl_m is not None:
                rel = float(args["alt_amsl_m"]) - home_amsl_m
                if rel < decision.min_altitude_m - _REROUTE_TOLERANCE_M:
                    floor = decision.min_altitude_m
                    problems.append(f"goto {rel:.1f} m above home, floor {floor:g}")
        elif kind == "set_mode":
            mode = str(args.get("mode", "")).upper()
            if mode not in {m.upper() for m in decision.allowed_modes}:
                problems.append(f"set_mode {mode} not in allowed_modes")
        elif kind == "return_to_launch" and decision.rtl_on_operator_hold_s is None:
            problems.append("RTL without a configured RTL failsafe")
        if kind != "statustext" and at is not None and not (at.armed and at.in_air):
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
    for t_s, new in transitions:
        t = min(max(t_s, start_s), end_s)
        out[state] = out.get(state, 0.0) + max(0.0, t - since)
        state, since = new, t
    out[state] = out.get(state, 0.0) + max(0.0, end_s - since)
    return {k: round(v, 3) for k, v in out.items() if v > 0.0 or k == first}


# --------------------------------------------------------------------------- the scene


@dataclass(frozen=True, slots=True)
class VehicleState:
    """What the runner and the synthetic camera need of the vehicle at one instant."""

    t_s: float  # world seconds
    position_ned_m: Vec3
    attitude_deg: tuple[float, float, float]  # roll, pitch, yaw
    velocity_ned_m_s: Vec3
    altitude_m: float  # above home
    mode: str  # MAVSDK FlightMode names ("MISSION", "HOLD", "OFFBOARD", ...)
    armed: bool
    in_air: bool
    mission_finished: bool
    lat_lon_alt: tuple[float, float, float] | None


class TruthView:
    """The simulated vehicle's ground truth: exact, in simulated seconds."""

    def __init__(self, sim: Any) -> None:
        self._sim = sim

    def now(self) -> VehicleState:
        t = self._sim.truth()
        a = t.attitude
        return VehicleState(
            t_s=t.t_s,
            position_ned_m=(t.position_ned_m[0], t.position_ned_m[1], t.position_ned_m[2]),
            attitude_deg=(a.roll_deg, a.pitch_deg, a.yaw_deg),
            velocity_ned_m_s=(
                t.velocity_ned_m_s[0],
                t.velocity_ned_m_s[1],
                t.velocity_ned_m_s[2],
            ),
            altitude_m=t.relative_alt_m,
            mode=_MODE_NAMES.get(t.mode.name, t.mode.name),
            armed=t.armed,
            in_air=t.in_air,
            mission_finished=t.mission_finished,
            lat_lon_alt=(t.lat_deg, t.lon_deg, t.alt_amsl_m),
        )


#: The simulator's FlightMode names that MAVSDK spells differently.
_MODE_NAMES: Final = {"RTL": "RETURN_TO_LAUNCH", "TAKEOFF": "TAKEOFF", "READY": "READY"}


class TelemetryView:
    """An external autopilot as its telemetry shows it; world time is monotonic wall time.

    The mission counts as finished once telemetry shows the last item current, the vehicle
    within 3 m of the last waypoint and the mode no longer MISSION (PX4 loiters there).
    """

    def __init__(self, vehicle: Any, clock: Callable[[], float] = time.monotonic) -> None:
        self._vehicle = vehicle
        self._clock = clock
        self.last_waypoint_ned_m: Vec3 | None = None

    def now(self) -> VehicleState:
        tel = self._vehicle.telemetry()
        last = self.last_waypoint_ned_m
        near_end = last is not None and math.dist(tel.position_ned_m[:2], last[:2]) < 3.0
        finished = tel.mission_total > 0 and (
            tel.mission_current >= tel.mission_total
            or (
                tel.mission_current >= tel.mission_total - 1
                and near_end
                and tel.flight_mode != "MISSION"
            )
        )
        return VehicleState(
            t_s=self._clock(),
            position_ned_m=tel.position_ned_m,
            attitude_deg=tel.attitude_deg,
            velocity_ned_m_s=tel.velocity_ned_m_s,
            altitude_m=tel.altitude_rel_m,
            mode=tel.flight_mode,
            armed=tel.armed,
            in_air=tel.in_air,
            mission_finished=bool(finished),
            lat_lon_alt=tel.position_lat_lon_alt,
        )


def _rot_zyx(yaw_deg: float, pitch_deg: float, roll_deg: float) -> NDArray[np.float64]:
    """Body-to-NED rotation Rz(yaw) Ry(pitch) Rx(roll), as the renderer and PX4 use it."""
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0, 0, 1]])
    ry = np.array(
        [[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0, math.cos(p)]]
    )
    rx = np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]]
    )
    return np.asarray(rz @ ry @ rx, dtype=np.float64)


def camera_pose_from(
    position_ned_m: Vec3,
    attitude_deg: tuple[float, float, float],
    mount_pitch_deg: float = 0.0,
    mount_yaw_deg: float = 0.0,
) -> CameraPose:
    """The renderer's pose of a camera on a body at ``attitude_deg`` (roll, pitch, yaw),
    mounted turned right by ``mount_yaw_deg``, then tilted up by ``mount_pitch_deg`` (the
    decision core's `CameraModel` mount)."""
    roll, pitch, yaw = attitude_deg
    if mount_pitch_deg == 0.0 and mount_yaw_deg == 0.0:
        return CameraPose(position_ned_m, yaw, pitch, roll)
    r = _rot_zyx(yaw, pitch, roll) @ _rot_zyx(mount_yaw_deg, mount_pitch_deg, 0.0)
    c_yaw = math.degrees(math.atan2(r[1, 0], r[0, 0]))
    c_pitch = math.degrees(-math.asin(max(-1.0, min(1.0, float(r[2, 0])))))
    c_roll = math.degrees(math.atan2(r[2, 1], r[2, 2]))
    return CameraPose(position_ned_m, c_yaw, c_pitch, c_roll)


class EncounterScene:
    """What the synthetic camera renders and the judge measures: the vehicle, from a view, and
    the intruder, which appears once the vehicle flies past the leg's trigger point.

    SyntheticSource calls ``pose()`` and then ``intruders()`` for each frame (in its capture
    thread); both use one vehicle snapshot, so the intruder is drawn where it is at that
    instant, in the same world time as the vehicle.
    """

    def __init__(
        self, spec: EncounterSpec, view: TruthView | TelemetryView, start_ned_m: Vec3, camera: Any
    ) -> None:
        self.spec = spec
        self.view = view
        self.start_ned_m = start_ned_m
        self._mount = (camera.mount_pitch_deg, camera.mount_yaw_deg)
        self.trajectory: IntruderTrajectory | None = None
        self._snapshot: VehicleState | None = None

    def update(self, state: VehicleState) -> None:
        """Let the intruder appear when the vehicle, flying the mission, passes the trigger
        point with the rest of the leg long enough for the whole approach."""
        if self.trajectory is not None or state.mode != "MISSION":
            return
        m = self.spec.mission
        along = m.along_m(self.start_ned_m, state.position_ned_m)
        if along < self.spec.trigger_along_m:
            return
        cn, ce = m.leg_ne
        v_along = state.velocity_ned_m_s[0] * cn + state.velocity_ned_m_s[1] * ce
        # the vehicle's own speed, unless it is clearly not cruising yet
        speed = v_along if abs(v_along - m.speed_m_s) <= 0.25 * m.speed_m_s else m.speed_m_s
        if m.leg_length_m - along - speed * self.spec.lead_s < _MIN_LEG_LEFT_M:
            return
        self.trajectory = self.spec.trajectory(state.t_s, state.position_ned_m, speed)

    def intruder_at(self, t_s: float) -> Intruder | None:
        return self.trajectory.at(t_s) if self.trajectory is not None else None

    def pose(self) -> CameraPose:
        snap = self.view.now()
        self._snapshot = snap
        return camera_pose_from(snap.position_ned_m, snap.attitude_deg, *self._mount)

    def intruders(self, _t_s: float) -> list[Intruder]:
        snap = self._snapshot if self._snapshot is not None else self.view.now()
        intruder = self.intruder_at(snap.t_s)
        return [intruder] if intruder is not None else []


class RecordingSource:
    """A frame source that remembers each delivered frame's id and ground truth, by capture time.

    Wraps the SyntheticSource the service under test reads; the judge uses the truth to tell
    whether a threatening track was the intruder.
    """

    def __init__(self, source: Any) -> None:
        self._source = source
        self._lock = threading.Lock()
        self._frames: dict[float, tuple[int, tuple[ObjectTruth, ...]]] = {}

    def read(self) -> Frame | None:
        frame: Frame | None = self._source.read()
        if frame is not None:
            with self._lock:
                self._frames[frame.t_capture] = (frame.frame_id, tuple(self._source.last_truth))
        return frame

    def close(self) -> None:
        self._source.close()

    def describe(self) -> str:
        return f"{self._source.describe()}, encounter"

    def frame_at(self, t_capture: float) -> tuple[int, tuple[ObjectTruth, ...]] | None:
        """(frame id, truth) of the frame captured at ``t_capture``."""
        with self._lock:
            return self._frames.get(t_capture)


class _Connected:
    """A vehicle the runner has already connected (it flew the take-off over the same link):
    the service's ``connect()`` then just uses it. Everything else is the vehicle's own, and
    every distinct telemetry snapshot the service read is kept with the time it was read."""

    def __init__(self, vehicle: Any) -> None:
        self._vehicle = vehicle
        self.telemetry_log: list[tuple[float, Telemetry]] = []

    async def connect(self) -> None:
        return None

    async def close(self) -> None:
        await self._vehicle.close()

    def telemetry(self) -> Telemetry:
        tel: Telemetry = self._vehicle.telemetry()
        log = self.telemetry_log
        if not log or log[-1][1] is not tel:
            log.append((time.monotonic(), tel))
        return tel

    async def execute(self, cmd: Command) -> Any:
        return await self._vehicle.execute(cmd)

    def link_events(self) -> AsyncIterator[Any]:
        events: AsyncIterator[Any] = self._vehicle.link_events()
        return events

    @property
    def streaming(self) -> bool:
        return bool(self._vehicle.streaming)

    @property
    def command_log(self) -> Sequence[Any]:
        log: Sequence[Any] = self._vehicle.command_log
        return log


@dataclass(frozen=True, slots=True)
class Decision:
    """One frame the service's decide stage decided on, as it reported it."""

    t_decided: float  # monotonic
    t_capture: float
    state: str  # the machine's state after the step
    tracks: tuple[Any, ...]  # the frame's tracks (messages.Track)


class DecisionProbe:
    """Catches every per-frame decision of the service under test where the decide stage
    reports it: its capture-to-decision latency goes to ``Metrics``, right after the step and
    after ``ServiceStatus.on_decision`` stored the frame's tracks and the new state.

    The App takes the Metrics class as a parameter (for tests and benchmarks); the probe's
    subclass adds one line to it. Set ``status`` to the App's ``ServiceStatus`` once built.
    """

    def __init__(self) -> None:
        self.status: Any = None
        self.decisions: list[Decision] = []

    def metrics_class(self) -> type[Any]:
        from service.health import Metrics  # noqa: PLC0415

        probe = self

        class ProbedMetrics(Metrics):
            def observe_decision_latency(self, seconds: float) -> None:
                super().observe_decision_latency(seconds)
                probe.on_decision()

        return ProbedMetrics

    def on_decision(self) -> None:
        st = self.status
        if st is None or st.last_decided_capture_s is None:
            return
        self.decisions.append(
            Decision(time.monotonic(), st.last_decided_capture_s, str(st.state), tuple(st.tracks))
        )


# --------------------------------------------------------------------------- replaying decisions


@dataclass(frozen=True, slots=True)
class FrameVerdict:
    """The threat the service saw in one frame, re-derived from what its decide stage had."""

    frame_id: int
    t_capture: float
    level: int  # ThreatLevel
    track_id: int | None
    on_intruder: bool | None  # the worst track lies on the drawn intruder; None: no track
    state_before: str = "monitor"


def replay_verdicts(
    decisions: Sequence[Decision],
    telemetry_log: Sequence[tuple[float, Telemetry]],
    cfg: Any,
    frame_at: Callable[[float], tuple[int, Sequence[ObjectTruth]] | None],
) -> list[FrameVerdict]:
    """Re-run the (pure) threat assessment on exactly what the decide stage had for each frame.

    The decide stage logs transitions, not its per-frame assessments, so they are derived again:
    each frame's tracks, the telemetry the service had read last before deciding on it, and
    the potential path latched while in control, with the same memory carried from frame to
    frame. Up to the first takeover this is the service's own assessment.
    """
    from service.decision.geometry import CameraModel  # noqa: PLC0415
    from service.decision.threat import ThreatMemory, assess  # noqa: PLC0415
    from service.messages import Tracks  # noqa: PLC0415

    camera = CameraModel.from_config(cfg.camera)
    shape = (cfg.camera.height, cfg.camera.width)
    memory = ThreatMemory()
    out: list[FrameVerdict] = []
    times = [t for t, _ in telemetry_log]
    state = "idle"
    path: Vec3 | None = None
    last_path: Vec3 | None = None
    for d in decisions:
        i = bisect.bisect_right(times, d.t_decided) - 1
        tel = telemetry_log[i][1] if i >= 0 else None
        frame = frame_at(d.t_capture)
        frame_id, truth = frame if frame is not None else (-1, ())
        before = state
        if before not in _IN_CONTROL:
            path = None
        if tel is not None and tel.valid and all(math.isfinite(a) for a in tel.attitude_deg):
            tracks = Tracks(frame_id, d.t_capture, True, d.tracks, shape, True, cfg.camera.fps)
            a, memory = assess(tracks, tel, camera, cfg.threat, memory, path_ned=path)
            out.append(
                FrameVerdict(
                    frame_id, d.t_capture, int(a.level), a.track_id, _on_intruder(a, truth), before
                )
            )
            last_path = a.path_ned
        state = d.state
        if state in _IN_CONTROL and before not in _IN_CONTROL:
            path = last_path
    return out


_IN_CONTROL: Final = frozenset({"avoid", "hold", "resume", "operator_hold"})


def _on_intruder(assessment: Any, truth: Sequence[ObjectTruth]) -> bool | None:
    if assessment.track_id is None:
        return None
    track = next((t for t in assessment.tracks if t.track_id == assessment.track_id), None)
    if track is None:
        return None
    x, y = track.center_px
    m = _TRUTH_MARGIN_PX
    return any(
        o.bbox_px[0] - m <= x <= o.bbox_px[0] + o.bbox_px[2] + m
        and o.bbox_px[1] - m <= y <= o.bbox_px[1] + o.bbox_px[3] + m
        for o in truth
    )


def decision_latency(verdicts: Sequence[FrameVerdict], log: Sequence[Any]) -> dict[str, Any] | None:
    """From the first confirmed threat (a frame assessed AVOID or STOP while the machine was
    monitoring) to the first command decided on or after it, and to its entry in the vehicle's
    command log (the adapter records a command once it is carried out)."""
    first = next(
        (v for v in verdicts if v.level >= 2 and v.state_before in ("monitor", "idle")), None
    )
    if first is None:
        return None
    out: dict[str, Any] = {
        "threat_frame": first.frame_id,
        "threat_on_intruder": first.on_intruder,
        "command": None,
        "command_frame": None,
        "frames": None,
        "capture_to_command_s": None,
        "decided_to_logged_s": None,
    }
    rec = next(
        (
            r
            for r in log
            if r.command.kind.value != "statustext" and r.command.t_decided >= first.t_capture
        ),
        None,
    )
    if rec is None:
        return out
    cmd = rec.command
    out["command"] = cmd.kind.value
    out["command_frame"] = cmd.frame_id
    out["frames"] = cmd.frame_id - first.frame_id if cmd.frame_id >= 0 else None
    out["capture_to_command_s"] = round(cmd.t_decided - first.t_capture, 4)
    out["decided_to_logged_s"] = round(rec.t_s - cmd.t_decided, 4)
    return out


def _range_at(verdict: FrameVerdict | None, samples: Sequence[Sample]) -> float | None:
    """The intruder's range (m) at the last sample up to ``verdict``'s capture, if any."""
    if verdict is None:
        return None
    before = [s for s in samples if s.t_mono_s <= verdict.t_capture and s.intruder_ned_m]
    if not before:
        return None
    last = before[-1]
    assert last.intruder_ned_m is not None
    return round(math.dist(last.vehicle_ned_m, last.intruder_ned_m), 1)


def detection_summary(
    verdicts: Sequence[FrameVerdict],
    states: Sequence[dict[str, Any]],
    log: Sequence[Any],
    samples: Sequence[Sample],
) -> dict[str, Any]:
    """How the pipeline saw the intruder: whether and at what range a confirmed track on it was
    first assessed and a threat on it first rated AVOID or worse, and how many takeovers false
    alarms started."""
    hit = next((v for v in verdicts if v.level >= 2 and v.on_intruder), None)
    seen = next((v for v in verdicts if v.on_intruder), None)
    out: dict[str, Any] = {
        "intruder_tracked": seen is not None,
        "intruder_threat": hit is not None,
        "tracked_range_m": _range_at(seen, samples),
        "threat_range_m": _range_at(hit, samples),
        "false_alarm_takeovers": 0,
    }
    by_frame = {v.frame_id: v for v in verdicts}
    takeovers = false_alarms = agreed = 0
    for st in states:
        if st["old"] in ("monitor", "idle") and st["new"] in _IN_CONTROL:
            takeovers += 1
            cmd = next(
                (r.command for r in log if abs(r.command.t_decided - float(st["t"])) < 1e-6), None
            )
            verdict = by_frame.get(cmd.frame_id) if cmd is not None else None
            if verdict is not None and verdict.level >= 2:
                agreed += 1
            if verdict is None or verdict.on_intruder is not True:
                false_alarms += 1
    out["takeovers"] = takeovers
    out["false_alarm_takeovers"] = false_alarms
    # How often the replayed assessment also saw AVOID/STOP on the frame the service acted on:
    # a check of the replay (1.0 unless the decide stage changed under it).
    out["replay_agreement"] = round(agreed / takeovers, 3) if takeovers else None
    return out


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, slots=True)
class RunOptions:
    """How `run_encounter` runs one encounter."""

    avoid: bool = True  # False: the service in dry run (it decides and logs, sends nothing)
    vehicle_url: str | None = None  # None: a simulated vehicle on free loopback ports
    speedup: float = 1.0  # the simulated vehicle's (ignored for an external autopilot)
    timeout_s: float = 240.0  # wall seconds for the whole encounter
    sim_seed: int = 0
    # Keep the service's flight recording in <this>/encounter-<seed>-<index> (None: a temporary
    # directory, removed after judging): to replay what it saw and decided.
    keep_recordings: str | None = None


@dataclass(frozen=True, slots=True)
class EncounterResult:
    """Everything measured in one encounter; ``as_json()`` for reports."""

    spec: EncounterSpec
    avoid: bool
    intruder_appeared: bool
    min_separation_m: float | None
    t_min_separation_s: float | None  # world seconds after the intruder appeared
    safety_radius_m: float
    collision_radius_m: float
    mission_completed: bool
    time_in_state_s: dict[str, float]  # world seconds
    timeline: tuple[tuple[float, str, str, str], ...]  # (t from mission start, old, new, cause)
    commands: tuple[dict[str, Any], ...]  # the command log, setpoint refreshes folded
    commands_logged: int  # entries in the vehicle's command log
    commands_sent: int  # of which reached the autopilot
    out_of_bounds: tuple[dict[str, Any], ...]
    latency: dict[str, Any] | None
    detection: dict[str, Any]
    min_altitude_m: float | None
    frames: int  # frames the service decided on
    fps: float  # of those, per wall second (below the camera's rate: the CPU fell behind)
    duration_s: float  # world seconds from mission start to the end
    wall_s: float
    end_reason: str
    error: str | None = None

    @property
    def avoided(self) -> bool:
        """The separation never fell below the safety radius (in a run that did not fail)."""
        return (
            self.error is None
            and self.min_separation_m is not None
            and self.min_separation_m >= self.safety_radius_m
        )

    @property
    def collided(self) -> bool:
        return self.min_separation_m is not None and self.min_separation_m < self.collision_radius_m

    def as_json(self) -> dict[str, Any]:
        s = self.spec
        return {
            "index": s.index,
            "seed": s.seed,
            "geometry": s.geometry,
            "description": s.describe(),
            "mode": "avoid" if self.avoid else "no-avoid",
            "intruder": {
                "kind": s.kind,
                "size_m": round(s.size_m, 2),
                "speed_m_s": round(s.intruder_speed_m_s, 2),
            },
            "nominal_miss_m": round(s.miss_m, 2),
            "intruder_appeared": self.intruder_appeared,
            "min_separation_m": _r(self.min_separation_m),
            "t_min_separation_s": _r(self.t_min_separation_s),
            "safety_radius_m": self.safety_radius_m,
            "collision_radius_m": round(self.collision_radius_m, 2),
            "avoided": self.avoided,
            "collided": self.collided,
            "mission_completed": self.mission_completed,
            "time_in_state_s": self.time_in_state_s,
            "timeline": [
                {"t_s": round(t, 2), "old": o, "new": n, "cause": c} for t, o, n, c in self.timeline
            ],
            "commands_logged": self.commands_logged,
            "commands_sent": self.commands_sent,
            "commands": list(self.commands),
            "commands_out_of_bounds": len(self.out_of_bounds),
            "out_of_bounds": list(self.out_of_bounds),
            "decision_latency": self.latency,
            "detection": self.detection,
            "min_altitude_m": _r(self.min_altitude_m),
            "frames": self.frames,
            "fps": round(self.fps, 1),
            "duration_s": round(self.duration_s, 2),
            "wall_s": round(self.wall_s, 2),
            "end_reason": self.end_reason,
            "error": self.error,
        }


def _r(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(x, nd)


def summarize(results: Sequence[EncounterResult]) -> dict[str, Any]:
    """The figures over a set of encounters (rates are fractions of all encounters)."""
    n = len(results)
    seps = [r.min_separation_m for r in results if r.min_separation_m is not None]
    lat_frames = [
        r.latency["frames"] for r in results if r.latency and r.latency["frames"] is not None
    ]
    lat_s = [
        r.latency["capture_to_command_s"]
        for r in results
        if r.latency and r.latency["capture_to_command_s"] is not None
    ]

    def rate(k: int) -> float:
        return round(k / n, 4) if n else 0.0

    def median_range(key: str) -> float | None:
        ranges = [r.detection[key] for r in results if r.detection.get(key) is not None]
        return _r(float(np.median(ranges)) if ranges else None, 1)

    by_geometry: dict[str, dict[str, Any]] = {}
    for g in GEOMETRIES:
        rs = [r for r in results if r.spec.geometry == g]
        if rs:
            gs = [r.min_separation_m for r in rs if r.min_separation_m is not None]
            by_geometry[g] = {
                "n": len(rs),
                "avoided": sum(r.avoided for r in rs),
                "collided": sum(r.collided for r in rs),
                "threat_detected": sum(bool(r.detection.get("intruder_threat")) for r in rs),
                "min_separation_m": _r(min(gs) if gs else None),
            }
    return {
        "n": n,
        "mode": ("avoid" if results[0].avoid else "no-avoid") if results else None,
        "avoided_rate": rate(sum(r.avoided for r in results)),
        "collision_rate": rate(sum(r.collided for r in results)),
        "mission_completed_rate": rate(sum(r.mission_completed for r in results)),
        "commands_out_of_bounds": sum(len(r.out_of_bounds) for r in results),
        "min_separation_m": _r(min(seps) if seps else None),
        "median_min_separation_m": _r(float(np.median(seps)) if seps else None),
        "errors": sum(r.error is not None for r in results),
        "threat_detected_rate": rate(
            sum(bool(r.detection.get("intruder_threat")) for r in results)
        ),
        "tracked_range_m_median": median_range("tracked_range_m"),
        "threat_range_m_median": median_range("threat_range_m"),
        "false_alarm_takeovers": sum(
            int(r.detection.get("false_alarm_takeovers", 0)) for r in results
        ),
        "decision_latency_frames_max": max(lat_frames) if lat_frames else None,
        "fps_median": _r(float(np.median([r.fps for r in results])) if results else None, 1),
        "decision_latency_s_median": _r(float(np.median(lat_s)) if lat_s else None, 3),
        "by_geometry": by_geometry,
    }


# --------------------------------------------------------------------------- the runner

_SAMPLE_PERIOD_S: Final = 0.01  # wall seconds between samples of the vehicle and intruder
_AFTER_FINISH_S: Final = 1.0  # world seconds sampled on after the mission finished
_STUCK_S: Final = 8.0  # world seconds in operator_hold / yielded before giving up
_MIN_LEG_LEFT_M: Final = 10.0  # the intruder appears only with this much leg beyond the pass
_TRUTH_MARGIN_PX: Final = 16.0  # a track this close to the intruder's drawn box is on it
_SERVICE_STOP_S: Final = 10.0  # for the service to shut down once asked


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nobody uses right now (the OS's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def service_config(cfg: Any, *, url: str, recording_dir: str) -> Any:
    """``cfg`` as the service under test runs it: the vehicle at ``url``, the health endpoint
    on a free port, the flight recorder on (the judge reads it) without video."""
    data = cfg.model_dump()
    data["vehicle"] = {**data["vehicle"], "url": url}
    data["health"] = {**data["health"], "port": 0}
    data["recorder"] = {
        **data["recorder"],
        "enabled": True,
        "directory": recording_dir,
        "video": False,
        "max_bytes": max(int(data["recorder"]["max_bytes"]), 200_000_000),
    }
    return type(cfg).model_validate(data)


async def run_encounter(
    spec: EncounterSpec,
    cfg: Any,
    options: RunOptions | None = None,
    *,
    world: Any = None,
) -> EncounterResult:
    """Fly one encounter closed-loop, with the service (`service.app.App`) in the loop, and
    judge it.

    A simulated vehicle starts on free loopback ports unless ``options.vehicle_url`` names an
    external autopilot (PX4 SITL). The runner connects the service's MAVSDK adapter (active, or
    read-only behind the dry run when ``options.avoid`` is False) and, as the test harness,
    uploads the mission, arms and takes off over that same link; then it starts the service
    with a synthetic camera posed from the vehicle's truth (or telemetry) and samples the
    separation until the mission ends. Failures are reported in the result (``error``).
    """
    from service.recorder import read_records  # noqa: PLC0415 - see _Run.fly

    run = _Run(spec, cfg, options or RunOptions(), world)
    with _recording_dir(run.opts.keep_recordings, spec) as recording_dir:
        try:
            await run.fly(recording_dir)
        except Exception as exc:  # every failure is reported in the result
            run.error = f"{run.stage}: {_describe(exc)}"
        with contextlib.suppress(Exception):
            run.records = list(read_records(recording_dir))
    return run.judge()


@contextlib.contextmanager
def _recording_dir(keep: str | None, spec: EncounterSpec) -> Iterator[str]:
    """Where the service records this encounter: a temporary directory, or ``keep``'s
    ``encounter-<seed>-<index>`` (emptied of an earlier run's recording first, which would
    otherwise be read as part of this one)."""
    if keep is None:
        with tempfile.TemporaryDirectory(prefix="sidestep-encounter-") as tmp:
            yield tmp
        return
    from service.recorder import recording_files  # noqa: PLC0415 - see _Run.fly

    path = Path(keep) / f"encounter-{spec.seed}-{spec.index}"
    path.mkdir(parents=True, exist_ok=True)
    for old in recording_files(path):
        old.unlink()
    yield str(path)


class _Run:
    """One encounter being flown: what it started and what it measured."""

    def __init__(self, spec: EncounterSpec, cfg: Any, opts: RunOptions, world: Any) -> None:
        self.spec = spec
        self.cfg = cfg
        self.opts = opts
        self.world = world
        self.t_wall0 = time.monotonic()
        self.deadline = self.t_wall0 + opts.timeout_s
        self.samples: list[Sample] = []
        self.records: list[dict[str, Any]] = []
        self.scene: EncounterScene | None = None
        self.source: RecordingSource | None = None
        self.connected: _Connected | None = None
        self.probe = DecisionProbe()
        self.vehicle: Any = None
        self.home_amsl: float | None = None
        self.stage = "starting the vehicle"
        self.end_reason = ""
        self.completed = False
        self.error: str | None = None

    async def fly(self, recording_dir: str) -> None:
        # The service's modules load here, not at import: the geometry and the judge are pure
        # and their tests should not pay for MAVSDK and aiohttp.
        from service.app import App  # noqa: PLC0415
        from service.camera.synthetic import SyntheticSource  # noqa: PLC0415
        from service.vehicle.dryrun import DryRunVehicle  # noqa: PLC0415
        from service.vehicle.mavsdk_adapter import MavsdkVehicle  # noqa: PLC0415
        from service.vision.kernels import warm_up  # noqa: PLC0415

        opts, spec = self.opts, self.spec
        # The vision kernels compile on the first run after an install (seconds, longer on a
        # busy machine): before the vehicle takes off, not while the intruder closes in.
        self.stage = "compiling the vision kernels"
        await asyncio.to_thread(warm_up)
        self.stage = "starting the vehicle"
        async with contextlib.AsyncExitStack() as stack:
            sim, url = self._start_sim(stack)
            run_cfg = service_config(self.cfg, url=url, recording_dir=recording_dir)
            mav = MavsdkVehicle(run_cfg.vehicle, read_only=not opts.avoid)
            self.vehicle = (
                mav
                if opts.avoid
                else DryRunVehicle(mav, setpoint_timeout_s=run_cfg.vehicle.setpoint_timeout_s)
            )
            self.stage = "connecting"
            await self.vehicle.connect()
            stack.push_async_callback(self.vehicle.close)
            view: TruthView | TelemetryView = (
                TruthView(sim) if sim is not None else TelemetryView(mav)
            )
            start_ned = await self._take_off(mav, view)
            self.scene = scene = EncounterScene(spec, view, start_ned, run_cfg.camera)
            # In a thread: a render process starts a Python and takes the world's textures.
            camera = await asyncio.to_thread(
                functools.partial(
                    SyntheticSource,
                    run_cfg.camera,
                    pose=scene.pose,
                    intruders=scene.intruders,
                    seed=(spec.seed * 7919 + spec.index) & 0x7FFFFFFF,
                    world=self.world,
                    pace=True,
                    process=run_cfg.camera.synthetic_process,
                )
            )
            stack.push_async_callback(asyncio.to_thread, camera.close)  # twice is harmless
            self.source = source = RecordingSource(camera)
            self.connected = _Connected(self.vehicle)
            app = App(
                run_cfg,
                dry_run=not opts.avoid,
                camera=lambda _cfg, _on_event, _telemetry: source,
                vehicle=self.connected,
                metrics_class=self.probe.metrics_class(),
                handle_signals=False,
            )
            self.probe.status = app.status
            self.stage = "flying the encounter"
            m = spec.mission
            service = asyncio.create_task(app.run(), name="service-under-test")
            try:
                self.end_reason, self.completed = await _monitor(
                    scene,
                    view,
                    app,
                    service,
                    self.samples,
                    t0_world=view.now().t_s,
                    budget_s=2.0 * m.length_m / m.speed_m_s + 40.0,
                    deadline=self.deadline,
                )
            finally:
                app.request_stop("encounter over")
                async with asyncio.timeout(_SERVICE_STOP_S):
                    exit_code = await service
            _check_exit(exit_code, app.stop_reason)

    def _start_sim(self, stack: contextlib.AsyncExitStack) -> tuple[Any, str]:
        """The simulated vehicle (None for an external autopilot) and the url to reach it."""
        from service.sim.vehicle import (  # noqa: PLC0415
            OffboardLossAction,
            SimVehicle,
            SimVehicleConfig,
        )

        if self.opts.vehicle_url is not None:
            return None, self.opts.vehicle_url
        port = free_udp_port()
        sim = SimVehicle(
            SimVehicleConfig(
                bind_port=0,
                target_port=port,
                speedup=self.opts.speedup,
                seed=self.opts.sim_seed,
                # what the adapter asks for (COM_OBL_RC_ACT=5)
                offboard_loss_action=OffboardLossAction.HOLD,
                # a brisk climb: the take-off is not what is measured
                params={"MPC_TKO_SPEED": 3.0},
            )
        )
        sim.start()
        stack.push_async_callback(asyncio.to_thread, sim.stop)
        return sim, f"udpin://127.0.0.1:{port}"

    async def _take_off(self, mav: Any, view: TruthView | TelemetryView) -> Vec3:
        """As the test harness: upload the mission, arm, take off and start it; returns where
        the encounter leg starts (NED)."""
        from service.vehicle.harness import (  # noqa: PLC0415
            ne_to_lat_lon,
            upload_and_fly_mission,
            wait_until,
        )
        from service.vehicle.mavsdk_adapter import HarnessOps  # noqa: PLC0415

        await wait_until(
            "global position and home",
            lambda: (
                mav.telemetry().position_lat_lon_alt is not None
                and mav.telemetry().home_lat_lon_alt is not None
            ),
            max(1.0, self.deadline - time.monotonic()),
        )
        home = mav.telemetry().home_lat_lon_alt
        self.home_amsl = home[2] if home is not None else None
        here = view.now()
        m = self.spec.mission
        start_ned = (here.position_ned_m[0], here.position_ned_m[1], -m.alt_m)
        lat_lon = here.lat_lon_alt or mav.telemetry().position_lat_lon_alt
        if lat_lon is None:
            raise RuntimeError("no global position to plan the mission from")
        waypoints = [ne_to_lat_lon(lat_lon[0], lat_lon[1], n, e) for n, e in m.waypoints_ne_m]
        if isinstance(view, TelemetryView):
            n_last, e_last = m.waypoints_ne_m[-1]
            view.last_waypoint_ned_m = (start_ned[0] + n_last, start_ned[1] + e_last, -m.alt_m)
        self.stage = "mission upload and take-off"
        if here.in_air and here.armed:
            # an external autopilot still in the air from the previous encounter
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
                timeout_s=max(5.0, self.deadline - time.monotonic()),
            )
        return start_ned

    def judge(self) -> EncounterResult:
        verdicts = (
            replay_verdicts(
                self.probe.decisions, self.connected.telemetry_log, self.cfg, self.source.frame_at
            )
            if self.source is not None and self.connected is not None
            else []
        )
        return _judge(
            self,
            verdicts,
            end_reason=self.end_reason or f"error while {self.stage}",
            wall_s=time.monotonic() - self.t_wall0,
        )


def _check_exit(exit_code: int, reason: str | None) -> None:
    if exit_code != 0:
        raise RuntimeError(f"the service exited {exit_code} ({reason or 'no reason'})")


def _describe(exc: BaseException) -> str:
    if isinstance(exc, BaseExceptionGroup):
        return "; ".join(_describe(e) for e in exc.exceptions)
    return f"{type(exc).__name__}: {exc}"


async def _monitor(
    scene: EncounterScene,
    view: TruthView | TelemetryView,
    app: Any,
    service: asyncio.Task[int],
    samples: list[Sample],
    *,
    t0_world: float,
    budget_s: float,
    deadline: float,
) -> tuple[str, bool]:
    """Sample the vehicle and the intruder until the encounter ends: (why, mission completed)."""
    finished_at: float | None = None
    stuck_since: float | None = None
    while True:
        st = view.now()
        scene.update(st)
        intruder = scene.intruder_at(st.t_s)
        samples.append(
            Sample(
                st.t_s,
                time.monotonic(),
                st.position_ned_m,
                intruder.position_ned_m if intruder is not None else None,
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
        if app.status.state in ("operator_hold", "yielded"):
            stuck_since = st.t_s if stuck_since is None else stuck_since
            if st.t_s - stuck_since >= _STUCK_S:
                return f"service stuck in {app.status.state}", False
        else:
            stuck_since = None
        if st.t_s - t0_world > budget_s:
            return "mission time budget exceeded", False
        if time.monotonic() > deadline:
            return "wall-clock timeout", False
        if service.done():
            return "service stopped", False
        await asyncio.sleep(_SAMPLE_PERIOD_S)


def _world_time(samples: Sequence[Sample], t_mono_s: float) -> float:
    """World seconds at monotonic ``t_mono_s``, interpolated between samples."""
    if not samples:
        return t_mono_s
    keys = [s.t_mono_s for s in samples]
    i = bisect.bisect_left(keys, t_mono_s)
    if i <= 0:
        return samples[0].t_s - (samples[0].t_mono_s - t_mono_s)
    if i >= len(samples):
        return samples[-1].t_s + (t_mono_s - samples[-1].t_mono_s)
    a, b = samples[i - 1], samples[i]
    f = (t_mono_s - a.t_mono_s) / max(b.t_mono_s - a.t_mono_s, 1e-9)
    return a.t_s + f * (b.t_s - a.t_s)


def _command_rows(log: Sequence[Any], samples: Sequence[Sample], t0: float) -> list[dict[str, Any]]:
    """The command log as rows, consecutive setpoint refreshes folded into one with a count."""
    out: list[dict[str, Any]] = []
    for rec in log:
        cmd, res = rec.command, rec.result
        t = round(_world_time(samples, cmd.t_decided or rec.t_s) - t0, 2)
        kind = str(cmd.kind.value)
        prev = out[-1] if out else None
        if (
            prev is not None
            and kind in ("velocity_body", "velocity_ned")
            and prev["kind"] == kind
            and prev["ok"] == res.ok
        ):
            prev["count"] += 1
            prev["t_last_s"] = t
            continue
        out.append(
            {
                "t_s": t,
                "kind": kind,
                "args": {
                    k: round(v, 3) if isinstance(v, float) else v for k, v in cmd.args.items()
                },
                "reason": cmd.reason,
                "ok": res.ok,
                "sent": res.sent,
                "detail": res.detail,
                "count": 1,
                "t_last_s": t,
            }
        )
    return out


def _judge(
    run: _Run, verdicts: Sequence[FrameVerdict], *, end_reason: str, wall_s: float
) -> EncounterResult:
    spec, cfg, opts, samples, records = run.spec, run.cfg, run.opts, run.samples, run.records
    scene, vehicle, home_amsl = run.scene, run.vehicle, run.home_amsl
    completed, error = run.completed, run.error
    dec = cfg.decision
    log = tuple(vehicle.command_log) if vehicle is not None else ()
    traj = scene.trajectory if scene is not None else None
    sep = min_separation(samples)
    t0 = samples[0].t_s if samples else 0.0
    t_end = samples[-1].t_s if samples else 0.0
    states = [r for r in records if r.get("type") == "state"]
    timeline = tuple(
        (
            round(_world_time(samples, float(r["t"])) - t0, 3),
            str(r["old"]),
            str(r["new"]),
            str(r["cause"]),
        )
        for r in states
    )
    in_air = [s.altitude_m for s in samples if s.in_air and math.isfinite(s.altitude_m)]
    frames = len(verdicts)
    flight_wall_s = samples[-1].t_mono_s - samples[0].t_mono_s if samples else 0.0
    return EncounterResult(
        spec=spec,
        avoid=opts.avoid,
        intruder_appeared=traj is not None,
        min_separation_m=sep[0] if sep is not None else None,
        t_min_separation_s=sep[1] - traj.t0_s if sep is not None and traj is not None else None,
        safety_radius_m=dec.safety_radius_m,
        collision_radius_m=VEHICLE_RADIUS_M + 0.5 * spec.size_m,
        mission_completed=completed,
        time_in_state_s=time_in_states(
            [(t, new) for t, _old, new, _cause in timeline], 0.0, t_end - t0, "idle"
        ),
        timeline=timeline,
        commands=tuple(_command_rows(log, samples, t0)),
        commands_logged=len(log),
        commands_sent=sum(1 for r in log if r.result.sent),
        out_of_bounds=tuple(command_violations(log, dec, samples, home_amsl_m=home_amsl)),
        latency=decision_latency(verdicts, log),
        detection=detection_summary(verdicts, states, log, samples),
        min_altitude_m=min(in_air) if in_air else None,
        frames=frames,
        fps=frames / flight_wall_s if flight_wall_s > 0 else 0.0,
        duration_s=t_end - t0,
        wall_s=wall_s,
        end_reason=end_reason,
        error=error,
    )
