"""The vision core end to end: frame -> flow field -> ego-motion -> detections -> tracks.

Two small stateful steps, one per pipeline stage (flow, perceive), each holding only what the
next frame needs (the previous working image and flow; the moving averages and tracks). Both
are synchronous and do no I/O; ``Pipeline`` chains them for offline use (detect, evaluate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.config import EgoMotionConfig, VisionConfig
from service.errors import FrameError
from service.messages import Detections, EgoMotion, FlowField, Tracks
from service.vision.blockflow import BlockFlow, block_centers, block_flow
from service.vision.detect import DetectorState, Focus, Residual, detect
from service.vision.egomotion import fit_egomotion, no_motion, predict
from service.vision.frames import to_gray
from service.vision.prefilter import prefilter
from service.vision.track import TrackerState, predicted_centers, update

F32 = NDArray[np.float32]
_PREDICTION_FIT = EgoMotionConfig(model="affine", iterations=2)


class FlowEstimator:
    """Prefilter and block flow of each frame against the previous one."""

    def __init__(self, cfg: VisionConfig) -> None:
        self._cfg = cfg
        self._prev: F32 | None = None
        self._shape: tuple[int, ...] | None = None
        self._last: BlockFlow | None = None
        self._scale = 1.0

    def reset(self) -> None:
        """Forget the previous frame (after a camera reconnect or a size change by the user)."""
        self._prev = None
        self._shape = None
        self._last = None

    def step(self, image: NDArray[np.generic], frame_id: int, t_capture: float) -> FlowField:
        """Flow of this frame; the first frame (or the first after reset) gives ``valid`` False."""
        gray = to_gray(image, f"frame {frame_id}")
        if self._shape is not None and gray.shape != self._shape:
            raise FrameError(
                f"frame {frame_id}: size changed mid-stream from "
                f"{self._shape[1]}x{self._shape[0]} to {gray.shape[1]}x{gray.shape[0]}"
            )
        self._shape = gray.shape
        pre = prefilter(gray, self._cfg.prefilter, self._prev)
        self._scale = pre.scale
        fc = self._cfg.flow
        h, w = gray.shape
        if self._prev is None:
            self._prev = pre.image
            return _empty_flow(frame_id, t_capture, (h, w), pre.image.shape, fc.block_px, pre.scale)
        prior = predicted = None
        if self._last is not None:
            prior = self._last.vectors
            predicted = _global_prediction(self._last)
        bf = block_flow(self._prev, pre.image, fc, prior=prior, predicted=predicted)
        self._prev = pre.image
        self._last = bf
        return _to_field(bf, frame_id, t_capture, (h, w), pre.scale)


def _global_prediction(last: BlockFlow) -> F32 | None:
    """Last frame's flow smoothed into one affine motion: the prediction for this frame."""
    hs, ws = last.shape
    xs, ys = block_centers(hs, ws, last.block_px)
    ego = fit_egomotion(last.u, last.v, last.weight, xs, ys, _PREDICTION_FIT,
                        norm_px=0.5 * float(np.hypot(hs, ws)))
    if not ego.valid:
        return None
    gx, gy = np.meshgrid(xs, ys)
    pu, pv = predict(ego.matrix, gx, gy)
    return np.stack([pu, pv], axis=-1).astype(np.float32)


def _to_field(
    bf: BlockFlow, frame_id: int, t: float, shape: tuple[int, int], scale: float
) -> FlowField:
    hs, ws = bf.shape
    xs, ys = block_centers(hs, ws, bf.block_px)
    # Working-image coordinates to input-frame pixels: pixel centres scale about -0.5.
    to_input = lambda c: ((c + 0.5) * scale - 0.5).astype(np.float32)  # noqa: E731
    return FlowField(
        frame_id=frame_id,
        t_capture=t,
        valid=True,
        u_px=(bf.u * scale).astype(np.float32),
        v_px=(bf.v * scale).astype(np.float32),
        weight=bf.weight,
        centers_x_px=np.minimum(to_input(xs), shape[1] - 1).astype(np.float32),
        centers_y_px=np.minimum(to_input(ys), shape[0] - 1).astype(np.float32),
        block_px=int(bf.block_px * scale),
        frame_shape=shape,
        sad=bf.sad,
    )


