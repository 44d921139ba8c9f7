"""The appearance cue: small objects that stand out from a plain background, watched until they
show that they loom or move against it.

Motion against the background is the paper's cue, and it fails where the threat is worst. An
object on a collision course keeps its bearing; at our own altitude it sits on the horizon, in
front of a far background that hardly moves, so its residual flow is near zero until it is
close; over open sky its blocks have no texture to match, so their flow weighs nothing. Yet it
is plainly visible: a dark or bright spot on the sky or the haze at the horizon. This cue finds
such spots and keeps them as candidates until they give themselves away: by growing faster
than the background at their place (looming), or by moving against it. Only then do they
become detections (cue "appearance"); a spot that does neither (a far tree on the horizon, a
wisp of cloud) never does.

Candidates: the top-hats of the grey frame by a horizontal line ``max_size_px`` long (dark:
closing - frame; bright: frame - opening). A horizontal line keeps the horizon and the far
ground's horizontal bands, which are wider than it, and removes anything narrower; so the
response is what a small object adds to its background, even astride the horizon. Over
texture everything responds: a response counts only where it is ``min_ratio`` times the mean
response around it (``ratio_window_px``), which a lone object on a plain background is and a
patch of texture is not. Not spots: streaks (no side within ``max_aspect`` of the other: the
far ground's fields squeezed into lines at the horizon, masts); the notches of edges (a spot
stands out along a vertical line too); spots whose ring of background responds to either
top-hat by more than ``max_ring`` of their contrast (texture); anything within half a line of
the frame's edge. The ``max_candidates`` components with the highest ratio are kept, on the
frame reduced ``pyramid_level`` times.

Candidate tracks: candidates are associated nearest-first inside a gate around where the
ego-motion carries each track. Per track, the log of its span against the background's own log
expansion there (the ego-motion's local scale), and its position against where the background
at its first sighting has gone. Promoted when, over at least ``min_frames`` sightings, the log
span has grown by a slope of ``min_growth_per_s`` or more with a t-statistic of
``min_growth_t`` (and still grows over the recent half of the sightings: a size that stepped up
once and holds is no approach), or the position has drifted by ``min_residual_px_per_frame`` on
average; both against the ego-motion and against the image itself (the ego-motion is the
ground's: it has the sky shrink and drift in forward flight, where clouds do neither); at
``promote_frames`` sightings in a row (one chance excursion of a noisy size is not looming),
and for as long as it goes on doing so: a spot is a detection only while it shows itself. A
spot that sweeps across the image faster than ``max_sweep_px_per_frame`` (the camera turns), or
that the camera's roll has turned by more than ``max_roll_deg`` against the line, is watched
afresh: what it measures then changes with the motion, and what the cue is for, an object on a
collision course, sits still in the image. Watched afresh, a spot that was a detection stays
one for up to ``hold_frames`` sightings, until it has been watched long enough to be judged
again: that turn is often our own sidestep from it, the moment it must not drop out of sight.
Pure: state in, state out.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import AppearanceConfig
from service.messages import Detection
from service.vision import kernels
from service.vision.egomotion import predict
from service.vision.numeric import inverse
from service.vision.track import associate

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

_PAD_PX = 2  # a candidate's size counts the pixels this near it
_SIZE_FRACTION = 0.3  # ... that respond with this fraction of its contrast or more
_SEEDS_PER_CANDIDATE = 2  # seeds grown at most, per candidate wanted
_MIN_UPRIGHT = 0.3  # a spot's response to the vertical line: at least this of its contrast
_RING_PX = 3  # the ring around a spot that must be plain: this wide, one pixel out
_RING_QUANTILE = 0.75  # ... this quantile of its response
_CELL_PX = 8  # the mean response around a seed is taken on a grid of cells this wide
_RECENT_GROWTH = 0.25  # of min_growth_per_s: the least a looming spot's recent half grows by


@dataclass(frozen=True, slots=True)
class Candidate:
    """One spot that stands out from the background around it (input-frame pixels)."""

    bbox_px: tuple[int, int, int, int]
    center_px: tuple[float, float]
    size_px: float  # square root of its area, partial pixels counted by their response
    span_px: float  # its length along its longest axis (from the same pixels' spread)
    contrast: float  # grey levels above (bright) or below (dark) its background
    ratio: float  # its response over the mean response around it


def _top_hats(gray: NDArray[np.uint8], side: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """The dark and the bright top-hat by a horizontal line ``side`` long."""
    line = cv2.getStructuringElement(cv2.MORPH_RECT, (side, 1))
    dark = cv2.morphologyEx(gray, cv2.MORPH_BLACKHAT, line)
    bright = cv2.morphologyEx(gray, cv2.MORPH_TOPHAT, line)
    return np.asarray(dark, np.uint8), np.asarray(bright, np.uint8)


def find_candidates(gray: NDArray[np.uint8], cfg: AppearanceConfig) -> tuple[Candidate, ...]:
    """The spots of ``gray`` (H, W uint8) that stand out from a plain background, the
    highest ratio first, at most ``cfg.max_candidates``.

    Seeds are the local maxima of each top-hat that clear ``min_contrast`` and ``min_ratio``
    times the mean response around them (on a grid of cells), away from the frame's edge.
    The seeds with the highest ratio are grown into their components within a window
    of two lines, until ``max_candidates`` spots are found."""
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"gray must be a 2-D uint8 image, got {gray.dtype} {gray.shape}")
    level = cfg.pyramid_level
    work = gray
    for _ in range(level):
        work = np.asarray(cv2.pyrDown(work), np.uint8)
    if level == 0:
        work = np.asarray(cv2.GaussianBlur(work, (3, 3), 0.8), np.uint8)
    side = _line_px(cfg)
    h, w = work.shape
    edge = side // 2  # within half a line of the edge the line reaches past it: no background
    if h <= 2 * edge or w <= 2 * edge:
        return ()
    cell = _CELL_PX
    win = max((cfg.ratio_window_px >> level) // cell, 1) | 1  # in cells
    resp = _Responses(_top_hats(work, side), work, side)
    gw, gh = -(-w // cell), -(-h // cell)
    # The mean response around each pixel, on a grid of cells (a ratio test needs no more);
    # the local maxima (of their 3 x 3 neighbourhood) that reach their cell's bar, away from
    # the edge; the highest ratio first (ties in the order found), as many as may be grown.
    dark_cells, bright_cells = (
        np.asarray(cv2.resize(r, (gw, gh), interpolation=cv2.INTER_AREA), np.uint8)
        for r in resp.line
    )
    chosen, floors, ratio = kernels.spot_seeds(
        *resp.line, dark_cells, bright_cells, win, float(cfg.min_ratio), float(cfg.min_contrast),
        *_cell_maps((gh, gw), (h, w)), edge, cell, _SEEDS_PER_CANDIDATE * cfg.max_candidates,
    )  # fmt: skip
    if not len(chosen):
        return ()
    index, boxes, measures = kernels.grow_seeds(
        resp.line, resp.image, side, chosen, floors, cfg.max_candidates, _grow_params(resp, cfg)
    )
    found = [
        Candidate(
            (int(bx), int(by), int(bw), int(bh)), (cx, cy), math.sqrt(area), span, contrast, r
        )
        for (bx, by, bw, bh), (cx, cy, area, span, contrast), r in zip(
            boxes.tolist(), measures.tolist(), ratio[index].tolist(), strict=True
        )
    ]
    return tuple(_to_input(c, level) for c in found)


@functools.lru_cache(maxsize=8)
def _cell_maps(
    cells: tuple[int, int], shape: tuple[int, int]
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The cell of each column and of each row (x, y maps) when a ``cells`` grid is stretched
    over an image of ``shape``, as cv2.resize's nearest neighbour places them (a memo: the
    sizes repeat; read-only)."""
    (gh, gw), (h, w) = cells, shape
    maps = []
    for n_cells, n_px in ((gw, w), (gh, h)):
        index = np.arange(n_cells, dtype=np.float32)[None, :]
        stretched = cv2.resize(index, (n_px, 1), interpolation=cv2.INTER_NEAREST)
        cell = np.ascontiguousarray(np.asarray(stretched, np.float32)[0].astype(np.intp))
        cell.flags.writeable = False
        maps.append(cell)
    return maps[0], maps[1]


