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
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import DetectConfig
from service.messages import Detection, EgoMotion, FlowField
from service.vision.egomotion import predict

F32 = NDArray[np.float32]
_MIN_COVERAGE = 0.9  # of a block's source pixels inside the previous frame, by the ego-motion
_CENTRE_FLOOR = 0.5  # of the threshold: blocks below it do not pull an object's centre


@dataclass(frozen=True, slots=True)
class DetectorState:
    """Moving averages of the tested-speed statistics (px/frame); ``frames`` that fed them."""

    mu: float = 0.0
    sigma: float = 0.0
    frames: int = 0


@dataclass(frozen=True, slots=True)
class Residual:
    """Residual flow per block: what moves differently from the camera's own motion."""

    u: F32
    v: F32
    speed: F32


@dataclass(frozen=True, slots=True)
class Focus:
    """Where a track is expected in this frame: blocks within ``radius_px`` get the lower
    threshold and stay out of the statistics."""

    x_px: float
    y_px: float
    radius_px: float


def residual_flow(flow: FlowField, ego: EgoMotion) -> Residual:
    """Measured minus predicted flow at every block centre (input-frame px/frame)."""
    gx, gy = np.meshgrid(flow.centers_x_px, flow.centers_y_px)
    pu, pv = predict(ego.matrix, gx, gy)
    ru = (flow.u_px - pu).astype(np.float32)
    rv = (flow.v_px - pv).astype(np.float32)
    return Residual(ru, rv, np.hypot(ru, rv).astype(np.float32))


def _in_view(flow: FlowField, res: Residual, gx: F32, gy: F32) -> NDArray[np.bool_]:
    """Blocks whose content was (nearly all) inside the previous frame, by the ego-motion."""
    h, w = flow.frame_shape
    half = 0.5 * flow.block_px
    # Source of the block under the predicted motion: x - (measured - residual).
    sx = gx - (flow.u_px - res.u)
    sy = gy - (flow.v_px - res.v)
    ox = np.clip(sx + half - (w - 0.5), 0.0, None) + np.clip(-0.5 - (sx - half), 0.0, None)
    oy = np.clip(sy + half - (h - 0.5), 0.0, None) + np.clip(-0.5 - (sy - half), 0.0, None)
    side = float(flow.block_px)
    covered = np.clip(1.0 - ox / side, 0.0, 1.0) * np.clip(1.0 - oy / side, 0.0, 1.0)
    return np.asarray(covered >= _MIN_COVERAGE)


def _focus_mask(focus: Sequence[Focus], gx: F32, gy: F32) -> NDArray[np.bool_]:
    mask = np.zeros(gx.shape, bool)
    for f in focus:
        mask |= (np.abs(gx - f.x_px) <= f.radius_px) & (np.abs(gy - f.y_px) <= f.radius_px)
    return mask


def _update_stats(sample: F32, cfg: DetectConfig, state: DetectorState) -> DetectorState:
    """Blend this frame's median and MAD into the moving averages, by how much it can tell."""
    n = sample.size
    if n < 4:
        return state
    med = float(np.median(sample))
    mad = float(np.median(np.abs(sample - med))) * 1.4826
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
) -> tuple[tuple[Detection, ...], float, DetectorState, Residual]:
    """Objects in one frame, the threshold used (px/frame) and the updated statistics.

    ``ego.matrix`` is used whether or not ``ego.valid``: the caller decides what motion to
    assume when the fit fails (the last valid one, or none).
    """
    res = residual_flow(flow, ego)
    gx, gy = np.meshgrid(flow.centers_x_px, flow.centers_y_px)
    weight = flow.weight
    tested = res.speed * np.clip(weight / cfg.full_weight, 0.0, 1.0)
    trusted = (weight >= cfg.min_weight) & _in_view(flow, res, gx, gy)
    near = _focus_mask(focus, gx, gy) if focus else np.zeros(weight.shape, bool)
    state = _update_stats(tested[trusted & ~near], cfg, state)
    mu, sigma = (state.mu, state.sigma) if state.frames else (cfg.prior_mu, cfg.prior_sigma)
    threshold = max(abs(mu) + cfg.k_sigma * sigma, cfg.min_speed_px_per_frame)
    local = np.full(weight.shape, threshold, np.float32)
    # The outermost blocks match worst (content entering, the prefilter's and the pyramid's
    # replicated borders): they must clear a higher bar.
    local[[0, -1], :] *= cfg.border_ratio
    local[:, [0, -1]] *= cfg.border_ratio
    local = np.where(near, cfg.track_ratio * local, local)
    significant = trusted & (tested > local)
    n_sig = int(significant.sum())
    if n_sig == 0:
        return (), threshold, state, res
    if n_sig > cfg.max_area_fraction * significant.size:
        # Most of the frame "moves": the ego-motion fit failed, not a swarm of birds.
        return (), threshold, state, res
    return _objects(flow, res, significant, tested / local, gx, gy), threshold, state, res


def _objects(
    flow: FlowField,
    res: Residual,
    significant: NDArray[np.bool_],
    excess: F32,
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
        np.bincount(lab2, weights=q[ring], minlength=count)
        for q in (soft, soft * gx, soft * gy)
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
