"""Moving-object detection on the residual flow (the paper's eq. 4 and clustering).

A block is significant when its tested speed exceeds T_V = |mu| + K sigma (eq. 4), where mu and
sigma are moving averages of the median and the MAD of the tested speed over the trusted blocks
of each frame. The tested speed is the residual speed (measured minus ego-motion) scaled down for
poorly textured blocks, whose flow is less certain (see ``DetectConfig``). A frame with few
trusted blocks (open sky) says little about the statistics, so it moves the averages little:
otherwise the statistics of a near-blank frame would be those of the object itself. Blocks whose
content entered the view since the last frame (by the ego-motion) have no match and are not
tested; around the predicted positions of tracks the threshold is lower (hysteresis), so a
confirmed object is not lost to one weak frame. Significant blocks merge by 8-connectivity into
objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import DetectConfig
from service.messages import Detection, EgoMotion, FlowField
from service.vision import kernels
from service.vision.numeric import median, percentile

F32 = NDArray[np.float32]
_MIN_COVERAGE = 0.9  # of a block's source pixels inside the previous frame, by the ego-motion
_MIN_CHANGE = 0.05  # grey levels: a floor under the typical change (a noiseless render)
_OWN_CHANGE = 2.0  # times the change bar: the block's own content, not its background's edge
_RING = 2  # blocks: the ring of neighbours that says what the local background leaves behind
_RING_DR, _RING_DC = (
    np.array(d, np.int64)
    for d in zip(
        *[
            (dr, dc)
            for dr in range(-_RING, _RING + 1)
            for dc in range(-_RING, _RING + 1)
            if max(abs(dr), abs(dc)) == _RING
        ],
        strict=True,
    )
)
_CENTRE_FLOOR = 0.5  # of the threshold: blocks below it do not pull an object's centre
# Without a valid ego-motion: a patch of trusted blocks moves against the median residual of the
# trusted blocks outside it, if there are at least this many.
_REST_MIN_BLOCKS = 8
_TAIL_MIN_BLOCKS = 64  # trusted blocks the frame's own residual tail is taken from, at least


@dataclass(frozen=True, slots=True)
class DetectorState:
    """Moving averages of the tested-speed statistics (px/frame); ``frames`` that fed them."""

    mu: float = 0.0
    sigma: float = 0.0
    frames: int = 0


@dataclass(frozen=True, slots=True)
class Residual:
    """Residual flow per block: what moves differently from the camera's own motion; and
    whether the block's content was (nearly all) inside the previous frame, by the ego-motion
    (a block whose content entered the view since has no match)."""

    u: F32
    v: F32
    speed: F32
    in_view: NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Change:
    """The motion-compensated frame difference per block (grey levels): its mean, and its peak
    (the largest mean over the block's quarter-blocks: a small object fills more of one)."""

    mean: F32
    peak: F32
    typical: float = field(init=False)  # the frame's typical peak: what the ratios divide by

    def __post_init__(self) -> None:
        object.__setattr__(self, "typical", _typical_change(self.peak))


def change_per_block(image: F32, grid: tuple[int, int], block_px: int) -> Change:
    """Block mean and quarter-block peak of a compensated-difference image on the flow's grid
    of ``block_px`` blocks (in the image's pixels; edge blocks padded by replication)."""
    rows, cols = grid
    n = block_px + block_px % 2  # whole quarter-blocks
    h, w = image.shape
    if rows * n != h or cols * n != w:
        image = np.asarray(
            cv2.copyMakeBorder(
                image, 0, max(rows * n - h, 0), 0, max(cols * n - w, 0), cv2.BORDER_REPLICATE
            )[: rows * n, : cols * n],
            np.float32,
        )
    q = np.asarray(
        cv2.resize(image, (2 * cols, 2 * rows), interpolation=cv2.INTER_AREA), np.float32
    )
    a, b, c, d = q[0::2, 0::2], q[0::2, 1::2], q[1::2, 0::2], q[1::2, 1::2]
    return Change(0.25 * (a + b + c + d), np.maximum(np.maximum(a, b), np.maximum(c, d)))


@dataclass(frozen=True, slots=True)
class Focus:
    """Where a track is expected in this frame: blocks within ``radius_px`` get the lower
    threshold and stay out of the statistics."""

    x_px: float
    y_px: float
    radius_px: float


def residual_flow(flow: FlowField, ego: EgoMotion) -> Residual:
    """Measured minus predicted flow at every block centre (input-frame px/frame), and which
    blocks' content was at least ``_MIN_COVERAGE`` inside the previous frame by the
    prediction (one compiled pass: ``kernels.residual_field``)."""
    h, w = flow.frame_shape
    ru, rv, speed, in_view = kernels.residual_field(
        np.ascontiguousarray(ego.matrix, np.float64),
        np.ascontiguousarray(flow.u_px, np.float32),
        np.ascontiguousarray(flow.v_px, np.float32),
        flow.centers_x_px,
        flow.centers_y_px,
        0.5 * flow.block_px,
        h,
        w,
        _MIN_COVERAGE,
    )
    return Residual(ru, rv, speed, in_view)


def _centres(flow: FlowField) -> tuple[F32, F32]:
    """The block centres' x (1, cols) and y (rows, 1): broadcast, they are the grid's."""
    return flow.centers_x_px[None, :], flow.centers_y_px[:, None]


def change_ratio(change: Change, above: float = 0.0) -> F32:
    """Each block's change peak over what a background block there shows (see
    ``_change_ratio``): how much of its change the ego-motion leaves unexplained. Blocks whose
    ratio cannot exceed ``above`` (their peak is below ``above`` times the frame's typical
    change, the least the ratio divides by) are 0: the ring medians cost."""
    peak = change.peak
    return _change_ratio(peak, peak > above * change.typical, change.typical)


def _typical_change(peak: F32) -> float:
    """The frame's typical change peak (its median, noise), never below _MIN_CHANGE."""
    return max(median(peak.ravel()), _MIN_CHANGE)


def _change_ratio(peak: F32, where: NDArray[np.bool_], floor: float) -> F32:
    """At the blocks ``where``, the change peak over what a background block there shows: the
    median over the ring of blocks two away (the local texture: a corrugated wall leaves more
    behind than sky), but never less than ``floor``, the frame's typical change. Zero
    elsewhere."""
    pad = np.asarray(
        cv2.copyMakeBorder(peak, _RING, _RING, _RING, _RING, cv2.BORDER_REFLECT), np.float32
    )
    return kernels.ring_ratio(pad, np.ascontiguousarray(where), _RING_DR, _RING_DC, _RING, floor)


def _focus_mask(focus: Sequence[Focus], gx: F32, gy: F32) -> NDArray[np.bool_]:
    mask = np.zeros((gy.shape[0], gx.shape[1]), bool)
    for f in focus:
        mask |= (np.abs(gx - f.x_px) <= f.radius_px) & (np.abs(gy - f.y_px) <= f.radius_px)
    return mask


def _floor(sample: F32, cfg: DetectConfig) -> float:
    """The floor under T_V: ``min_speed_px_per_frame``; with ``tail_floor_ratio``, lower where
    the frame's own tail is (that many times the 99th percentile of its trusted blocks' tested
    speeds, ``sample``, where there are ``_TAIL_MIN_BLOCKS``), not below
    ``tail_floor_min_px_per_frame`` and never above the fixed floor. A fixed floor must clear
    the worst frames' tails (the sky's wisps, a shaky horizon); over clean textured ground it
    hides slow objects whose residual stands well above the background's."""
    floor = cfg.min_speed_px_per_frame
    if cfg.tail_floor_ratio <= 0 or sample.size < _TAIL_MIN_BLOCKS:
        return floor
    tail = cfg.tail_floor_ratio * percentile(np.ascontiguousarray(sample, np.float32), 99.0)
    return min(floor, max(cfg.tail_floor_min_px_per_frame, tail))


def _update_stats(sample: F32, cfg: DetectConfig, state: DetectorState) -> DetectorState:
    """Blend this frame's median and MAD into the moving averages, by how much it can tell."""
    n = sample.size
    if n < 4:
        return state
    med = median(sample)
    mad = median(np.abs(sample - med)) * 1.4826
    mu0, sigma0 = (state.mu, state.sigma) if state.frames else (cfg.prior_mu, cfg.prior_sigma)
    # Warm-up: the first frames count as much as the average so far, then eq. 4's moving average.
    a = max(cfg.ma_alpha, 1.0 / (state.frames + 1)) * min(1.0, n / cfg.stats_blocks)
    return DetectorState((1.0 - a) * mu0 + a * med, (1.0 - a) * sigma0 + a * mad, state.frames + 1)


def detect(
    flow: FlowField,
    ego: EgoMotion,
    cfg: DetectConfig,
    state: DetectorState,
    *,
    focus: Sequence[Focus] = (),
    change: Change | None = None,
    tensor: F32 | None = None,
) -> tuple[tuple[Detection, ...], float, DetectorState, Residual]:
    """Objects in one frame, the threshold used (px/frame) and the updated statistics.

    ``ego.matrix`` is used whether or not ``ego.valid``: the caller decides what motion to
    assume when the fit fails (the last valid one, or none). ``change`` (per block, grey
    levels) is the motion-compensated frame difference: where given, a block must also have
    changed by ``change_ratio`` times the frame's typical change, or the ego-motion explains
    it and its flow was a mismatch. ``tensor`` (per block: mean gx*gx, gx*gy, gy*gy) gives
    each block's uncertainty: along an edge the flow is not determined (the aperture problem),
    so only the residual across it counts in full.
    """
    res = residual_flow(flow, ego)
    gx, gy = _centres(flow)
    weight = flow.weight
    trusted = (weight >= cfg.min_weight) & res.in_view
    near = _focus_mask(focus, gx, gy) if focus else np.zeros(weight.shape, bool)
    scale = np.clip(weight / cfg.full_weight, 0.0, 1.0)
    if not ego.valid and cfg.against_rest:
        res = _against_the_rest(res, trusted)
    plain = res.speed * scale
    if tensor is None:
        tested = plain
    else:
        # Residual speed with the component along the block's weak texture direction scaled by
        # sqrt(lambda_min / lambda_max) of its structure tensor (not below sqrt(floor)): a
        # Mahalanobis distance in units of the across-edge uncertainty. Isotropic texture
        # keeps the plain speed.
        c = np.ascontiguousarray
        tested = kernels.aperture_speed(
            res.u, res.v, c(tensor, np.float32), cfg.aperture_floor, c(scale, np.float32)
        )
    sample = tested[trusted & ~near]
    state = _update_stats(sample, cfg, state)
    mu, sigma = (state.mu, state.sigma) if state.frames else (cfg.prior_mu, cfg.prior_sigma)
    threshold = max(abs(mu) + cfg.k_sigma * sigma, _floor(sample, cfg))
    local = np.full(weight.shape, threshold, np.float32)
    # The outermost blocks match worst (content entering, the prefilter's and the pyramid's
    # replicated borders): they must clear a higher bar.
    ring = min(cfg.border_blocks, (min(local.shape) - 1) // 2)
    if ring > 0:
        inner = np.zeros(local.shape, bool)
        inner[ring:-ring, ring:-ring] = True
        local[~inner] *= cfg.border_ratio
    local = np.where(near, cfg.track_ratio * local, local)
    significant = trusted & (tested > local)
    if change is not None:
        # The peak, over what the blocks around show: a block whose content the ego-motion
        # already explains has not changed more than the local noise and texture make it.
        candidates = trusted & (plain > local)
        ratio = _change_ratio(change.peak, candidates, change.typical)
        bar = np.where(near, cfg.track_ratio * cfg.change_ratio, cfg.change_ratio)
        # A block that changed a lot holds something of its own (a small object over an
        # edge of the background): its structure tensor is the background's, not the object's,
        # so its plain speed counts. Not when the tested speed is far below the bar: an edge
        # sliding along itself (its match slips along it) changes a lot too where it borders
        # bright sky, yet its residual lies almost all along the edge.
        own = candidates & (ratio > _OWN_CHANGE * bar)
        if cfg.own_change_speed_ratio > 0:
            own &= tested > cfg.own_change_speed_ratio * local
        significant = (significant | own) & (ratio > bar)
    n_sig = int(significant.sum())
    if n_sig == 0:
        return (), threshold, state, res
    if n_sig > cfg.max_area_fraction * significant.size:
        # Most of the frame "moves": the ego-motion fit failed, not a swarm of birds.
        return (), threshold, state, res
    excess = np.maximum(tested, np.where(significant & ~(tested > local), plain, 0.0)) / local
    return _objects(flow, res, significant, excess, gx=gx, gy=gy), threshold, state, res


def present_at_tracks(
    flow: FlowField,
    res: Residual,
    change: Change,
    cfg: DetectConfig,
    *,
    focus: Sequence[Focus],
    objects: Sequence[Detection],
) -> tuple[Detection, ...]:
    """Where confirmed tracks (``focus``: their predicted positions) that no detection of this
    frame (``objects``) is near still show in the motion-compensated difference: the blocks
    around each prediction (inner blocks, their content in view before) that changed
    ``cfg.presence_ratio`` times what the blocks around them show, and by
    ``cfg.presence_min_change`` grey levels, 8-connected (cue "change").

    A slow or faint object over texture (a bird gliding over a field) drags the flow of its
    blocks only partly along: its residual falls below the threshold in many frames while the
    difference still shows it there, where the track expects it. Only a confirmed track's
    presence: the difference alone (a misregistered edge changes as much) starts nothing.
    """
    if cfg.presence_ratio <= 0 or not focus:
        return ()
    free = [
        f
        for f in focus
        if not any(
            abs(o.center_px[0] - f.x_px) <= f.radius_px
            and abs(o.center_px[1] - f.y_px) <= f.radius_px
            for o in objects
        )
    ]
    if not free:
        return ()
    gx, gy = _centres(flow)
    where = _focus_mask(free, gx, gy) & res.in_view
    where[0, :] = where[-1, :] = False
    where[:, 0] = where[:, -1] = False
    where &= change.peak > cfg.presence_min_change
    if not where.any():
        return ()
    ratio = _change_ratio(change.peak, where, change.typical)
    present = where & (ratio > cfg.presence_ratio)
    if not present.any():
        return ()
    found = _objects(flow, res, present, ratio / cfg.presence_ratio, gx=gx, gy=gy)
    return tuple(replace(o, cue="change") for o in found)


def _against_the_rest(res: Residual, trusted: NDArray[np.bool_]) -> Residual:
    """The residual where the ego-motion could not be fitted, each patch of trusted blocks
    (8-connected, one block's gap bridged) taken against the median residual of the trusted
    blocks outside it, where at least ``_REST_MIN_BLOCKS`` are; else as it is.

    The residual is then against a held or no motion. A sparse textured background (wisps of
    cloud under a pan: too few blocks, and too noisy, for a fit) would be all "objects"; taken
    against the rest of it, it keeps still, and an object moves by what it moves against it.
    A lone object on blank sky has no rest and keeps its residual."""
    if int(trusted.sum()) <= _REST_MIN_BLOCKS:
        return res
    joined = cv2.dilate(trusted.astype(np.uint8), np.ones((3, 3), np.uint8))
    count, labels = cv2.connectedComponents(joined, connectivity=8)
    patch = np.where(trusted, labels, 0)
    ru, rv = res.u.copy(), res.v.copy()
    for label in range(1, count):
        own = patch == label
        rest = trusted & ~own
        if int(rest.sum()) < _REST_MIN_BLOCKS:
            continue
        ru[own] -= np.float32(median(res.u[rest]))
        rv[own] -= np.float32(median(res.v[rest]))
    return Residual(ru, rv, np.hypot(ru, rv).astype(np.float32), res.in_view)


def _objects(
    flow: FlowField,
    res: Residual,
    significant: NDArray[np.bool_],
    excess: F32,
    *,
    gx: F32,
    gy: F32,
) -> tuple[Detection, ...]:
    """8-connected components of the significant blocks, their statistics by bincount.

    The centre is the mean of the block centres weighted by how far each block's tested speed
    exceeds half the threshold, over the component and the blocks around it: as an object
    crosses from one block into the next, the next one's residual rises before it is
    significant, and the centre follows it smoothly instead of jumping by a block.
    """
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        significant.astype(np.uint8), connectivity=8
    )
    lab = labels[significant]
    ex = excess[significant].astype(np.float64)
    wts = ex * np.maximum(flow.weight[significant], 1e-6)
    sw, su, sv, se = (
        np.bincount(lab, weights=q, minlength=count)
        for q in (wts, wts * res.u[significant], wts * res.v[significant], ex)
    )
    around = cv2.dilate(labels.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
    around[significant] = labels[significant]
    soft = np.clip(excess - _CENTRE_FLOOR, 0.0, None) * np.maximum(flow.weight, 1e-6)
    ring = around > 0
    lab2 = around[ring]
    cw, cx_sum, cy_sum = (
        np.bincount(lab2, weights=q[ring], minlength=count) for q in (soft, soft * gx, soft * gy)
    )
    h, w = flow.frame_shape
    b = flow.block_px
    objects = []
    for label in range(1, count):
        c0, r0, nc, nr, area = (int(x) for x in stats[label])
        x0, y0 = c0 * b, r0 * b
        x1, y1 = min((c0 + nc) * b, w), min((r0 + nr) * b, h)
        cx, cy = cx_sum[label] / cw[label], cy_sum[label] / cw[label]
        vx, vy = float(su[label] / sw[label]), float(sv[label] / sw[label])
        objects.append(
            Detection(
                bbox_px=(x0, y0, x1 - x0, y1 - y0),
                center_px=(float(min(max(cx, 0.0), w - 1.0)), float(min(max(cy, 0.0), h - 1.0))),
                velocity_px_per_frame=(vx, vy),
                direction_deg=float(np.degrees(np.arctan2(vy, vx))),
                area_blocks=area,
                score=float(se[label] / area),
            )
        )
    return tuple(objects)
