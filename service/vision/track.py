"""Tracking detections over frames: gating on predicted position, m-of-n confirmation, looming.

The tracker is a pure function of its previous state and this frame's detections; state is a
frozen dataclass. Tracks are confirmed after ``confirm_hits`` detections within the last
``confirm_window`` frames and end after ``max_misses`` consecutive misses. The growth rate of a
track's size (looming) gives a time to contact where it is measurable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from service.config import TrackConfig
from service.messages import Detection, Track

_MIN_GROWTH_PER_FRAME = 0.002  # below this, size change is noise: no time to contact


@dataclass(frozen=True, slots=True)
class _TrackState:
    track_id: int
    center: tuple[float, float]
    velocity: tuple[float, float]  # image-plane px/frame
    size_px: float
    bbox: tuple[int, int, int, int]
    history: int  # bit i set: detected i frames ago
    confirmed: bool
    age: int
    hits: int
    misses: int
    growth: float
    last: Detection | None


@dataclass(frozen=True, slots=True)
class TrackerState:
    tracks: tuple[_TrackState, ...] = ()
    next_id: int = 1


def _size(det: Detection) -> float:
    return math.sqrt(max(det.bbox_px[2] * det.bbox_px[3], 1))


def _public(t: _TrackState, fps: float) -> Track:
    ttc = None
    if t.growth > _MIN_GROWTH_PER_FRAME:
        ttc = 1.0 / (t.growth * fps)
    return Track(
        track_id=t.track_id,
        bbox_px=t.bbox,
        center_px=t.center,
        velocity_px_per_frame=t.velocity,
        confirmed=t.confirmed,
        age_frames=t.age,
        hits=t.hits,
        misses=t.misses,
        growth_per_frame=t.growth,
        time_to_contact_s=ttc,
        last_detection=t.last,
    )


def update(
    state: TrackerState,
    detections: tuple[Detection, ...],
    cfg: TrackConfig,
    *,
    fps: float = 30.0,
) -> tuple[TrackerState, tuple[Track, ...]]:
    """Associate this frame's detections with the tracks; returns the new state and tracks."""
    window_mask = (1 << cfg.confirm_window) - 1
    # Greedy nearest-first association inside each track's gate around its predicted centre.
    pairs = []
    for ti, t in enumerate(state.tracks):
        px, py = t.center[0] + t.velocity[0], t.center[1] + t.velocity[1]
        gate = cfg.gate_px + 0.5 * t.size_px
        for di, d in enumerate(detections):
            dist = math.hypot(d.center_px[0] - px, d.center_px[1] - py)
            if dist <= gate:
                pairs.append((dist, ti, di))
    pairs.sort()
    used_t: set[int] = set()
    used_d: set[int] = set()
    matched: dict[int, int] = {}
    for _, ti, di in pairs:
        if ti in used_t or di in used_d:
            continue
        used_t.add(ti)
        used_d.add(di)
        matched[ti] = di

    out: list[_TrackState] = []
    for ti, t in enumerate(state.tracks):
        if ti in matched:
            d = detections[matched[ti]]
            size = _size(d)
            vx = d.center_px[0] - t.center[0]
            vy = d.center_px[1] - t.center[1]
            a = cfg.growth_alpha
            growth = (1 - a) * t.growth + a * (math.log(size / t.size_px) if t.size_px else 0.0)
            history = ((t.history << 1) | 1) & window_mask
            hits_in_window = bin(history).count("1")
            out.append(
                replace(
                    t,
                    center=d.center_px,
                    velocity=((1 - a) * t.velocity[0] + a * vx, (1 - a) * t.velocity[1] + a * vy),
                    size_px=size,
                    bbox=d.bbox_px,
                    history=history,
                    confirmed=t.confirmed or hits_in_window >= cfg.confirm_hits,
                    age=t.age + 1,
                    hits=t.hits + 1,
                    misses=0,
                    growth=growth,
                    last=d,
                )
            )
        else:
            if t.misses + 1 > cfg.max_misses or not (t.confirmed or t.history):
                continue  # ended: too many misses, or a tentative track that never repeated
            cx, cy = t.center[0] + t.velocity[0], t.center[1] + t.velocity[1]
            out.append(
                replace(
                    t,
                    center=(cx, cy),
                    history=(t.history << 1) & window_mask,
                    age=t.age + 1,
                    misses=t.misses + 1,
                    last=None,
                )
            )
    next_id = state.next_id
    for di, d in enumerate(detections):
        if di in used_d:
            continue
        out.append(
            _TrackState(
                track_id=next_id,
                center=d.center_px,
                velocity=(0.0, 0.0),
                size_px=_size(d),
                bbox=d.bbox_px,
                history=1,
                confirmed=cfg.confirm_hits <= 1,
                age=1,
                hits=1,
                misses=0,
                growth=0.0,
                last=d,
            )
        )
        next_id += 1
    new_state = TrackerState(tuple(out), next_id)
    return new_state, tuple(_public(t, fps) for t in out)