def _empty_flow(
    frame_id: int,
    t: float,
    shape: tuple[int, int],
    work_shape: tuple[int, ...],
    block_px: int,
    scale: float,
) -> FlowField:
    hs, ws = work_shape
    rows, cols = -(-hs // block_px), -(-ws // block_px)
    zeros = np.zeros((rows, cols), np.float32)
    bf = BlockFlow(zeros, zeros, zeros, zeros, block_px, (hs, ws))
    field = _to_field(bf, frame_id, t, shape, scale)
    return FlowField(**{**{s: getattr(field, s) for s in field.__slots__}, "valid": False})


@dataclass(frozen=True, slots=True)
class Perception:
    """Everything the perceive step produced for one frame."""

    detections: Detections
    tracks: Tracks
    residual: Residual | None


class Perceiver:
    """Ego-motion, detection and tracking over successive flow fields.

    When the ego-motion fit fails (open sky, a blurred frame) detection goes on with the last
    valid motion for ``egomotion.hold_frames`` frames (the camera's motion is smooth), then
    with none (a camera on blank sky sees nothing it could compensate); the published
    ``EgoMotion`` keeps ``valid`` False either way, so the decision stage knows.
    """

    def __init__(self, cfg: VisionConfig, fps: float = 30.0) -> None:
        self._cfg = cfg
        self._fps = fps
        self._det = DetectorState()
        self._trk = TrackerState()
        self._held: NDArray[np.float64] | None = None  # last valid ego-motion matrix
        self._since_valid = 0

    def step(self, flow: FlowField) -> Perception:
        h, w = flow.frame_shape
        if not flow.valid:
            ego = no_motion(self._cfg.egomotion.model)
            dets = Detections(flow.frame_id, flow.t_capture, False, (), 0.0, ego, (h, w))
            self._trk, tracks = update(self._trk, (), self._cfg.track, fps=self._fps)
            return Perception(
                dets, Tracks(flow.frame_id, flow.t_capture, False, tracks, (h, w), False,
                             self._fps), None
            )
        hold = self._cfg.egomotion.hold_frames
        prior = self._held if self._since_valid <= hold else None
        ego = fit_egomotion(
            flow.u_px, flow.v_px, flow.weight, flow.centers_x_px, flow.centers_y_px,
            self._cfg.egomotion, norm_px=0.5 * float(np.hypot(h, w)), prior=prior,
        )
        if ego.valid:
            self._held, self._since_valid = ego.matrix, 0
        else:
            self._since_valid += 1
            used = self._held if self._held is not None and self._since_valid <= hold else None
            if used is not None:
                ego = EgoMotion(ego.model, used, False, ego.support, ego.rms_residual_px)
        focus = [
            Focus(x, y, 0.5 * t.size_px + flow.block_px)
            for t, (x, y) in zip(self._trk.tracks, predicted_centers(self._trk, ego.matrix),
                                 strict=True)
            if t.confirmed
        ]
        objects, threshold, self._det, residual = detect(
            flow, ego, self._cfg.detect, self._det, focus=focus
        )
        dets = Detections(flow.frame_id, flow.t_capture, True, objects, threshold, ego, (h, w))
        self._trk, tracks = update(self._trk, objects, self._cfg.track, fps=self._fps,
                                   ego=ego.matrix)
        return Perception(
            dets,
            Tracks(flow.frame_id, flow.t_capture, True, tracks, (h, w), ego.valid, self._fps),
            residual,
        )


class Pipeline:
    """Flow and perception chained, for offline detection and evaluation."""

    def __init__(self, cfg: VisionConfig, fps: float = 30.0) -> None:
        self.flow = FlowEstimator(cfg)
        self.perceive = Perceiver(cfg, fps)

    def step(self, image: NDArray[np.generic], frame_id: int, t_capture: float) -> Perception:
        return self.perceive.step(self.flow.step(image, frame_id, t_capture))
