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

import functools
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from service.config import TrackConfig
from service.messages import Detection, Track
from service.vision import kernels
from service.vision.extent import block_size_px
from service.vision.numeric import inverse

F64 = NDArray[np.float64]
_SIZE_HITS = 5  # a track's size: the median over this many recent hits (one bad extent is out)
_MIN_GROWTH_PER_FRAME = 0.002  # below this, size change is noise: no time to contact
_MIN_GROWTH_SAMPLES = 8  # hits the growth rate must be fitted over before it gives one


Mat = tuple[float, float, float, float, float, float, float, float, float]


class _Anchor(NamedTuple):
    """A past position of the track carried along with the background to the current frame,
    and the residual flow the track has reported since: where the flow says it should be now
    is ``(x + dx, y + dy)``. (The tracker's records are named tuples, not frozen dataclasses:
    as immutable, and rebuilt every frame at a fraction of the cost; they stay in this
    module.)"""

    x: float
    y: float
    dx: float
    dy: float
    age: int  # the track's age when the anchor was set


class _TrackState(NamedTuple):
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
    anchors: tuple[_Anchor, ...]  # oldest first, at most two
    sizes: tuple[tuple[int, float], ...]  # (age, log size) of the recent hits
    spans: tuple[tuple[int, float], ...]  # (age, log pixel span) of the recent hits with one
    growth: float
    last: Detection | None


@dataclass(frozen=True, slots=True)
class TrackerState:
    tracks: tuple[_TrackState, ...] = ()
    next_id: int = 1


def _size(det: Detection) -> float:
    return det.size_px if det.size_px > 0.0 else block_size_px(det)


def _with_span(
    spans: tuple[tuple[int, float], ...], age: int, det: Detection, keep: int
) -> tuple[tuple[int, float], ...]:
    """The recent pixel spans (the largest extent of its own pixels, where the extent found
    one), this hit's added: (age, log span), none older than ``2 * keep`` frames."""
    if det.span_px > 0.0:
        spans = (*spans, (age, math.log(det.span_px)))
    return tuple(s for s in spans if s[0] > age - 2 * keep)[-keep:]


def _growth_points(
    sizes: tuple[tuple[int, float], ...], spans: tuple[tuple[int, float], ...]
) -> tuple[tuple[int, float], ...]:
    """What the growth rate is fitted to: the pixel spans where there are enough of them (a
    bird's span holds as its wings beat, while its area halves), else the sizes."""
    return spans if len(spans) >= _MIN_GROWTH_SAMPLES else sizes


def _mat(h: F64) -> Mat:
    return tuple(float(v) for v in (h / h[2, 2]).ravel())  # type: ignore[return-value]


_IDENTITY = _mat(np.eye(3))


def _map(m: Mat, x: float, y: float) -> tuple[float, float]:
    """One point through a homogeneous 3x3 (plain floats: a handful of points per track)."""
    den = m[6] * x + m[7] * y + m[8]
    den = den if abs(den) > 1e-9 else 1e-9
    return (m[0] * x + m[1] * y + m[2]) / den, (m[3] * x + m[4] * y + m[5]) / den


def _slope(points: tuple[tuple[int, float], ...]) -> float:
    """Least-squares slope of log size over age (1/frame); 0 for fewer than three points."""
    n = len(points)
    if n < 3:
        return 0.0
    mt = sum(p[0] for p in points) / n
    ms = sum(p[1] for p in points) / n
    den = sum((p[0] - mt) ** 2 for p in points)
    return sum((p[0] - mt) * (p[1] - ms) for p in points) / den if den > 0 else 0.0


def associate(predicted: F64, found: F64, gate: F64) -> dict[int, int]:
    """Greedy nearest-first association of ``found`` points (m, 2) to ``predicted`` ones
    (n, 2), each inside its own ``gate`` (n,): {predicted index: found index}; ties go to the
    lower predicted index, then the lower found one (``kernels.associate``)."""
    c = np.ascontiguousarray
    points = c(predicted, np.float64).reshape(-1, 2)
    gates = c(gate, np.float64).reshape(-1)
    if gates.size != points.shape[0]:  # the kernel reads one per prediction, unchecked
        raise ValueError(f"associate: {points.shape[0]} predictions but {gates.size} gates")
    pairs = kernels.associate(points, c(found, np.float64).reshape(-1, 2), gates)
    return {int(p): int(f) for p, f in pairs.tolist()}


