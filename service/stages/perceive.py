"""The perceive stage: ego-motion, detection and tracking of each flow field, off the loop."""

from __future__ import annotations

from typing import Protocol

from service.channels import Heartbeat, LatestChannel
from service.health import Metrics
from service.messages import FlowField, Tracks
from service.recorder import FlightRecorder
from service.stages import offload
from service.vision.pipeline import Perception

STAGE = "perceive"


class PerceiveStep(Protocol):
    """What the stage needs of ``vision.pipeline.Perceiver``."""

    def step(self, flow: FlowField) -> Perception: ...


async def run(
    flows_in: LatestChannel[FlowField],
    tracks_out: LatestChannel[Tracks],
    perceiver: PerceiveStep,
    *,
    heartbeat: Heartbeat,
    metrics: Metrics,
    recorder: FlightRecorder,
) -> None:
    """Tracks of every flow field taken from ``flows_in`` until it closes; then close."""
    try:
        async for flow in flows_in:
            perception = await offload(metrics, STAGE, perceiver.step, flow)
            tracks = perception.tracks
            tracks_out.put(tracks)
            metrics.detections(len(perception.detections.objects))
            metrics.set_confirmed_tracks(sum(t.confirmed for t in tracks.tracks))
            recorder.record("detections", perception.detections)
            recorder.record("tracks", tracks)
            heartbeat.beat(STAGE)
    finally:
        tracks_out.close()
