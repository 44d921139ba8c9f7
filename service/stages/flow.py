"""The flow stage: block optical flow of each frame against the previous one, off the loop.

Two frames further apart than ``gap_s`` (the camera was lost, or stalled) or of different sizes
(it came back in another mode) are no pair: the estimator starts afresh and that frame's flow is
invalid, instead of a flow field made of two unrelated images.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import structlog
from numpy.typing import NDArray

from service.channels import Heartbeat, LatestChannel
from service.health import Metrics
from service.messages import FlowField, Frame
from service.stages import offload

log = structlog.get_logger(__name__)

STAGE = "flow"


class FlowStep(Protocol):
    """What the stage needs of ``vision.pipeline.FlowEstimator``."""

    def reset(self) -> None: ...

    def step(self, image: NDArray[np.generic], frame_id: int, t_capture: float) -> FlowField: ...


async def run(
    frames_in: LatestChannel[Frame],
    flows_out: LatestChannel[FlowField],
    estimator: FlowStep,
    *,
    gap_s: float,
    heartbeat: Heartbeat,
    metrics: Metrics,
) -> None:
    """Flow of every frame taken from ``frames_in`` until it closes; then close ``flows_out``."""
    previous: Frame | None = None
    try:
        async for frame in frames_in:
            if previous is not None and (
                frame.t_capture - previous.t_capture > gap_s
                or frame.image.shape != previous.image.shape
            ):
                log.info(
                    "flow_reset",
                    frame_id=frame.frame_id,
                    gap_s=round(frame.t_capture - previous.t_capture, 3),
                    shape=frame.image.shape,
                )
                estimator.reset()
            previous = frame
            flow = await offload(
                metrics, STAGE, estimator.step, frame.image, frame.frame_id, frame.t_capture
            )
            if not frame.valid:
                flow = dataclasses.replace(flow, valid=False)
            flows_out.put(flow)
            heartbeat.beat(STAGE)
    finally:
        flows_out.close()
