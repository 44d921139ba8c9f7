"""How much separation each way of escaping opens, in the simulated vehicle's kinematics.

    python -m tools.escape_model [--json] [--ranges 10,13,16] [--latency-s 0.15]

A quick, deterministic model behind the sidestep's shape (``decision.vertical_m_s``): the vehicle
flies at ``--speed`` (4.6 m/s, the encounters' typical mission speed) when an intruder on a
collision course is first rated a threat at each of ``--ranges`` metres; after ``--latency-s``
the escape's velocity setpoint applies, followed through the simulated vehicle's own point-mass
model (``service.sim.px4.kinematics``: first-order velocity loop, horizontal and vertical
acceleration limited apart, climb and sink limits). The intruder flies straight at its
geometry's velocity. Reported: the closest approach in metres, per geometry, range and escape:

- ``fly_on``: no escape (the geometry's check: about 0 m, a collision course);
- ``hold``: stop where it is (velocity zero), what a STOP did before the sidestep took it over;
- ``away``: straight away from the object across the path
  (``service.decision.threat.escape_direction`` of its bearing at the threat: an object above
  is escaped straight down) at ``decision.max_speed_m_s``, as the sidestep was before;
- ``level``: across the path, away from the object, level, at ``decision.max_speed_m_s``;
- ``diagonal``: the sidestep as the machine makes it, across and with ``decision.vertical_m_s``
  up, or down from an object above (``service.decision.machine.sidestep_direction``).

No wall clock, no randomness: the same arguments give the same table. It is a model, not the
closed loop: ``python -m tools.encounter`` measures that.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

from service.config import DecisionConfig
from service.decision.geometry import Vec3, scale, unit
from service.decision.machine import sidestep_direction
from service.decision.threat import escape_direction
from service.sim.px4.kinematics import (
    KinematicLimits,
    KinematicState,
    VelocityCommand,
    step,
)

#: Intruder velocity in the vehicle's initial frame (north = the vehicle's heading, NED), m/s.
GEOMETRIES: dict[str, Vec3] = {
    "head_on": (-4.6, 0.0, 0.0),
    "crossing_left": (-2.1, 2.4, 0.0),  # from the left, coming across and towards us
    "crossing_right": (-2.1, -2.4, 0.0),
    "hovering": (0.0, 0.0, 0.0),
    "descending": (-3.0, 0.0, 1.5),  # from ahead and above, coming down at us
}
ESCAPES = ("fly_on", "hold", "away", "level", "diagonal")  # the keys of `escapes`, in order
DT_S = 0.01
HORIZON_S = 8.0


def closest_approach_m(
    escape_ned_m_s: Vec3 | None,
    *,
    intruder_m_s: Vec3,
    range_m: float,
    speed_m_s: float,
    latency_s: float,
    limits: KinematicLimits,
) -> float:
    """Closest approach (m) when the escape setpoint (None: fly on) applies after ``latency_s``.

    The intruder starts where, flying straight, it would meet the vehicle flying straight on:
    at ``range_m`` from it, on a collision course.
    """
    ours = (speed_m_s, 0.0, 0.0)
    start = intruder_start(intruder_m_s, range_m=range_m, speed_m_s=speed_m_s)
    state = KinematicState(velocity_ned_m_s=ours, position_ned_m=(0.0, 0.0, -20.0))
    closest = math.inf
    t = 0.0
    while t < HORIZON_S:
        wanted = ours if escape_ned_m_s is None or t < latency_s else escape_ned_m_s
        state = step(state, VelocityCommand(wanted, yaw_rad=0.0), limits, DT_S)
        t += DT_S
        p = state.position_ned_m
        obj = (
            start[0] + intruder_m_s[0] * t,
            start[1] + intruder_m_s[1] * t,
            -20.0 + start[2] + intruder_m_s[2] * t,
        )
        closest = min(closest, math.dist(p, obj))
    return closest


def intruder_start(intruder_m_s: Vec3, *, range_m: float, speed_m_s: float) -> Vec3:
    """Where the intruder is (relative to the vehicle) ``range_m`` before the two would meet."""
    ours = (speed_m_s, 0.0, 0.0)
    rel = tuple(i - o for i, o in zip(intruder_m_s, ours, strict=True))
    t_meet = range_m / math.sqrt(sum(c * c for c in rel))
    x, y, z = (o * t_meet - i * t_meet for o, i in zip(ours, intruder_m_s, strict=True))
    return (x, y, z)


def escapes(cfg: DecisionConfig, bearing: Vec3) -> dict[str, Vec3 | None]:
    """The setpoints compared for an object at ``bearing`` (heading north, flying level: body
    and NED agree), m/s."""
    away = escape_direction(bearing, (1.0, 0.0, 0.0))
    level_cfg = cfg.model_copy(update={"vertical_m_s": 0.0})
    out: dict[str, Vec3 | None] = {
        "fly_on": None,
        "hold": (0.0, 0.0, 0.0),
        "away": scale(away, cfg.max_speed_m_s),
        "level": scale(sidestep_direction(away, level_cfg), cfg.max_speed_m_s),
        "diagonal": scale(sidestep_direction(away, cfg), cfg.max_speed_m_s),
    }
    assert tuple(out) == ESCAPES
    return out


def model(
    ranges_m: Sequence[float], *, speed_m_s: float, latency_s: float, cfg: DecisionConfig
) -> dict[str, dict[str, dict[str, float]]]:
    """{geometry: {range: {escape: closest approach m}}}."""
    limits = KinematicLimits()
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name, intruder in GEOMETRIES.items():
        out[name] = {}
        for r in ranges_m:
            bearing = unit(intruder_start(intruder, range_m=r, speed_m_s=speed_m_s))
            out[name][f"{r:g}"] = {
                label: round(
                    closest_approach_m(
                        sp,
                        intruder_m_s=intruder,
                        range_m=r,
                        speed_m_s=speed_m_s,
                        latency_s=latency_s,
                        limits=limits,
                    ),
                    2,
                )
                for label, sp in escapes(cfg, bearing).items()
            }
    return out


def _ranges(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of metres: {text!r}"
        ) from None
    if not values or any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"ranges must be positive metres: {text!r}")
    return values


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.escape_model", description=__doc__.split("\n")[0]
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--ranges", type=_ranges, default=[10.0, 13.0, 16.0], help="metres, e.g. 10,13,16"
    )
    p.add_argument("--speed", type=float, default=4.6, help="the vehicle's speed, m/s")
    p.add_argument("--latency-s", type=float, default=0.15, help="threat to setpoint, seconds")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.speed < 0 or args.latency_s < 0:
        print("escape_model: --speed and --latency-s must be >= 0", file=sys.stderr)
        return 2
    cfg = DecisionConfig()
    table = model(args.ranges, speed_m_s=args.speed, latency_s=args.latency_s, cfg=cfg)
    if args.json:
        result: dict[str, Any] = {
            "speed_m_s": args.speed,
            "latency_s": args.latency_s,
            "escapes": list(ESCAPES),
            "closest_approach_m": table,
        }
        print(json.dumps(result, indent=1))
        return 0
    labels = ESCAPES
    print(f"closest approach, m (vehicle {args.speed:g} m/s, setpoint after {args.latency_s:g} s)")
    print(f"{'geometry':<16}{'range m':>8}" + "".join(f"{label:>10}" for label in labels))
    for name, rows in table.items():
        for r, row in rows.items():
            print(f"{name:<16}{r:>8}" + "".join(f"{row[label]:>10.2f}" for label in labels))
    return 0


if __name__ == "__main__":
    sys.exit(main())