def _public(t: _TrackState, fps: float) -> Track:
    ttc = None
    # Sizes come in whole blocks: a growth rate fitted over a few of them is noise.
    if (
        t.growth > _MIN_GROWTH_PER_FRAME
        and len(_growth_points(t.sizes, t.spans)) >= _MIN_GROWTH_SAMPLES
    ):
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
        size_px=math.exp(statistics.median(s for _, s in t.sizes[-_SIZE_HITS:])),
    )


def _forward(ego: F64 | None) -> Mat:
    """previous -> current frame points (the inverse of the ego-motion's matrix), remembered
    for the last few matrices: a frame's is wanted for the tracks' predictions and for
    carrying the tracks and their anchors into the frame, and each conversion costs more in
    numpy's calls than in arithmetic."""
    if ego is None:
        return _IDENTITY
    m = np.ascontiguousarray(ego, np.float64)
    if m.shape != (3, 3):
        return _mat(inverse(m))  # inverse says what is wrong with it
    return _forward_of(m.tobytes())


@functools.lru_cache(maxsize=8)
def _forward_of(key: bytes) -> Mat:
    return _mat(inverse(np.frombuffer(key, np.float64).reshape(3, 3)))


def predicted_centers(state: TrackerState, ego: F64 | None = None) -> list[tuple[float, float]]:
    """Where each track is expected in the next frame, given that frame's ego-motion."""
    fwd = _forward(ego)
    out = []
    for t in state.tracks:
        x, y = _map(fwd, *t.center)
        out.append((x + t.residual[0], y + t.residual[1]))
    return out


def _carry(anchors: tuple[_Anchor, ...], fwd: Mat, rx: float, ry: float) -> tuple[_Anchor, ...]:
    out = []
    for a in anchors:
        x, y = _map(fwd, a.x, a.y)
        out.append(_Anchor(x, y, a.dx + rx, a.dy + ry, a.age))
    return tuple(out)


