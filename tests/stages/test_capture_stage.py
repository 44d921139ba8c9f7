"""The capture stage: frames in order into the latest-wins channel, intake stops on request."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any

import pytest
from stagekit import TIMEOUT_S, Deps, EndlessSource, ListSource, frame

from service.camera.sources import FrameSource
from service.channels import ChannelClosed, LatestChannel
from service.errors import SourceError
from service.messages import Frame
from service.stages import capture


def _capture(
    source: FrameSource, out: LatestChannel[Frame], deps: Deps, *, stop: asyncio.Event
) -> Coroutine[Any, Any, None]:
    return capture.run(
        source,
        out,
        stop=stop,
        heartbeat=deps.heartbeat,
        status=deps.status,
        metrics=deps.metrics,
        recorder=deps.recorder,
    )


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
        await _capture(source, out, deps, stop=asyncio.Event())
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
        tg.create_task(_capture(source, out, deps, stop=stop))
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


class FailingSource(ListSource):
    """Reads its frames, then raises ``error`` (setting ``stop_first`` before, if given)."""

    def __init__(self, error: Exception, stop_first: asyncio.Event | None = None) -> None:
        super().__init__([frame(0, 10.0)])
        self.error = error
        self.stop_first = stop_first

    def read(self) -> Frame | None:
        if self.reads:
            if self.stop_first is not None:
                self.stop_first.set()
            raise self.error
        return super().read()


async def test_a_failing_read_closes_the_source_and_raises(deps: Deps) -> None:
    """A camera that fails mid-run is a fault of the stage; its source is closed at once."""
    source = FailingSource(SourceError("camera: gone"))
    out: LatestChannel[Frame] = LatestChannel("frames")
    with pytest.raises(SourceError, match="camera: gone"):
        async with asyncio.timeout(TIMEOUT_S):
            await _capture(source, out, deps, stop=asyncio.Event())
    assert source.closed
    assert out.statistics().closed


async def test_a_camera_failing_during_the_shutdown_is_no_fault(deps: Deps) -> None:
    """A source error once stop is set (the camera went down with the service) ends the stage
    quietly, the source closed."""
    stop = asyncio.Event()
    source = FailingSource(SourceError("camera: gone"), stop_first=stop)
    out: LatestChannel[Frame] = LatestChannel("frames")
    async with asyncio.timeout(TIMEOUT_S):
        await _capture(source, out, deps, stop=stop)
    assert source.closed
    assert out.statistics().closed
