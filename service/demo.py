"""``sidestep demo``: one closed-loop encounter end to end, and what came of it.

A simulated PX4 vehicle on free loopback ports flies a short mission (the demo uploads it, arms
and takes off, as a test harness would); the service runs active against it over MAVLink with a
synthetic forward camera rendered from the vehicle's pose; one intruder flies a course that
would hit the vehicle if nothing were done. The summary says what happened, shows the state
timeline and the commands from the vehicle adapter's log, the closest approach and whether the
mission completed. Takes about a minute.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import TextIO

from service.cli_args import speedup, whole_number
from service.config import Config, LoggingConfig, load_config
from service.logs import configure_logging
from service.sim.encounter import (
    GEOMETRIES,
    EncounterResult,
    EncounterSpec,
    RunOptions,
    make_encounter,
    run_encounter,
)

# A 1.2 m drone descending into the path on a short mission: the encounter the service handles
# best today (tests/sim/test_encounter.py flies the same one).
DEFAULT_SEED = 1
DEFAULT_INDEX = 4
DEFAULT_GEOMETRY = "descending"
_TIMEOUT_S = 150.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--geometry",
        choices=GEOMETRIES,
        default=DEFAULT_GEOMETRY,
        help=f"the intruder's course (default {DEFAULT_GEOMETRY})",
    )
    parser.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, help=f"encounter seed (default {DEFAULT_SEED})"
    )
    parser.add_argument(
        "--index",
        type=whole_number(0),
        default=DEFAULT_INDEX,
        help=f"encounter index within the seed (default {DEFAULT_INDEX})",
    )
    parser.add_argument(
        "--no-avoid", action="store_true", help="the service in dry run: watch it not act"
    )
    parser.add_argument(
        "--speedup",
        type=speedup,
        default=1.0,
        metavar="X",
        help="simulated vehicle speed-up (default 1: the service's timing as in flight)",
    )
    parser.add_argument("--config", type=Path, default=None, help="configuration file (TOML)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("-v", "--verbose", action="store_true", help="show the service's log")


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    configure_logging(
        LoggingConfig(level="info" if args.verbose else "error", format="console"),
        stream=sys.stderr,
    )
    spec = make_encounter(
        args.seed,
        args.index,
        geometry=args.geometry,
        safety_radius_m=cfg.decision.safety_radius_m,
        compact=True,
    )
    out = sys.stdout
    if not args.json:
        _intro(spec, cfg, args, out)
    result = asyncio.run(_run(spec, cfg, args))
    if args.json:
        json.dump(result.as_json(), out)
        print(file=out)
    else:
        _summary(result, out)
    if result.error is not None:
        print(f"sidestep demo: error: {result.error}", file=sys.stderr)
        return 1
    return 0


async def _run(spec: EncounterSpec, cfg: Config, args: argparse.Namespace) -> EncounterResult:
    from service.sim.scene import World  # noqa: PLC0415 - its textures take a moment to build

    world = await asyncio.to_thread(World, args.seed & 0x7FFFFFFF)
    options = RunOptions(avoid=not args.no_avoid, speedup=args.speedup, timeout_s=_TIMEOUT_S)
    return await run_encounter(spec, cfg, options, world=world)


def _intro(spec: EncounterSpec, cfg: Config, args: argparse.Namespace, out: TextIO) -> None:
    m = spec.mission
    mode = "in dry run (it decides, sends nothing)" if args.no_avoid else "active"
    print("sidestep demo: one closed-loop encounter", file=out)
    print(
        f"  vehicle   simulated PX4 over MAVLink/UDP (speed-up x{args.speedup:g}); "
        f"the service {mode}, synthetic camera",
        file=out,
    )
    print(
        f"  mission   {len(m.waypoints_ne_m)} waypoints at {m.alt_m:.0f} m, {m.speed_m_s:.1f} m/s, "
        f"a {m.leg_length_m:.0f} m first leg heading {m.heading_deg:.0f} deg",
        file=out,
    )
    print(
        f"  intruder  {spec.describe().split('; vehicle')[0]}",
        file=out,
    )
    print(
        f"            without avoidance it would pass {spec.miss_m:.1f} m from the vehicle "
        f"(safety radius {cfg.decision.safety_radius_m:g} m)",
        file=out,
    )
    print("  flying ...", file=out, flush=True)


def _summary(r: EncounterResult, out: TextIO) -> None:
    print("", file=out)
    print("What happened", file=out)
    for line in _story(r):
        print(f"  {line}", file=out)
    print("", file=out)
    print("State timeline (simulated seconds from mission start)", file=out)
    if not r.timeline:
        print("  (no transitions)", file=out)
    for t, old, new, cause in r.timeline:
        print(f"  {t:6.1f} s  {old:>13} -> {new:<13} {cause}", file=out)
    spent = ", ".join(f"{k} {v:.1f} s" for k, v in r.time_in_state_s.items())
    print(f"  time in state: {spent or '-'}", file=out)
    print("", file=out)
    print("Commands (the vehicle adapter's log)", file=out)
    if not r.commands:
        print("  (none)", file=out)
    for c in r.commands:
        times = f" x{c['count']} until {c['t_last_s']:.1f} s" if c["count"] > 1 else ""
        status = ("ok" if c["ok"] else "FAILED") + (", sent" if c["sent"] else ", not sent")
        args = " ".join(f"{k}={v}" for k, v in c["args"].items() if k != "severity")
        print(f"  {c['t_s']:6.1f} s  {c['kind']:<15} {status:<14} {args}{times}", file=out)
        if c["reason"]:
            print(f"            because {c['reason']}", file=out)
    print("", file=out)
    print("Result", file=out)
    sep = "-" if r.min_separation_m is None else f"{r.min_separation_m:.2f} m"
    verdict = (
        "separation kept"
        if r.avoided
        else ("COLLISION" if r.collided else "inside the safety radius")
    )
    print(
        f"  minimum separation  {sep} (safety radius {r.safety_radius_m:g} m): {verdict}",
        file=out,
    )
    print(
        f"  mission completed   {'yes' if r.mission_completed else 'no'} ({r.end_reason})", file=out
    )
    print(
        f"  commands            {r.commands_logged} logged, {r.commands_sent} sent to the "
        f"autopilot, {len(r.out_of_bounds)} out of bounds",
        file=out,
    )
    for v in r.out_of_bounds:
        print(f"    out of bounds: {v['kind']}: {'; '.join(v['problems'])}", file=out)
    lat = r.latency
    if lat is not None and lat["frames"] is not None:
        print(
            f"  decision latency    {lat['frames']} frame(s) from the confirmed threat to "
            f"{lat['command']} ({lat['capture_to_command_s'] * 1000:.0f} ms from capture)",
            file=out,
        )
    print(f"  wall time           {r.wall_s:.0f} s", file=out)


def _story(r: EncounterResult) -> list[str]:
    lines: list[str] = []
    if r.error is not None:
        lines.append(f"The run failed: {r.error}.")
    if not r.intruder_appeared:
        lines.append("The intruder never appeared (the vehicle did not fly the leg as planned).")
        return lines
    d = r.detection
    if d.get("intruder_threat"):
        rng = d.get("threat_range_m")
        at = f" at {rng:.0f} m" if isinstance(rng, int | float) else ""
        lines.append(f"The vision pipeline found the intruder and confirmed it as a threat{at}.")
    elif d.get("intruder_tracked"):
        lines.append("The vision pipeline tracked the intruder but never judged it a threat.")
    else:
        lines.append("The vision pipeline never tracked the intruder.")
    takeovers = [(t, new, cause) for t, old, new, cause in r.timeline if old == "monitor"]
    for t, new, cause in takeovers:
        lines.append(f"At {t:.1f} s the service took control: {new} ({cause}).")
    if not takeovers:
        lines.append("The service never took control.")
    if r.min_separation_m is not None:
        lines.append(
            f"Closest approach {r.min_separation_m:.2f} m, "
            f"{r.t_min_separation_s or 0.0:.1f} s after the intruder appeared."
        )
    if d.get("false_alarm_takeovers"):
        lines.append(f"False alarms made it take control {d['false_alarm_takeovers']} time(s).")
    lines.append(
        "The mission completed."
        if r.mission_completed
        else f"The mission did not complete ({r.end_reason})."
    )
    return lines
