"""Latest-wins and command channels, and the heartbeat registry."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.channels import (
    ChannelClosed,
    ChannelEmpty,
    CommandChannel,
    Heartbeat,
    LatestChannel,
)

TIMEOUT_S = 2.0


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


async def test_latest_wins() -> None:
    """Three puts before a get: the getter sees only the newest item."""
    channel: LatestChannel[int] = LatestChannel("flow")
    for item in (1, 2, 3):
        channel.put(item)
    async with asyncio.timeout(TIMEOUT_S):
        assert await channel.get() == 3
    stats = channel.statistics()
    assert (stats.put, stats.got, stats.dropped, stats.size, stats.max_size) == (3, 1, 2, 0, 1)


async def test_slow_consumer_drops_are_counted() -> None:
    """A consumer slower than its producer loses frames, and every loss is counted."""
    channel: LatestChannel[int] = LatestChannel("flow")
    received: list[int] = []

    async def consume() -> None:
        async for item in channel:
            received.append(item)
            for _ in range(3):  # three producer steps per item: the consumer is slower
                await asyncio.sleep(0)

    async def produce() -> None:
        for item in range(30):
            channel.put(item)
            await asyncio.sleep(0)
        channel.close()

    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        tg.create_task(consume())
        tg.create_task(produce())
    stats = channel.statistics()
    assert stats.dropped > 0
    assert received == sorted(received)  # never out of order
    assert received[-1] == 29  # the newest item is never the one dropped
    assert stats.put == stats.got + stats.dropped + stats.size == 30


async def test_close_wakes_getters() -> None:
    """Closing an empty channel ends every waiting get with ChannelClosed."""
    channel: LatestChannel[int] = LatestChannel("flow")

    async def waiter() -> str:
        try:
            await channel.get()
        except ChannelClosed:
            return "closed"
        return "item"

    async with asyncio.timeout(TIMEOUT_S):
        tasks = [asyncio.ensure_future(waiter()) for _ in range(2)]
        await asyncio.sleep(0)  # one loop pass: both tasks run to their first await
        assert channel.statistics().waiting_getters == 2
        channel.close()
        assert await asyncio.gather(*tasks) == ["closed", "closed"]


async def test_close_lets_getters_drain_first() -> None:
    """Items put before close are still delivered; then ChannelClosed."""
    channel: CommandChannel[str] = CommandChannel("act")
    channel.put("hold")
    channel.put("resume")
    channel.close()
    async with asyncio.timeout(TIMEOUT_S):
        assert [item async for item in channel] == ["hold", "resume"]
        with pytest.raises(ChannelClosed):
            await channel.get()
    with pytest.raises(ChannelClosed):
        channel.put("late")


async def test_command_channel_never_drops() -> None:
    """The command path keeps every command, in order."""
    channel: CommandChannel[int] = CommandChannel("act")
    for item in range(100):
        channel.put(item)
    assert channel.statistics().size == 100
    async with asyncio.timeout(TIMEOUT_S):
        got = [await channel.get() for _ in range(100)]
    assert got == list(range(100))
    stats = channel.statistics()
    assert (stats.dropped, stats.max_size, stats.got) == (0, None, 100)


async def test_cancelled_getter_passes_its_wakeup_on() -> None:
    """A getter cancelled after being woken leaves the item for the next getter."""
    channel: LatestChannel[int] = LatestChannel("flow")
    first = asyncio.ensure_future(channel.get())
    second = asyncio.ensure_future(channel.get())
    async with asyncio.timeout(TIMEOUT_S):
        await asyncio.sleep(0)
        assert channel.statistics().waiting_getters == 2
        channel.put(7)  # wakes `first`...
        first.cancel()  # ...which is cancelled before it runs
        assert await second == 7
    assert first.cancelled()


def test_get_nowait() -> None:
    """get_nowait takes what is there, or says the channel is empty."""
    channel: LatestChannel[int] = LatestChannel("telemetry")
    with pytest.raises(ChannelEmpty):
        channel.get_nowait()
    channel.put(1)
    assert channel.get_nowait() == 1


@given(
    ops=st.lists(st.sampled_from(["put", "get", "close"]), max_size=60),
    latest=st.booleans(),
)
def test_statistics_invariants(ops: list[str], latest: bool) -> None:
    """For any sequence of operations, put == got + dropped + size, size <= max_size."""
    channel: LatestChannel[int] | CommandChannel[int] = (
        LatestChannel("x") if latest else CommandChannel("x")
    )
    for n, op in enumerate(ops):
        if op == "put":
            try:
                channel.put(n)
            except ChannelClosed:
                assert channel.closed
        elif op == "get":
            try:
                channel.get_nowait()
            except (ChannelEmpty, ChannelClosed):
                assert channel.statistics().size == 0
        else:
            channel.close()
        stats = channel.statistics()
        assert stats.put == stats.got + stats.dropped + stats.size
        assert stats.size == len(channel)
        if stats.max_size is not None:
            assert stats.size <= stats.max_size
        else:
            assert stats.dropped == 0


def test_heartbeat_stale_until_beat() -> None:
    """A registered stage that never beat is stale; one that beat recently is fresh."""
    clock = FakeClock()
    heartbeat = Heartbeat(["capture", "flow"], clock=clock)
    assert heartbeat.stale(1.0) == {"capture": "no beat yet", "flow": "no beat yet"}
    heartbeat.beat("capture")
    heartbeat.beat("flow")
    assert heartbeat.stale(1.0) == {}
    clock.t += 2.0
    heartbeat.beat("capture")
    assert list(heartbeat.stale(1.0)) == ["flow"]
    assert heartbeat.stale(1.0, stages=["capture"]) == {}


def test_heartbeat_counts_and_rate() -> None:
    """Beats are counted per stage and their rate approaches the beat frequency."""
    clock = FakeClock()
    heartbeat = Heartbeat(["flow"], clock=clock)
    for _ in range(50):
        heartbeat.beat("flow")
        clock.t += 0.04
    beat = heartbeat.snapshot()["flow"]
    assert beat.frames == 50
    assert beat.fps == pytest.approx(25.0, rel=1e-6)
    assert beat.age_s == pytest.approx(0.04)
