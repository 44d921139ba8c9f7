"""Tracking detections over frames: motion-compensated gating, m-of-n confirmation, looming.

The tracker is a pure function of its previous state, this frame's detections and the camera's
motion; state is a frozen dataclass. A track is predicted into the current frame by the
ego-motion (where its background would have gone) plus its own smoothed residual velocity, and
takes the nearest detection inside its gate. A hit is *consistent* when the detection's own flow
points back to where the track was: a real object moves the way its flow says, while a
mismatched block (repetitive texture, an edge, noise) reports a motion it does not make. Tracks
are confirmed after ``confirm_hits`` consistent hits within the last ``confirm_window`` frames
and end after ``max_misses`` consecutive misses. The growth rate of a track's size (looming),
fitted over its recent hits, gives a time to contact where it is measurable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from service.config import TrackConfig
from service.messages import Detection, Track

F64 = NDArray[np.float64]
_MIN_GROWTH_PER_FRAME = 0.002  # below this, size change is noise: no time to contact


@dataclass(frozen=True, slots=True)
class _TrackState:
    track_id: int
    center: tuple[float, float]
    velocity: tuple[float, float]  # image-plane px/frame (the object's own flow)
    residual: tuple[float, float]  # px/frame relative to the background, smoothed
    size_px: float
    bbox: tuple[int, int, int, int]
    history: int  # bit i set: detected i frames ago
    consistent: int  # bit i set: a consistent hit i frames ago
    confirmed: bool
    age: int
    hits: int
    misses: int
    sizes: tuple[tuple[int, float], ...]  # (age, log size) of the recent hits
    growth: float
    last: Detection | None


@dataclass(frozen=True, slots=True)
class TrackerState:
    tracks: tuple[_TrackState, ...] = ()
    next_id: int = 1


def _size(det: Detection) -> float:
    return math.sqrt(max(det.bbox_px[2] * det.bbox_px[3], 1))


def _apply(h: F64, xy: F64) -> F64:
    """Points (n, 2) through the homogeneous 3x3 ``h``."""
    den = h[2, 0] * xy[:, 0] + h[2, 1] * xy[:, 1] + h[2, 2]
    den = np.where(np.abs(den) > 1e-9, den, 1e-9)
    x = (h[0, 0] * xy[:, 0] + h[0, 1] * xy[:, 1] + h[0, 2]) / den
    y = (h[1, 0] * xy[:, 0] + h[1, 1] * xy[:, 1] + h[1, 2]) / den
    return np.stack([x, y], axis=1)


def _slope(points: tuple[tuple[int, float], ...]) -> float:
    """Least-squares slope of log size over age (1/frame); 0 for fewer than three points."""
    if len(points) < 3:
        return 0.0
    t = np.array([p[0] for p in points], np.float64)
    s = np.array([p[1] for p in points], np.float64)
    t -= t.mean()
    den = float(t @ t)
    return float(t @ (s - s.mean()) / den) if den > 0 else 0.0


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


def predicted_centers(state: TrackerState, ego: F64 | None = None) -> list[tuple[float, float]]:
    """Where each track is expected in the next frame, given that frame's ego-motion."""
    if not state.tracks:
        return []
    fwd = np.linalg.inv(ego) if ego is not None else np.eye(3)
    prev = np.array([t.center for t in state.tracks], np.float64)
    res = np.array([t.residual for t in state.tracks], np.float64)
    return [(float(x), float(y)) for x, y in _apply(fwd, prev) + res]