def _line_px(cfg: AppearanceConfig) -> int:
    """The top-hat's line on the working image (odd)."""
    return max(cfg.max_size_px >> cfg.pyramid_level, 3) | 1


def _to_input(c: Candidate, level: int) -> Candidate:
    """A candidate on the image reduced ``level`` times as one on the input frame."""
    if level == 0:
        return c
    k = 1 << level
    x, y, bw, bh = c.bbox_px
    # pyrDown's pixel i is centred on the input's pixel 2i.
    return Candidate(
        (x * k, y * k, bw * k, bh * k),
        (c.center_px[0] * k, c.center_px[1] * k),
        c.size_px * k,
        c.span_px * k,
        c.contrast,
        c.ratio,
    )


@dataclass(frozen=True, slots=True)
class _Responses:
    """The working image's top-hats (dark, bright) by the horizontal line ``side`` long, and
    the image (its top-hats by the vertical line are taken only where a spot needs them:
    ``kernels.upright_top_hat``)."""

    line: tuple[NDArray[np.uint8], NDArray[np.uint8]]
    image: NDArray[np.uint8]
    side: int


def _grow_params(
    resp: _Responses, cfg: AppearanceConfig
) -> tuple[int, float, float, float, float, int, float, int, float]:
    """What ``kernels.grow_seeds`` grows each seed with. A seed of the ``which`` (0 dark, 1
    bright) top-hat grows into its component >= its floor, measured; none when it is no spot:

    - reaching half a line from the seed (a band, texture: the line did not remove it);
    - a streak (the far ground's fields squeezed into lines at the horizon; masts, wires);
    - not standing out along a vertical line too (the notch of an edge: a cloud's, not
      horizontal, or turned by the camera's roll);
    - its ring of background responding to either top-hat more than ``max_ring`` of its
      contrast (texture).

    The response of all of these to the horizontal line changes with their contrast, their
    angle and their surroundings, which would read as looming. Its size: the pixels near it
    that respond with a fixed fraction of its contrast or more, each counted by how much (a
    fixed fraction keeps the measure when the exposure or the haze changes the contrast; a
    fixed floor would read that as growth); its span, the length of a bar with the same
    spread along the longest axis (sqrt(12 lambda_max), plus the pixel's own width): a bird's
    wingspan, which holds as its wings beat while its area halves. One compiled pass over a
    window of two lines (``kernels.grow_spot``): most seeds fail a test, and the window is a
    few hundred pixels, far less work than a dozen OpenCV calls' overhead; the seeds go to it in
    one call, with the test of whether one is inside a spot already found."""
    return (
        resp.side // 2 + 1,
        cfg.max_aspect,
        _MIN_UPRIGHT,
        cfg.min_contrast,
        cfg.max_ring,
        _RING_PX,
        _RING_QUANTILE,
        _PAD_PX,
        _SIZE_FRACTION,
    )


