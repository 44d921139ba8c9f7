"""How far out each encounter's intruder is first tracked and first rated a threat.

    python -m tools.sighting [--n 24] [--seed 1] [--json] [--config FILE] [--workers 2]
                             [--compare]

The fast, offline companion of ``tools.encounter`` (which flies the closed loop in real time, a
minute an encounter): for each encounter of ``service.sim.encounter.make_encounter`` the camera
is rendered from the vehicle's nominal straight flight along the leg (level, the nose 3 degrees
down as in cruise; it never avoids), and the vision pipeline and the threat assessment run on
it as in the service, with the same configuration. Reported per encounter: the range at which
the intruder's track was first confirmed and first rated AVOID or STOP (0 when never, before
the nominal closest approach), the frames with a confirmed track elsewhere (false tracks) and
with a track elsewhere rated AVOID or STOP (false ratings). ``--compare`` runs it twice: as
configured, and with the appearance cue off (the paper's motion cue alone).

The range of the first rating is what the sidestep has to work with: ``tools.escape_model``
gives the separation each range buys. Deterministic: the same arguments give the same table.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.config import Config, load_config
from service.decision.geometry import CameraModel
from service.decision.threat import ThreatLevel, ThreatMemory, assess
from service.messages import Telemetry, Track
from service.sim.encounter import make_encounter
from service.sim.scene import Appearance, CameraPose, Intrinsics, World
from service.vision.pipeline import Pipeline

_PITCH_DEG = -3.0  # nose down in cruise
_STOP_M = 4.0  # follow the approach until the intruder is this close
_MARGIN_PX = 4  # a track within this of the intruder's box is the intruder's


@dataclass(frozen=True, slots=True)
class Sighting:
    index: int
    geometry: str
    kind: str
    tracked_m: float  # range when the intruder's track was first confirmed (0: never)
    rated_m: float  # range when it was first rated AVOID or STOP (0: never)
    false_track_frames: int
    false_rating_frames: int


def _near(track_box: tuple[int, int, int, int], box: tuple[int, int, int, int]) -> bool:
    tx, ty, tw, th = track_box
    x, y, w, h = box
    m = _MARGIN_PX
    return tx < x + w + m and x < tx + tw + m and ty < y + h + m and y < ty + th + m


def sighting(index: int, seed: int, cfg: Config) -> Sighting:
    """One encounter, flown straight: see the module docstring."""
    cv2.setNumThreads(1)
    spec = make_encounter(seed, index)
    mission = spec.mission
    cam = cfg.camera
    intr = Intrinsics.from_hfov(cam.width, cam.height, cam.hfov_deg)
    world, noise = World(cam.synthetic_seed), np.random.default_rng([seed, index])
    start = (0.0, 0.0, -mission.alt_m)
    traj = spec.trajectory(0.0, start)
    cn, ce = mission.leg_ne
    v = mission.speed_m_s
    velocity = (cn * v, ce * v, 0.0)
    attitude = (0.0, _PITCH_DEG, mission.heading_deg)
    model = CameraModel.from_config(cam)
    pipe, memory = Pipeline(cfg.vision, cam.fps, model), ThreatMemory()
    tracked = rated = 0.0
    false_tracks = false_ratings = 0
    for k in range(int(traj.t_cpa_s * cam.fps)):
        t = k / cam.fps
        pos = (start[0] + velocity[0] * t, start[1] + velocity[1] * t, start[2])
        intruder = traj.at(t)
        if intruder is None:
            continue
        distance = math.dist(intruder.position_ned_m, pos)
        if distance < _STOP_M:
            break
        pose = CameraPose(pos, mission.heading_deg, _PITCH_DEG, 0.0)
        frame = world.render(intr, pose, [intruder], Appearance(), noise)
        tracks = pipe.step(frame.image, k, t).tracks
        telemetry = Telemetry(t, True, True, True, True, "MISSION", pos, velocity, attitude,
                              mission.alt_m)  # fmt: skip
        assessment, memory = assess(tracks, telemetry, model, cfg.threat, memory)
        if not frame.objects:
            continue
        box = frame.objects[0].bbox_px
        reported: dict[int, Track] = {
            tr.track_id: tr
            for tr in tracks.tracks
            if tr.confirmed and tr.last_detection is not None
        }
        for tr in reported.values():
            if _near(tr.bbox_px, box):
                tracked = tracked or distance
            else:
                false_tracks += 1
        for threat in assessment.tracks:
            if threat.level < ThreatLevel.AVOID:
                continue
            track = next((tr for tr in tracks.tracks if tr.track_id == threat.track_id), None)
            if track is not None and _near(track.bbox_px, box):
                rated = rated or distance
            else:
                false_ratings += 1
    return Sighting(
        index, spec.geometry, spec.kind, round(tracked, 1), round(rated, 1), false_tracks,
        false_ratings,
    )  # fmt: skip


def _run(job: tuple[int, int, Config]) -> Sighting:
    return sighting(*job)


def run(cfg: Config, n: int, seed: int, workers: int) -> list[Sighting]:
    jobs = [(i, seed, cfg) for i in range(n)]
    if workers <= 1:
        return [_run(j) for j in jobs]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(_run, jobs))


def summary(rows: Sequence[Sighting]) -> dict[str, Any]:
    """Medians of the ranges (over all, and per geometry), the smallest, and the false frames."""

    def med(values: list[float]) -> float:
        return round(statistics.median(values), 1) if values else 0.0

    by_geometry = {
        g: {
            "n": len(sub),
            "tracked_m": med([r.tracked_m for r in sub]),
            "rated_m": med([r.rated_m for r in sub]),
        }
        for g in sorted({r.geometry for r in rows})
        for sub in [[r for r in rows if r.geometry == g]]
    }
    return {
        "n": len(rows),
        "tracked_m": med([r.tracked_m for r in rows]),
        "rated_m": med([r.rated_m for r in rows]),
        "min_rated_m": min((r.rated_m for r in rows), default=0.0),
        "never_rated": sum(r.rated_m == 0.0 for r in rows),
        "false_track_frames": sum(r.false_track_frames for r in rows),
        "false_rating_frames": sum(r.false_rating_frames for r in rows),
        "by_geometry": by_geometry,
    }


def _motion_only(cfg: Config) -> Config:
    vision = cfg.vision.model_copy(
        update={"appearance": cfg.vision.appearance.model_copy(update={"enabled": False})}
    )
    return cfg.model_copy(update={"vision": vision})


def _print(label: str, rows: Sequence[Sighting], s: dict[str, Any]) -> None:
    print(f"{label}: first confirmed / first rated AVOID or STOP, metres (0: never)")
    print(f"{'#':>3} {'geometry':<15} {'kind':<12} {'tracked':>8} {'rated':>6} {'false':>6}")
    for r in rows:
        print(
            f"{r.index:>3} {r.geometry:<15} {r.kind:<12} {r.tracked_m:>8.1f} {r.rated_m:>6.1f} "
            f"{r.false_rating_frames:>6d}"
        )
    print(
        f"median tracked {s['tracked_m']} m, rated {s['rated_m']} m; smallest rated "
        f"{s['min_rated_m']} m; never rated {s['never_rated']}; false tracks "
        f"{s['false_track_frames']} frames, false ratings {s['false_rating_frames']} frames"
    )
    for g, v in s["by_geometry"].items():
        print(f"  {g:<15} n={v['n']:<3} tracked {v['tracked_m']:>5} m  rated {v['rated_m']:>5} m")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.sighting", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--n", type=int, default=24, help="encounters (default 24)")
    parser.add_argument("--seed", type=int, default=1, help="encounter set (default 1)")
    parser.add_argument("--config", type=Path, default=None, help="configuration file (TOML)")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument(
        "--compare", action="store_true", help="also run with the appearance cue off"
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    if args.n < 1:
        print(f"--n must be at least 1, got {args.n}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 78
    runs = {"configured": cfg}
    if args.compare:
        runs["motion_only"] = _motion_only(cfg)
    out: dict[str, Any] = {}
    for label, c in runs.items():
        rows = run(c, args.n, args.seed, args.workers)
        out[label] = {"summary": summary(rows), "encounters": [asdict(r) for r in rows]}
        if not args.json:
            _print(label, rows, out[label]["summary"])
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
