"""The capture stage: frames in order into the latest-wins channel, intake stops on request."""

from __future__ import annotations

import asyncio

from stagekit import TIMEOUT_S, Deps, EndlessSource, ListSource, frame

from service.channels import ChannelClosed, LatestChannel
from service.messages import Frame
from service.stages import capture


async def test_a_finite_source_is_published_then_the_channel_closes(deps: Deps) -> None:
    """Every frame goes out stamped as read; at the end the channel closes and the source too."""
    frames = [frame(i, 10.0 + i / 30) for i in range(3)]
    source = ListSource(frames)
    out: LatestChannel[Frame] = LatestChannel("frames")
    got: list[Frame] = []

    async def consume() -> None:
        got.extend([f async for f in out])

    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        tg.create_task(consume())
        await capture.run(
            source,
            out,
            stop=asyncio.Event(),
            heartbeat=deps.heartbeat,
            status=deps.status,
            metrics=deps.metrics,
            recorder=deps.recorder,
        )
    stats = out.statistics()
    assert stats.closed
    assert stats.put == 3
    ids = [f.frame_id for f in got]
    assert ids == sorted(ids)
    assert ids[-1] == 2
    assert len(ids) + stats.dropped == 3
    assert deps.heartbeat.snapshot()["capture"].frames == 3
    assert deps.status.last_frame_s == frames[-1].t_capture
    assert deps.status.camera_up
    assert source.closed


async def test_stop_ends_intake_and_closes_the_channel(deps: Deps) -> None:
    """Once stop is set no frame is published and the source is closed."""
    source = EndlessSource()
    out: LatestChannel[Frame] = LatestChannel("frames")
    stop = asyncio.Event()
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        tg.create_task(
            capture.run(
                source,
                out,
                stop=stop,
                heartbeat=deps.heartbeat,
                status=deps.status,
                metrics=deps.metrics,
                recorder=deps.recorder,
            )
        )
        first = await out.get()
        stop.set()
    assert first.frame_id == 0
    put = out.statistics().put
    assert out.statistics().closed
    assert source.closed
    while True:  # whatever was left in the channel is all there is
        try:
            out.get_nowait()
        except ChannelClosed:
            break
    assert out.statistics().put == put