# --------------------------------------------------------------------------- candidate tracks


class _Watch(NamedTuple):
    """One candidate watched over frames (a named tuple, not a frozen dataclass: as immutable,
    and a dozen are rebuilt each frame, at a fifth of the cost; it never leaves this module)."""

    watch_id: int
    center: tuple[float, float]
    anchor: tuple[float, float]  # the first sighting, carried along with the background
    origin: tuple[float, float]  # the first sighting, where it was in the image
    frames: int  # since the first sighting
    misses: int
    velocity: tuple[float, float]  # against the background, px/frame, smoothed
    background_log: float  # the background's log expansion since the first sighting
    rolled_deg: float  # the camera's roll about its axis since the first sighting
    samples: tuple[tuple[int, float, float], ...]  # (frame, log span, background_log), recent
    streak: int  # consecutive sightings that met a promotion test
    last: Candidate
    held: int = 0  # sightings it stays a detection while it cannot be judged (``hold_frames``)


@dataclass(frozen=True, slots=True)
class WatchState:
    watches: tuple[_Watch, ...] = ()
    next_id: int = 1


def _forward(ego: F64 | None) -> F64:
    """previous -> current frame points (the inverse of the ego-motion's matrix)."""
    if ego is None:
        return np.eye(3)
    return inverse(ego)