def update(
    state: TrackerState,
    detections: tuple[Detection, ...],
    cfg: TrackConfig,
    *,
    fps: float = 30.0,
    ego: F64 | None = None,
    predicted: Sequence[tuple[float, float]] | None = None,
) -> tuple[TrackerState, tuple[Track, ...]]:
    """Associate this frame's detections with the tracks; returns the new state and tracks.

    ``ego`` maps current-frame points to where they were in the previous frame (the
    ego-motion's matrix; None: a still camera). ``predicted``: ``predicted_centers(state,
    ego)``, where the caller has it already (the perceiver focuses detection on them); one
    per track, or ValueError.
    """
    h = ego if ego is not None else np.eye(3)
    back, fwd = _mat(h), _forward(h)
    window_mask = (1 << cfg.confirm_window) - 1
    n_t, n_d = len(state.tracks), len(detections)
    # The detection's own flow: where its content was in the previous frame, and how it moved.
    own = []
    for d in detections:
        (cx, cy), (rx, ry) = d.center_px, d.velocity_px_per_frame
        ox, oy = _map(back, cx, cy)
        own.append((cx - ox + rx, cy - oy + ry))
    matched: dict[int, int] = {}
    if predicted is None:
        pred = predicted_centers(state, h)
    elif len(predicted) != n_t:
        raise ValueError(f"update: {len(predicted)} predicted centres for {n_t} tracks")
    else:
        pred = list(predicted)
    if n_t and n_d:
        gate = cfg.gate_px + 0.5 * np.array([t.size_px for t in state.tracks])
        matched = associate(
            np.array(pred, np.float64), np.array([d.center_px for d in detections]), gate
        )

    out: list[_TrackState] = []
    a = cfg.velocity_alpha
    half_window = max(cfg.anchor_frames // 2, 1)
    for ti, t in enumerate(state.tracks):
        if ti in matched:
            d = detections[matched[ti]]
            cx, cy = d.center_px
            rx, ry = d.velocity_px_per_frame
            anchors = _carry(t.anchors, fwd, rx, ry)
            # Consistent: the track has moved against the background at least about as far
            # as its flow says, in that direction. A mismatch (a period of repetitive texture,
            # an edge) stays with the background while its flow says it moves. (Moving further
            # is fine: the flow of a small fast object reads low, blended with its background.)
            old = anchors[0]
            moved_x, moved_y = cx - old.x, cy - old.y
            claimed = math.hypot(old.dx, old.dy)
            along = (moved_x * old.dx + moved_y * old.dy) / claimed if claimed > 0 else 0.0
            agrees = along >= (1.0 - cfg.flow_gate_ratio) * claimed - cfg.flow_gate_px
            if t.age - anchors[-1].age >= half_window:
                anchors = (*anchors, _Anchor(cx, cy, 0.0, 0.0, t.age))[-2:]
            # Relative velocity for the prediction, from the positions (against the background):
            # the flow of a small fast object reads low.
            bx, by = _map(fwd, *t.center)
            vx, vy = cx - bx, cy - by
            fx, fy = own[matched[ti]]
            history = ((t.history << 1) | 1) & window_mask
            good = ((t.consistent << 1) | agrees) & window_mask
            # A presence (the change cue: its box holds the old and the new place) measures
            # no size.
            measured = d.cue != "change"
            sizes = t.sizes
            if measured:
                sizes = (*t.sizes, (t.age, math.log(_size(d))))[-cfg.growth_frames :]
            spans = _with_span(t.spans, t.age, d, cfg.growth_frames)
            g = cfg.growth_alpha
            out.append(
                t._replace(
                    center=d.center_px,
                    velocity=((1 - a) * t.velocity[0] + a * fx, (1 - a) * t.velocity[1] + a * fy),
                    residual=((1 - a) * t.residual[0] + a * vx, (1 - a) * t.residual[1] + a * vy),
                    size_px=_size(d) if measured else t.size_px,
                    bbox=d.bbox_px,
                    history=history,
                    consistent=good,
                    confirmed=t.confirmed or bin(good).count("1") >= cfg.confirm_hits,
                    age=t.age + 1,
                    hits=t.hits + 1,
                    misses=0,
                    anchors=anchors,
                    sizes=sizes,
                    spans=spans,
                    growth=(
                        (1 - g) * t.growth + g * _slope(_growth_points(sizes, spans))
                        if measured
                        else t.growth
                    ),
                    last=d,
                )
            )
        else:
            history = (t.history << 1) & window_mask
            if t.misses + 1 > cfg.max_misses or not (t.confirmed or history):
                continue  # ended: too many misses, or a tentative track that never repeated
            out.append(
                t._replace(
                    center=pred[ti],
                    history=history,
                    consistent=(t.consistent << 1) & window_mask,
                    age=t.age + 1,
                    misses=t.misses + 1,
                    anchors=_carry(t.anchors, fwd, *t.residual),
                    last=None,
                )
            )
    next_id = state.next_id
    taken = set(matched.values())
    for di, d in enumerate(detections):
        if di in taken:
            continue
        out.append(
            _TrackState(
                track_id=next_id,
                center=d.center_px,
                velocity=own[di],
                residual=d.velocity_px_per_frame,
                size_px=_size(d),
                bbox=d.bbox_px,
                history=1,
                consistent=1,  # the first hit: nothing to be inconsistent with yet
                confirmed=cfg.confirm_hits <= 1,
                age=1,
                hits=1,
                misses=0,
                anchors=(_Anchor(*d.center_px, 0.0, 0.0, 0),),
                sizes=((0, math.log(_size(d))),),
                spans=_with_span((), 0, d, cfg.growth_frames),
                growth=0.0,
                last=d,
            )
        )
        next_id += 1
    new_state = TrackerState(tuple(out), next_id)
    return new_state, tuple(_public(t, fps) for t in out)
