"""The perceive stage: tracks out per flow field, detections and tracks to the flight recorder."""

from __future__ import annotations

import asyncio
import json

from stagekit import TIMEOUT_S, Deps, flow_field

from service.channels import LatestChannel
from service.config import VisionConfig
from service.messages import FlowField, Tracks
from service.recorder import FlightRecorder
from service.stages import perceive
from service.vision.pipeline import Perceiver


async def test_tracks_are_published_and_recorded(deps: Deps, recording: FlightRecorder) -> None:
    """Each flow field gives one Tracks; detections and tracks land in the recorder's JSONL."""
    flows: LatestChannel[FlowField] = LatestChannel("flows")
    tracks: LatestChannel[Tracks] = LatestChannel("tracks")
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        tg.create_task(
            perceive.run(
                flows,
                tracks,
                Perceiver(VisionConfig()),
                heartbeat=deps.heartbeat,
                metrics=deps.metrics,
                recorder=recording,
            )
        )
        for i, valid in enumerate((False, True, True)):
            flows.put(flow_field(i, 1.0 + i / 30, valid=valid))
            out = await tracks.get()
            assert out.frame_id == i
            assert out.valid is valid
            assert out.tracks == ()  # a motionless field has nothing moving in it
        flows.close()
    assert tracks.statistics().closed
    assert deps.heartbeat.snapshot()["perceive"].frames == 3
    path = recording.path
    assert path is not None
    recording.close()
    kinds = [json.loads(line)["type"] for line in path.read_text().splitlines()]
    assert kinds.count("detections") == 3
    assert kinds.count("tracks") == 3