def _apply(m: F64, pts: F64) -> F64:
    """(n, 2) points through a homogeneous 3x3 (``egomotion.predict`` gives x - m(x))."""
    u, v = predict(m, pts[:, 0], pts[:, 1])
    return np.asarray(pts - np.stack([u, v], axis=1), np.float64)


def _local(m: F64, pts: F64) -> tuple[F64, F64]:
    """At each point, how ``m`` changes the background there from frame to frame: the log of
    its size (its Jacobian's determinant, square-rooted) and its turn, degrees (the rotation
    part of the Jacobian)."""
    return kernels.local_change(np.ascontiguousarray(m, np.float64), np.ascontiguousarray(pts))


def _show_themselves(ws: list[_Watch], cfg: AppearanceConfig, fps: float) -> list[bool]:
    """Which of these sightings meet a promotion test: looming or drift against the background.

    Looming is judged against the ego-motion and against the image itself: the ego-motion is
    the ground's, and it mispredicts what is as far as the sky (clouds neither shrink nor
    drift); the slower of the two counts, with its t-statistic, and it must still be growing
    over the recent half of the samples. All of them at once."""
    if not ws:
        return []
    n = np.array([len(w.samples) for w in ws], np.int64)
    width = int(n.max())
    rows = np.zeros((len(ws), width, 3))
    for i, w in enumerate(ws):
        rows[i, : len(w.samples)] = w.samples
    looms = kernels.looming(
        rows,
        n,
        float(fps),
        cfg.min_growth_per_s,
        cfg.min_growth_t,
        _RECENT_GROWTH * cfg.min_growth_per_s,
    )
    out = []
    for w, loom in zip(ws, looms.tolist(), strict=True):
        drift = min(math.dist(w.center, w.anchor), math.dist(w.center, w.origin))
        moves = drift >= cfg.min_residual_px_per_frame * w.frames
        out.append(len(w.samples) >= cfg.min_frames and (loom or moves))
    return out


