"""Closed-loop encounter runner: the service, active over MAVLink, against intruders on
collision courses; minimum separation, mission completion, commands and their bounds.

    python -m tools.encounter --n 50 --seed 1 [--no-avoid] [--json] [--vehicle URL] [--speedup X]
                              [--keep-recordings DIR]

Each encounter starts a simulated PX4 vehicle on free loopback ports (or uses the external
autopilot at ``--vehicle``, e.g. PX4 SITL), uploads a mission, arms and takes off as a test
harness, and runs the service (`service.app.App`, through its MAVSDK adapter) with a synthetic
camera rendered from the vehicle's pose; one intruder per encounter flies a randomized
geometry timed to pass inside the safety radius if nothing is done. ``--no-avoid`` runs the
same encounters with the service in dry run, to show that they are threats. Everything judged
comes from recorded data: separation from the vehicle's truth (or telemetry), commands from the
vehicle adapter's command log. See ``service.sim.encounter``. ``--keep-recordings DIR`` keeps
the service's flight recording of each encounter (detections, tracks, telemetry, state changes,
commands) in ``DIR/encounter-SEED-INDEX``, to replay what it saw and decided.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from tqdm import tqdm

from service.cli_args import positive_number, speedup, whole_number
from service.config import Config, LoggingConfig, load_config
from service.errors import ConfigError
from service.logs import configure_logging
from service.sim.encounter import (
    GEOMETRIES,
    EncounterResult,
    RunOptions,
    make_encounter,
    run_encounter,
    summarize,
)

#: The simulated vehicle's default speed-up. The whole service runs on the wall clock (camera
#: frame rate, TTC thresholds, clear/avoid timers, MAVSDK's 20 Hz setpoints), so any speed-up
#: rescales all of those in simulated time; 1 keeps the closed loop as it would fly.
DEFAULT_SPEEDUP = 1.0


def _vehicle_url(text: str) -> str:
    from service.vehicle.mavsdk_adapter import validate_url  # noqa: PLC0415 - loads MAVSDK

    try:
        return validate_url(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", type=whole_number(1), default=10, help="encounters (default 10)")
    parser.add_argument("--seed", type=int, default=1, help="encounter set (default 1)")
    parser.add_argument(
        "--start", type=whole_number(0), default=0, metavar="K", help="first encounter index"
    )
    parser.add_argument(
        "--geometry",
        choices=GEOMETRIES,
        default=None,
        help="only this geometry (default: they cycle with the encounter index)",
    )
    parser.add_argument(
        "--compact", action="store_true", help="shorter flights (as the demo and the CI test)"
    )
    parser.add_argument(
        "--no-avoid",
        action="store_true",
        help="the service in dry run (decides, sends nothing): shows the geometry is a threat",
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument(
        "--vehicle",
        type=_vehicle_url,
        default=None,
        metavar="URL",
        help="an external autopilot (e.g. udpin://127.0.0.1:14540 for PX4 SITL) instead of "
        "the simulated vehicle",
    )
    parser.add_argument(
        "--speedup",
        type=speedup,
        default=DEFAULT_SPEEDUP,
        metavar="X",
        help=f"simulated vehicle speed-up (default {DEFAULT_SPEEDUP:g}: faithful timing)",
    )
    parser.add_argument("--config", type=Path, default=None, help="configuration file (TOML)")
    parser.add_argument(
        "--out", type=Path, default=None, help="also write one JSON line per encounter here"
    )
    parser.add_argument(
        "--keep-recordings",
        type=Path,
        default=None,
        metavar="DIR",
        help="keep each encounter's flight recording in DIR/encounter-SEED-INDEX",
    )
    parser.add_argument(
        "--timeout",
        type=positive_number("number of seconds"),
        default=240.0,
        metavar="S",
        help="wall seconds per encounter (default 240)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log the service's INFO")


def _table(results: Sequence[EncounterResult], out: TextIO) -> None:
    head = (
        f"{'#':>3} {'geometry':<15} {'intruder':<17} {'miss':>5} {'min sep':>7} "
        f"{'avoid':>5} {'coll':>4} {'msn':>3} {'cmds':>5} {'oob':>3} {'lat':>4}  states"
    )
    print(head, file=out)
    print("-" * len(head), file=out)
    for r in results:
        s = r.spec
        sep = "-" if r.min_separation_m is None else f"{r.min_separation_m:.2f}"
        lat = "-" if not r.latency or r.latency["frames"] is None else str(r.latency["frames"])
        states = ", ".join(
            f"{k} {v:.1f}s" for k, v in r.time_in_state_s.items() if k not in ("idle", "monitor")
        )
        note = f"  [{r.error}]" if r.error else ""
        print(
            f"{s.index:>3} {s.geometry:<15} {s.kind + f' {s.size_m:.1f}m':<17} {s.miss_m:>5.2f} "
            f"{sep:>7} {'yes' if r.avoided else 'no':>5} {'YES' if r.collided else 'no':>4} "
            f"{'yes' if r.mission_completed else 'no':>3} {r.commands_sent:>5} "
            f"{len(r.out_of_bounds):>3} {lat:>4}  {states or '-'}{note}",
            file=out,
        )


def _print_summary(summary: dict[str, Any], out: TextIO) -> None:
    print("", file=out)
    print(
        f"{summary['n']} encounters ({summary['mode']}): "
        f"separation kept {summary['avoided_rate']:.0%}, "
        f"collisions {summary['collision_rate']:.0%}, "
        f"missions completed {summary['mission_completed_rate']:.0%}, "
        f"commands out of bounds {summary['commands_out_of_bounds']}, "
        f"closest {summary['min_separation_m']} m, errors {summary['errors']}",
        file=out,
    )
    print(
        f"intruder confirmed as a threat {summary['threat_detected_rate']:.0%} "
        f"(median range: tracked {summary['tracked_range_m_median']} m, "
        f"threat {summary['threat_range_m_median']} m); "
        f"false-alarm takeovers {summary['false_alarm_takeovers']}; "
        f"decision latency max {summary['decision_latency_frames_max']} frames, "
        f"median {summary['decision_latency_s_median']} s; "
        f"frames decided {summary['fps_median']} per second (median)",
        file=out,
    )


async def run_all(cfg: Config, args: argparse.Namespace, progress: bool) -> list[EncounterResult]:
    """Run the encounters one after the other (they share the CPU with the service)."""
    from service.sim.scene import World  # noqa: PLC0415 - building textures takes a moment

    world = World(args.seed & 0x7FFFFFFF)
    options = RunOptions(
        avoid=not args.no_avoid,
        vehicle_url=args.vehicle,
        speedup=args.speedup,
        timeout_s=args.timeout,
        sim_seed=args.seed & 0x7FFFFFFF,
        keep_recordings=None if args.keep_recordings is None else str(args.keep_recordings),
    )
    results: list[EncounterResult] = []
    out_file = args.out.open("w", encoding="utf-8") if args.out is not None else None
    bar = tqdm(total=args.n, desc="encounters", unit="enc", disable=not progress, file=sys.stderr)
    try:
        for index in range(args.start, args.start + args.n):
            spec = make_encounter(
                args.seed,
                index,
                geometry=args.geometry,
                safety_radius_m=cfg.decision.safety_radius_m,
                compact=args.compact,
            )
            result = await run_encounter(spec, cfg, options, world=world)
            results.append(result)
            if out_file is not None:
                out_file.write(json.dumps(result.as_json()) + "\n")
                out_file.flush()
            bar.update(1)
            bar.set_postfix(
                kept=f"{sum(r.avoided for r in results)}/{len(results)}",
                coll=sum(r.collided for r in results),
            )
    finally:
        bar.close()
        if out_file is not None:
            out_file.close()
    return results


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    configure_logging(
        LoggingConfig(level="info" if args.verbose else "warning", format="console"),
        stream=sys.stderr,
    )
    try:
        results = asyncio.run(run_all(cfg, args, progress=sys.stderr.isatty()))
    except KeyboardInterrupt:
        print("tools.encounter: interrupted", file=sys.stderr)
        return 130
    summary = summarize(results)
    summary["seed"] = args.seed
    summary["speedup"] = args.speedup if args.vehicle is None else None
    summary["vehicle"] = args.vehicle or "simulated"
    if args.json:
        json.dump({"summary": summary, "encounters": [r.as_json() for r in results]}, sys.stdout)
        print()
    else:
        _table(results, sys.stdout)
        _print_summary(summary, sys.stdout)
    return 1 if summary["errors"] else 0


def cli(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.encounter", description=(__doc__ or "").splitlines()[0]
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return main(args)
    except ConfigError as exc:
        print(f"tools.encounter: {exc}", file=sys.stderr)
        return 78
    except OSError as exc:
        print(f"tools.encounter: {exc}", file=sys.stderr)
        return 74


if __name__ == "__main__":
    sys.exit(cli())
