"""Moving-object detection on the residual flow (the paper's eq. 4 and clustering).

A block is significant when its residual speed (measured minus ego-motion) exceeds
T_V = |mu| + K sigma, where mu and sigma are moving averages of the residual speed statistics
over trustworthy blocks. Significant blocks merge by 8-connectivity into objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import DetectConfig
from service.messages import Detection, EgoMotion, FlowField
from service.vision.egomotion import predict

F32 = NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class DetectorState:
    """Moving averages of the residual speed statistics (px/frame)."""

    mu: float = 0.0
    sigma: float = 0.0
    frames: int = 0


@dataclass(frozen=True, slots=True)
class Residual:
    """Residual flow per block: what moves differently from the camera's own motion."""

    u: F32
    v: F32
    speed: F32


def residual_flow(flow: FlowField, ego: EgoMotion) -> Residual:
    """Measured minus predicted flow at every block centre (input-frame px/frame)."""
    gx, gy = np.meshgrid(flow.centers_x_px, flow.centers_y_px)
    pu, pv = predict(ego.matrix, gx, gy)
    ru = (flow.u_px - pu).astype(np.float32)
    rv = (flow.v_px - pv).astype(np.float32)
    return Residual(ru, rv, np.hypot(ru, rv).astype(np.float32))


def detect(
    flow: FlowField, ego: EgoMotion, cfg: DetectConfig, state: DetectorState
) -> tuple[tuple[Detection, ...], float, DetectorState, Residual]:
    """Objects in one frame, the threshold used (px/frame) and the updated statistics."""
    res = residual_flow(flow, ego)
    trusted = flow.weight >= cfg.min_weight
    speeds = res.speed[trusted]
    if speeds.size >= 4:
        # Robust per-frame statistics (median, MAD) so the objects themselves do not inflate
        # sigma; the moving averages then carry them across frames (eq. 4).
        med = float(np.median(speeds))
        mad = float(np.median(np.abs(speeds - med))) * 1.4826
        if state.frames == 0:
            mu, sigma = med, mad
        else:
            a = cfg.ma_alpha
            mu = (1.0 - a) * state.mu + a * med
            sigma = (1.0 - a) * state.sigma + a * mad
        state = DetectorState(mu, sigma, state.frames + 1)
    threshold = max(abs(state.mu) + cfg.k_sigma * state.sigma, cfg.min_speed_px_per_frame)
    if state.frames == 0:
        return (), threshold, state, res
    significant = trusted & (res.speed > threshold)
    n_sig = int(significant.sum())
    if n_sig == 0:
        return (), threshold, state, res
    if n_sig > cfg.max_area_fraction * significant.size:
        # Most of the frame "moves": the ego-motion fit failed, not a swarm of birds.
        return (), threshold, state, res
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        significant.astype(np.uint8), connectivity=8
    )
    h, w = flow.frame_shape
    b = flow.block_px
    gx, gy = np.meshgrid(flow.centers_x_px, flow.centers_y_px)
    objects = []
    for label in range(1, count):  # components, not blocks: a handful per frame at most
        c0, r0, nc, nr, area = (int(x) for x in stats[label])
        mask = labels == label
        excess = res.speed[mask] / threshold
        wts = excess * flow.weight[mask]
        cx = float(np.average(gx[mask], weights=wts))
        cy = float(np.average(gy[mask], weights=wts))
        vx = float(np.average(res.u[mask], weights=wts))
        vy = float(np.average(res.v[mask], weights=wts))
        x0, y0 = c0 * b, r0 * b
        x1, y1 = min((c0 + nc) * b, w), min((r0 + nr) * b, h)
        objects.append(
            Detection(
                bbox_px=(x0, y0, x1 - x0, y1 - y0),
                center_px=(min(max(cx, 0.0), w - 1.0), min(max(cy, 0.0), h - 1.0)),
                velocity_px_per_frame=(vx, vy),
                direction_deg=float(np.degrees(np.arctan2(vy, vx))),
                area_blocks=area,
                score=float(excess.mean()),
            )
        )
    return tuple(objects), threshold, state, res