def update(
    state: TrackerState,
    detections: tuple[Detection, ...],
    cfg: TrackConfig,
    *,
    fps: float = 30.0,
    ego: F64 | None = None,
) -> tuple[TrackerState, tuple[Track, ...]]:
    """Associate this frame's detections with the tracks; returns the new state and tracks.

    ``ego`` maps current-frame points to where they were in the previous frame (the
    ego-motion's matrix; None: a still camera).
    """
    h = ego if ego is not None else np.eye(3)
    window_mask = (1 << cfg.confirm_window) - 1
    n_t, n_d = len(state.tracks), len(detections)
    matched: dict[int, int] = {}
    consistent: set[int] = set()
    if n_d:
        centers = np.array([d.center_px for d in detections], np.float64)
        resid = np.array([d.velocity_px_per_frame for d in detections], np.float64)
        # Where each detection's content was in the previous frame, by its own flow.
        origin = _apply(h, centers) - resid
        own_flow = centers - origin
    if n_t and n_d:
        prev = np.array([t.center for t in state.tracks], np.float64)
        pred = np.array(predicted_centers(state, h), np.float64)
        gate = cfg.gate_px + 0.5 * np.array([t.size_px for t in state.tracks])
        dist = np.hypot(*(centers[None, :, :] - pred[:, None, :]).transpose(2, 0, 1))
        back = np.hypot(*(origin[None, :, :] - prev[:, None, :]).transpose(2, 0, 1))
        speed = np.hypot(resid[:, 0], resid[:, 1])
        agrees = back <= cfg.flow_gate_px + cfg.flow_gate_ratio * speed[None, :]
        # Greedy nearest-first association inside each track's gate.
        ti_s, di_s = np.nonzero(dist <= gate[:, None])
        order = np.argsort(dist[ti_s, di_s], kind="stable")
        used_d: set[int] = set()
        for k in order.tolist():
            ti, di = int(ti_s[k]), int(di_s[k])
            if ti in matched or di in used_d:
                continue
            matched[ti] = di
            used_d.add(di)
            if agrees[ti, di]:
                consistent.add(ti)

    out: list[_TrackState] = []
    a = cfg.velocity_alpha
    fwd = np.linalg.inv(h)
    for ti, t in enumerate(state.tracks):
        if ti in matched:
            di = matched[ti]
            d = detections[di]
            size = _size(d)
            rx, ry = d.velocity_px_per_frame
            fx, fy = (float(v) for v in own_flow[di])
            history = ((t.history << 1) | 1) & window_mask
            good = ((t.consistent << 1) | (ti in consistent)) & window_mask
            sizes = (*t.sizes, (t.age, math.log(size)))[-cfg.growth_frames :]
            g = cfg.growth_alpha
            out.append(
                replace(
                    t,
                    center=d.center_px,
                    velocity=((1 - a) * t.velocity[0] + a * fx, (1 - a) * t.velocity[1] + a * fy),
                    residual=((1 - a) * t.residual[0] + a * rx, (1 - a) * t.residual[1] + a * ry),
                    size_px=size,
                    bbox=d.bbox_px,
                    history=history,
                    consistent=good,
                    confirmed=t.confirmed or bin(good).count("1") >= cfg.confirm_hits,
                    age=t.age + 1,
                    hits=t.hits + 1,
                    misses=0,
                    sizes=sizes,
                    growth=(1 - g) * t.growth + g * _slope(sizes),
                    last=d,
                )
            )
        else:
            history = (t.history << 1) & window_mask
            if t.misses + 1 > cfg.max_misses or not (t.confirmed or history):
                continue  # ended: too many misses, or a tentative track that never repeated
            (cx, cy), = _apply(fwd, np.array([t.center])) + np.array([t.residual])
            out.append(
                replace(
                    t,
                    center=(float(cx), float(cy)),
                    history=history,
                    consistent=(t.consistent << 1) & window_mask,
                    age=t.age + 1,
                    misses=t.misses + 1,
                    last=None,
                )
            )
    next_id = state.next_id
    taken = set(matched.values())
    for di, d in enumerate(detections):
        if di in taken:
            continue
        fx, fy = (float(v) for v in own_flow[di])
        out.append(
            _TrackState(
                track_id=next_id,
                center=d.center_px,
                velocity=(fx, fy),
                residual=d.velocity_px_per_frame,
                size_px=_size(d),
                bbox=d.bbox_px,
                history=1,
                consistent=1,  # the first hit: nothing to be inconsistent with yet
                confirmed=cfg.confirm_hits <= 0,
                age=1,
                hits=1,
                misses=0,
                sizes=((0, math.log(_size(d))),),
                growth=0.0,
                last=d,
            )
        )
        next_id += 1
    new_state = TrackerState(tuple(out), next_id)
    return new_state, tuple(_public(t, fps) for t in out)