def watch(
    state: WatchState,
    candidates: tuple[Candidate, ...],
    cfg: AppearanceConfig,
    *,
    axis_px: tuple[float, float],
    fps: float = 30.0,
    ego: F64 | None = None,
) -> tuple[WatchState, tuple[Detection, ...]]:
    """Carry the watched candidates into this frame, take this frame's candidates, and give
    a detection for each one seen now that shows itself. ``ego`` maps current-frame points to
    the previous frame (the ego-motion's matrix; None: a still camera); ``axis_px`` is where
    the optical axis meets the frame (its centre), about which the camera rolls."""
    fwd = _forward(ego)
    olds = state.watches
    k = len(olds)
    # The centres, the optical axis and the anchors: carried and measured in one call each.
    points = np.array([*(w.center for w in olds), axis_px, *(w.anchor for w in olds)], np.float64)
    moved = _apply(fwd, points)
    carried, anchors = moved[:k], moved[k + 1 :]
    grow, turn = _local(fwd, points[: k + 1])
    # The camera's roll: the turn at the image's centre (off it, forward flight over the
    # ground shears the background, which reads as a turn).
    roll = float(turn[k])
    pred = carried + np.array([w.velocity for w in olds], np.float64).reshape(-1, 2)
    matched: dict[int, int] = {}
    if olds and candidates:
        gate = cfg.gate_px + 0.5 * np.array([w.last.size_px for w in olds])
        matched = associate(pred, np.array([c.center_px for c in candidates]), gate)
    out: list[_Watch] = []
    # In order: a detection, or where in ``out`` a sighting is that is judged below (all at once)
    slots: list[Detection | int] = []
    a = cfg.velocity_alpha
    for wi, old in enumerate(olds):
        # Carried into this frame.
        anchor = (float(anchors[wi, 0]), float(anchors[wi, 1]))
        frames = old.frames + 1
        background_log = old.background_log + float(grow[wi])
        rolled_deg = old.rolled_deg + roll
        if wi not in matched:  # and unseen
            if old.misses + 1 <= cfg.max_misses:
                out.append(
                    old._replace(
                        center=(float(pred[wi, 0]), float(pred[wi, 1])),
                        anchor=anchor,
                        frames=frames,
                        misses=old.misses + 1,
                        background_log=background_log,
                        rolled_deg=rolled_deg,
                    )
                )
            continue
        c = candidates[matched[wi]]
        # The background's motion there, not the spot's (whose centre jitters as wings beat).
        swept = math.dist(carried[wi], old.center) > cfg.max_sweep_px_per_frame
        if swept or abs(rolled_deg) > cfg.max_roll_deg:
            # Swept across the image (the camera turns): what it measures while it moves is
            # blurred, interpolated and seen through a changing perspective. Turned by the
            # camera's roll: its extent along the line changes with its angle to it. Either
            # reads as growth: watch it afresh.
            # A spot that was a detection stays one for up to ``hold_frames`` sightings, until
            # it can be judged again: the turn is often our own sidestep from it, and it must
            # not vanish from the threat assessment then.
            fresh = _first_sighting(old.watch_id, c)._replace(held=max(old.held - 1, 0))
            out.append(fresh)
            if fresh.held > 0:
                slots.append(_detection(fresh._replace(velocity=old.velocity)))
            continue
        vx, vy = c.center_px[0] - carried[wi, 0], c.center_px[1] - carried[wi, 1]
        sample = (frames, math.log(c.span_px), background_log)
        slots.append(len(out))
        out.append(
            old._replace(
                center=c.center_px,
                anchor=anchor,
                frames=frames,
                misses=0,
                background_log=background_log,
                rolled_deg=rolled_deg,
                velocity=(
                    (1 - a) * old.velocity[0] + a * vx,
                    (1 - a) * old.velocity[1] + a * vy,
                ),
                samples=(*old.samples, sample)[-cfg.history_frames :],
                last=c,
            )
        )
    judged = [k for k in slots if isinstance(k, int)]
    for i, shows in zip(judged, _show_themselves([out[i] for i in judged], cfg, fps), strict=True):
        seen = out[i]
        streak = seen.streak + 1 if shows else 0
        if streak >= cfg.promote_frames:
            held = cfg.hold_frames
        elif len(seen.samples) < cfg.min_frames:  # watched afresh: it cannot be judged yet
            held = max(seen.held - 1, 0)
        else:  # judged again, and no longer looming or drifting
            held = 0
        out[i] = seen._replace(streak=streak, held=held)
    detections: list[Detection] = []
    for slot in slots:
        if not isinstance(slot, int):
            detections.append(slot)
        elif out[slot].streak >= cfg.promote_frames or out[slot].held > 0:
            detections.append(_detection(out[slot]))
    next_id = state.next_id
    taken = set(matched.values())
    for ci, c in enumerate(candidates):
        if ci in taken:
            continue
        out.append(_first_sighting(next_id, c))
        next_id += 1
    return WatchState(tuple(out), next_id), tuple(detections)


def _first_sighting(watch_id: int, c: Candidate) -> _Watch:
    return _Watch(
        watch_id, c.center_px, c.center_px, c.center_px, 0, 0, (0.0, 0.0), 0.0, 0.0,
        ((0, math.log(c.span_px), 0.0),), 0, c,
    )  # fmt: skip


def _detection(w: _Watch) -> Detection:
    c = w.last
    vx, vy = w.velocity
    return Detection(
        bbox_px=c.bbox_px,
        center_px=c.center_px,
        velocity_px_per_frame=(vx, vy),
        direction_deg=float(np.degrees(np.arctan2(vy, vx))),
        area_blocks=0,
        score=c.ratio,
        size_px=c.size_px,
        span_px=c.span_px,
        cue="appearance",
    )
