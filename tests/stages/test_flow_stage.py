"""The flow stage: one flow per frame taken, drops counted under a slow stage, resets on gaps."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
from numpy.typing import NDArray
from stagekit import TIMEOUT_S, Deps, ListSource, flow_field, frame

from service.channels import LatestChannel
from service.messages import FlowField, Frame
from service.stages import capture, flow


class FakeEstimator:
    """Records its calls; ``hold`` (when given) blocks the first step until it is set."""

    def __init__(self, hold: threading.Event | None = None) -> None:
        self.hold = hold
        self.stepped: list[int] = []
        self.resets = 0
        self.started = threading.Event()

    def reset(self) -> None:
        self.resets += 1

    def step(self, image: NDArray[np.generic], frame_id: int, t_capture: float) -> FlowField:
        self.started.set()
        if self.hold is not None and not self.stepped:
            self.hold.wait(TIMEOUT_S)
        self.stepped.append(frame_id)
        return flow_field(frame_id, t_capture)


async def test_a_slow_stage_drops_frames_and_counts_them(deps: Deps) -> None:
    """While flow is busy, capture replaces unread frames: counted as drops, never queued."""
    n = 20
    source = ListSource([frame(i, i / 30) for i in range(n)])
    frames: LatestChannel[Frame] = LatestChannel("frames")
    flows: LatestChannel[FlowField] = LatestChannel("flows")
    hold = threading.Event()
    estimator = FakeEstimator(hold)
    async with asyncio.timeout(TIMEOUT_S):
        async with asyncio.TaskGroup() as tg:
            tg.create_task(
                flow.run(
                    frames,
                    flows,
                    estimator,
                    gap_s=1.0,
                    heartbeat=deps.heartbeat,
                    metrics=deps.metrics,
                )
            )
            await capture.run(
                source,
                frames,
                stop=asyncio.Event(),
                heartbeat=deps.heartbeat,
                status=deps.status,
                metrics=deps.metrics,
                recorder=deps.recorder,
            )
            # Every frame has been captured while flow was stuck on its first one.
            assert len(frames) <= 1
            hold.set()
    stats = frames.statistics()
    assert stats.put == n
    assert stats.dropped > 0
    assert stats.put == stats.got + stats.dropped + stats.size
    assert stats.size == 0  # the newest frame was processed, nothing is left behind
    assert estimator.stepped == sorted(estimator.stepped)
    assert estimator.stepped[-1] == n - 1
    assert len(estimator.stepped) == stats.got
    assert deps.heartbeat.snapshot()["flow"].frames == stats.got
    assert flows.statistics().closed


async def test_a_gap_or_a_size_change_resets_the_estimator(deps: Deps) -> None:
    """Frames further apart than gap_s, or of another size, are not paired."""
    frames: LatestChannel[Frame] = LatestChannel("frames")
    flows: LatestChannel[FlowField] = LatestChannel("flows")
    estimator = FakeEstimator()
    sequence = [frame(0, 0.0), frame(1, 0.5), frame(2, 2.0), frame(3, 2.03, shape=(24, 32))]
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        tg.create_task(
            flow.run(
                frames, flows, estimator, gap_s=1.0, heartbeat=deps.heartbeat, metrics=deps.metrics
            )
        )
        for f in sequence:
            frames.put(f)
            out = await flows.get()
            assert out.frame_id == f.frame_id
        frames.close()
    assert estimator.resets == 2
    assert estimator.stepped == [0, 1, 2, 3]
