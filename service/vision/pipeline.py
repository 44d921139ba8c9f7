"""The vision core end to end: frame -> flow field -> ego-motion -> detections -> tracks.

Two small stateful steps, one per pipeline stage (flow, perceive), each holding only what the
next frame needs (the previous working image, flow and ego-motion; the moving averages and
tracks). Both are synchronous and do no I/O; ``Pipeline`` chains them for offline use (detect,
evaluate).

The flow step also fits the ego-motion and measures the motion-compensated frame difference
(the previous working image warped by the ego-motion against the current one): the block flow
alone cannot tell a block that moves from a block whose match is ambiguous (repetitive
texture, an edge, low contrast), but a block the ego-motion already explains does not change.
Both travel with the flow field as a ``CompensatedFlow``; a plain ``FlowField`` still works
(the perceive step fits the ego-motion itself and detects on the flow alone).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields, replace
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import EgoMotionConfig, VisionConfig
from service.errors import FrameError
from service.messages import Detection, Detections, EgoMotion, FlowField, Tracks
from service.vision import kernels
from service.vision.appearance import Candidate, WatchState, find_candidates, watch
from service.vision.blockflow import (
    BlockFlow,
    EdgeNormals,
    block_centers,
    block_flow,
    edge_normals,
    rescan,
)
from service.vision.detect import (
    Change,
    DetectorState,
    Focus,
    Residual,
    change_per_block,
    change_ratio,
    detect,
    present_at_tracks,
)
from service.vision.egomotion import Pinhole, fit_egomotion, no_motion
from service.vision.extent import block_size_px, refine_extent
from service.vision.frames import to_gray
from service.vision.numeric import inverse
from service.vision.prefilter import prefilter
from service.vision.track import TrackerState, predicted_centers, update

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


class Camera(Protocol):
    """A camera's intrinsics (e.g. ``service.decision.geometry.CameraModel``), rescalable to the
    frames actually delivered."""

    @property
    def fx_px(self) -> float: ...
    @property
    def fy_px(self) -> float: ...
    @property
    def cx_px(self) -> float: ...
    @property
    def cy_px(self) -> float: ...
    def scaled_to(self, frame_shape: tuple[int, int]) -> Camera: ...


def _pinhole(camera: Camera | None, frame_shape: tuple[int, int]) -> Pinhole | None:
    if camera is None:
        return None
    c = camera.scaled_to(frame_shape)
    return (c.fx_px, c.fy_px, c.cx_px, c.cy_px)


@dataclass(frozen=True, slots=True)
class CompensatedFlow(FlowField):
    """A flow field with the ego-motion fitted to it and the motion-compensated difference.

    ``change`` is |current - previous warped by ``ego.matrix``| on the working image (grey
    levels, ``change_scale`` input pixels per pixel); None on the first frame. ``tensor`` is
    each block's structure tensor (the directions its texture fixes the flow in: an edge only
    across itself). ``gray`` is the input frame in grey levels, for the extent of detections.
    """

    ego: EgoMotion | None = None
    change: F32 | None = None
    change_scale: float = 1.0
    change_blocks: Change | None = None  # ``change`` per block (the detector's measure)
    tensor: F32 | None = None  # (rows, cols, 3): per block mean of gx*gx, gx*gy, gy*gy
    gray: NDArray[np.uint8] | None = None  # (H, W) input frame


class _EgoFilter:
    """Fits the ego-motion frame by frame and decides what motion detection assumes.

    A failed fit (open sky, a blurred frame) is reported as such (``valid`` False) but carries
    the last valid motion for ``hold_frames`` frames (the camera's motion is smooth), then the
    identity: a camera on blank sky sees nothing it could compensate.
    """

    def __init__(self, cfg: EgoMotionConfig, camera: Camera | None = None) -> None:
        self._cfg = cfg
        self._camera = camera
        self._held: F64 | None = None
        self._since_valid = 0

    def reset(self) -> None:
        self._held = None
        self._since_valid = 0

    def fit(self, flow: FlowField, edges: EdgeNormals | None = None) -> EgoMotion:
        h, w = flow.frame_shape
        hold = self._cfg.hold_frames
        prior = self._held if self._since_valid <= hold else None
        ego = fit_egomotion(
            flow.u_px,
            flow.v_px,
            flow.weight,
            flow.centers_x_px,
            flow.centers_y_px,
            self._cfg,
            norm_px=0.5 * float(np.hypot(h, w)),
            prior=prior,
            camera=_pinhole(self._camera, (h, w)),
            edges=edges,
        )
        if ego.valid:
            self._held, self._since_valid = ego.matrix, 0
            return ego
        self._since_valid += 1
        if self._held is not None and self._since_valid <= hold:
            return EgoMotion(ego.model, self._held, False, ego.support, ego.rms_residual_px)
        return ego


class FlowEstimator:
    """Prefilter, block flow, ego-motion and compensated difference of each frame.

    ``camera``: the intrinsics of the camera that films, where known (they let the ego-motion
    fit use a pure rotation: ``fit_egomotion``); rescaled to the frames' size.
    """

    def __init__(self, cfg: VisionConfig, camera: Camera | None = None) -> None:
        self._cfg = cfg
        self._prev: F32 | None = None
        self._shape: tuple[int, ...] | None = None
        self._last: BlockFlow | None = None
        self._predicted: F32 | None = None
        self._ego = _EgoFilter(cfg.egomotion, camera)
        self._scale = 1.0

    def reset(self) -> None:
        """Forget the previous frame (after a camera reconnect or a size change by the user)."""
        self._prev = None
        self._shape = None
        self._last = None
        self._predicted = None
        self._ego.reset()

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
            return _empty_flow(
                frame_id, t_capture, (h, w), pre.image.shape, block_px=fc.block_px, scale=pre.scale
            )
        last = self._last
        bf = block_flow(
            self._prev,
            pre.image,
            fc,
            prior=last.vectors if last is not None else None,
            predicted=self._predicted,
            prev_pyramid=last.pyramid if last is not None else None,
        )
        field = _to_field(bf, frame_id, t_capture, (h, w), pre.scale)
        edges = None
        if self._cfg.egomotion.edges:  # their normal flow in input-frame px, as the field's
            edges = edge_normals(bf, fc, self._cfg.egomotion.min_weight)
            edges = replace(edges, normal=edges.normal * np.float32(pre.scale))
        ego = self._ego.fit(field, edges)
        change = _compensated_difference(self._prev, pre.image, ego.matrix, pre.scale)
        blocks = change_per_block(change, bf.u.shape, bf.block_px)
        predicted = _working_prediction(bf, ego.matrix, pre.scale)
        if fc.rescan_radius_px > 0:
            unexplained = _unexplained(blocks, self._cfg.detect.change_ratio, fc.rescan_blocks)
            if unexplained.size:
                bf = rescan(
                    self._prev, pre.image, bf, predicted, unexplained,
                    radius=fc.rescan_radius_px, cfg=fc,
                )  # fmt: skip
                field = _to_field(bf, frame_id, t_capture, (h, w), pre.scale)
        self._predicted = predicted if ego.valid else None
        self._prev = pre.image
        self._last = bf
        return CompensatedFlow(
            **{f.name: getattr(field, f.name) for f in fields(field)},
            ego=ego,
            change=change,
            change_scale=pre.scale,
            change_blocks=blocks,
            tensor=bf.tensor,
            gray=gray,
        )


def _working_matrix(matrix: F64, scale: float) -> F64:
    """An input-pixel map as a working-pixel one (pixel centres scale about -0.5)."""
    s = np.array([[scale, 0.0, 0.5 * scale - 0.5], [0.0, scale, 0.5 * scale - 0.5], [0, 0, 1.0]])
    return np.asarray(inverse(s) @ matrix @ s, np.float64)


def _compensated_difference(prev: F32, cur: F32, matrix: F64, scale: float) -> F32:
    """|cur - prev warped by the ego-motion| (working image, grey levels)."""
    hw = _working_matrix(matrix, scale)
    warped = cv2.warpPerspective(
        prev,
        hw,
        (cur.shape[1], cur.shape[0]),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.asarray(cv2.absdiff(cur, warped, dst=warped), np.float32)  # in place: less memory


def _working_prediction(bf: BlockFlow, matrix: F64, scale: float) -> F32:
    """The ego-motion as per-block flow on the working grid: where the rescan looks, and the
    next frame's global-motion candidate (the camera's motion changes little between frames)."""
    xs, ys = _working_centers(bf.shape, bf.block_px)
    return kernels.model_flow_field(_working_matrix(matrix, scale), xs, ys)


@functools.lru_cache(maxsize=8)
def _working_centers(work_shape: tuple[int, int], block_px: int) -> tuple[F64, F64]:
    """The block centres (x of each column, y of each row) in working pixels, float64 (a memo:
    the sizes repeat; read-only)."""
    xs, ys = (c.astype(np.float64) for c in block_centers(*work_shape, block_px))
    xs.flags.writeable = ys.flags.writeable = False
    return xs, ys


def _unexplained(blocks: Change, bar: float, most: int) -> NDArray[np.intp]:
    """Flat indices of the inner blocks (content enters at the edge) whose change stands out
    by ``bar`` (0: none), the most changed first, at most ``most``."""
    if bar <= 0:
        return np.zeros(0, np.intp)
    ratio = change_ratio(blocks, above=bar)
    ratio[0, :] = ratio[-1, :] = 0.0
    ratio[:, 0] = ratio[:, -1] = 0.0
    flat = ratio.ravel()
    idx = np.flatnonzero(flat > bar)
    return np.asarray(idx[np.argsort(-flat[idx], kind="stable")][:most], np.intp)


def _to_field(
    bf: BlockFlow, frame_id: int, t: float, shape: tuple[int, int], scale: float
) -> FlowField:
    xs, ys = _input_centers(bf.shape, bf.block_px, shape, scale)
    return FlowField(
        frame_id=frame_id,
        t_capture=t,
        valid=True,
        u_px=(bf.u * scale).astype(np.float32),
        v_px=(bf.v * scale).astype(np.float32),
        weight=bf.weight,
        centers_x_px=xs,
        centers_y_px=ys,
        block_px=int(bf.block_px * scale),
        frame_shape=shape,
        sad=bf.sad,
    )


@functools.lru_cache(maxsize=8)
def _input_centers(
    work_shape: tuple[int, int], block_px: int, shape: tuple[int, int], scale: float
) -> tuple[F32, F32]:
    """The block centres (x of each column, y of each row) in input-frame pixels, within the
    frame (a memo: the sizes repeat; read-only)."""
    hs, ws = work_shape
    xs, ys = block_centers(hs, ws, block_px)

    # Working-image coordinates to input-frame pixels: pixel centres scale about -0.5.
    def to_input(c: F32, size: int) -> F32:
        out = np.minimum(((c + 0.5) * scale - 0.5).astype(np.float32), size - 1)
        out = out.astype(np.float32)
        out.flags.writeable = False
        return out

    return to_input(xs, shape[1]), to_input(ys, shape[0])


def _empty_flow(
    frame_id: int,
    t: float,
    shape: tuple[int, int],
    work_shape: tuple[int, ...],
    *,
    block_px: int,
    scale: float,
) -> FlowField:
    hs, ws = work_shape
    rows, cols = -(-hs // block_px), -(-ws // block_px)
    zeros = np.zeros((rows, cols), np.float32)
    bf = BlockFlow(zeros, zeros, zeros, zeros, block_px, (hs, ws))
    field = _to_field(bf, frame_id, t, shape, scale)
    return FlowField(**{**{f.name: getattr(field, f.name) for f in fields(field)}, "valid": False})


@dataclass(frozen=True, slots=True)
class Perception:
    """Everything the perceive step produced for one frame."""

    detections: Detections
    tracks: Tracks
    residual: Residual | None


class Perceiver:
    """Ego-motion, detection and tracking over successive flow fields.

    Takes the ego-motion and the compensated difference from a ``CompensatedFlow``; fits the
    ego-motion itself from a plain ``FlowField`` (and detects on the flow alone).
    """

    def __init__(self, cfg: VisionConfig, fps: float = 30.0, camera: Camera | None = None) -> None:
        self._cfg = cfg
        self._fps = fps
        self._det = DetectorState()
        self._trk = TrackerState()
        self._watch = WatchState()
        self._ego = _EgoFilter(cfg.egomotion, camera)

    def step(self, flow: FlowField) -> Perception:
        h, w = flow.frame_shape
        if not flow.valid:
            ego = no_motion(self._cfg.egomotion.model)
            dets = Detections(flow.frame_id, flow.t_capture, False, (), 0.0, ego, (h, w))
            self._trk, tracks = update(self._trk, (), self._cfg.track, fps=self._fps)
            self._watch = WatchState()
            return Perception(
                dets,
                Tracks(flow.frame_id, flow.t_capture, False, tracks, (h, w), False, self._fps),
                None,
            )
        change = None
        if isinstance(flow, CompensatedFlow) and flow.ego is not None:
            ego = flow.ego
            change = flow.change_blocks
        else:
            ego = self._ego.fit(flow)
        predicted = predicted_centers(self._trk, ego.matrix)
        focus = [
            Focus(x, y, 0.5 * t.size_px + flow.block_px)
            for t, (x, y) in zip(self._trk.tracks, predicted, strict=True)
            if t.confirmed
        ]
        tensor = flow.tensor if isinstance(flow, CompensatedFlow) else None
        objects, threshold, self._det, residual = detect(
            flow, ego, self._cfg.detect, self._det, focus=focus, change=change, tensor=tensor
        )
        gray = flow.gray if isinstance(flow, CompensatedFlow) else None
        dc = self._cfg.detect
        if dc.extent and gray is not None:
            objects = tuple(refine_extent(o, gray, flow.block_px, dc, change) for o in objects)
        else:
            objects = tuple(replace(o, size_px=block_size_px(o)) for o in objects)
        if change is not None and ego.valid:
            objects += present_at_tracks(flow, residual, change, dc, focus=focus, objects=objects)
        ac = self._cfg.appearance
        if ac.enabled and gray is not None:
            candidates = find_candidates(gray, ac)
            self._watch, spots = watch(
                self._watch,
                candidates,
                ac,
                fps=self._fps,
                ego=ego.matrix,
                axis_px=(0.5 * (w - 1), 0.5 * (h - 1)),
            )
            objects = tuple(_measured_by_spot(o, candidates) for o in objects)
            objects += tuple(d for d in spots if not _covered(d, objects))
        dets = Detections(flow.frame_id, flow.t_capture, True, objects, threshold, ego, (h, w))
        self._trk, tracks = update(
            self._trk, objects, self._cfg.track, fps=self._fps, ego=ego.matrix, predicted=predicted
        )
        return Perception(
            dets,
            Tracks(flow.frame_id, flow.t_capture, True, tracks, (h, w), ego.valid, self._fps),
            residual,
        )


def _measured_by_spot(det: Detection, candidates: tuple[Candidate, ...]) -> Detection:
    """A motion detection whose own pixels the extent could not tell from the background (no
    span) takes its centre, size and span from the one appearance candidate inside its blocks,
    if there is exactly one: the spot's measure holds astride the horizon and on pale sky; and
    one measure, whichever cue sees the object, keeps its growth rate from jumping. Where the
    extent did measure the object, its measure stands: over a multicopter's or an overtaken
    flyer's approach it grows more steadily than the spot's, which the line top-hat clips."""
    if det.span_px > 0.0:
        return det
    x, y, bw, bh = det.bbox_px
    inside = [
        c for c in candidates if x <= c.center_px[0] < x + bw and y <= c.center_px[1] < y + bh
    ]
    if len(inside) != 1:
        return det
    (c,) = inside
    return replace(
        det,
        center_px=c.center_px,
        size_px=c.size_px,
        span_px=c.span_px,
    )


def _covered(spot: Detection, objects: tuple[Detection, ...], margin_px: int = 4) -> bool:
    """The spot's centre lies in (or within ``margin_px`` of) a motion detection's box: the
    motion cue has it already."""
    x, y = spot.center_px
    return any(
        bx - margin_px <= x <= bx + bw + margin_px and by - margin_px <= y <= by + bh + margin_px
        for bx, by, bw, bh in (o.bbox_px for o in objects)
    )


class Pipeline:
    """Flow and perception chained, for offline detection and evaluation."""

    def __init__(self, cfg: VisionConfig, fps: float = 30.0, camera: Camera | None = None) -> None:
        self.flow = FlowEstimator(cfg, camera)
        self.perceive = Perceiver(cfg, fps, camera)

    def step(self, image: NDArray[np.generic], frame_id: int, t_capture: float) -> Perception:
        return self.perceive.step(self.flow.step(image, frame_id, t_capture))
