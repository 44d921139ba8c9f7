"""Channels between pipeline stages, and the heartbeat registry that health and systemd read.

Frame-carrying paths use ``LatestChannel``: it holds one item and a put replaces it, because a
stale frame is worth nothing to an avoidance system. The command path uses ``CommandChannel``,
which never drops. Both count what went through them (``statistics()``, as trio's memory
channels do) so that /metrics can show where frames are lost. Everything here runs on one event
loop thread; none of it is thread-safe, and none of it needs to be.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

T = TypeVar("T")


class ChannelClosed(Exception):
    """The channel was closed: no more puts; getters get this once it is empty."""


class ChannelEmpty(Exception):
    """``get_nowait`` found nothing to take."""


@dataclass(frozen=True, slots=True)
class ChannelStatistics:
    """What went through a channel. Invariant: ``put == got + dropped + size``."""

    name: str
    put: int
    got: int
    dropped: int
    size: int
    max_size: int | None  # None: unbounded
    closed: bool
    waiting_getters: int


class SupportsStatistics(Protocol):
    """Anything /metrics and /status can read channel statistics from."""

    def statistics(self) -> ChannelStatistics: ...


class _Channel(Generic[T]):
    """One-loop channel: ``put`` never blocks, ``get`` awaits; ``max_size`` None never drops."""

    def __init__(self, name: str, max_size: int | None) -> None:
        self.name = name
        self._max_size = max_size
        self._items: deque[T] = deque()
        self._getters: deque[asyncio.Future[None]] = deque()
        self._closed = False
        self._put = 0
        self._got = 0
        self._dropped = 0

    def put(self, item: T) -> None:
        """Add ``item`` without blocking; a full channel drops its oldest item (counted)."""
        if self._closed:
            raise ChannelClosed(f"channel {self.name!r} is closed")
        if self._max_size is not None and len(self._items) >= self._max_size:
            self._items.popleft()
            self._dropped += 1
        self._items.append(item)
        self._put += 1
        self._wake_one()

    def get_nowait(self) -> T:
        """Take the oldest item now, or raise ``ChannelEmpty`` (``ChannelClosed`` once drained)."""
        if self._items:
            self._got += 1
            return self._items.popleft()
        if self._closed:
            raise ChannelClosed(f"channel {self.name!r} is closed")
        raise ChannelEmpty(self.name)

    async def get(self) -> T:
        """Wait for the next item; raise ``ChannelClosed`` when closed and drained."""
        while not self._items:
            if self._closed:
                raise ChannelClosed(f"channel {self.name!r} is closed")
            waiter = asyncio.get_running_loop().create_future()
            self._getters.append(waiter)
            try:
                await waiter
            except asyncio.CancelledError:
                # A getter woken and then cancelled must pass its wake-up on, or an item sits
                # in the channel while another getter waits (asyncio.Queue does the same).
                if waiter in self._getters:
                    self._getters.remove(waiter)
                elif self._items:
                    self._wake_one()
                raise
        self._got += 1
        return self._items.popleft()

    def close(self) -> None:
        """No more puts. Waiting getters wake; they drain what is left, then see ChannelClosed."""
        self._closed = True
        while self._getters:
            waiter = self._getters.popleft()
            if not waiter.done():
                waiter.set_result(None)

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        return len(self._items)

    def __aiter__(self) -> AsyncIterator[T]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[T]:
        """``async for item in channel`` until the channel is closed and drained."""
        while True:
            try:
                item = await self.get()
            except ChannelClosed:
                return
            yield item

    def statistics(self) -> ChannelStatistics:
        return ChannelStatistics(
            name=self.name,
            put=self._put,
            got=self._got,
            dropped=self._dropped,
            size=len(self._items),
            max_size=self._max_size,
            closed=self._closed,
            waiting_getters=len(self._getters),
        )

    def _wake_one(self) -> None:
        while self._getters:
            waiter = self._getters.popleft()
            if not waiter.done():
                waiter.set_result(None)
                return


class LatestChannel(_Channel[T]):
    """Holds one item; ``put`` replaces an item nobody took yet and counts it as dropped."""

    def __init__(self, name: str = "") -> None:
        super().__init__(name, max_size=1)


class CommandChannel(_Channel[T]):
    """Unbounded FIFO that never drops: every command the decision core emits is delivered."""

    def __init__(self, name: str = "") -> None:
        super().__init__(name, max_size=None)


# --- heartbeats ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StageBeat:
    """One stage's liveness as of ``snapshot()``."""

    stage: str
    frames: int  # beats so far: one per item the stage processed
    last_beat_s: float | None  # monotonic seconds; None: never beat
    age_s: float | None  # now - last_beat_s
    fps: float  # smoothed beat rate, 0.0 until two beats


class Heartbeat:
    """Stage name -> last beat (monotonic) and items processed.

    Stages call ``beat(stage)`` once per item they finish (from the event loop). /healthz and the
    sd_notify watchdog read it: a stage that stops beating has stalled, whatever the reason.
    Register every stage up front so that one which never beat counts as stale.
    """

    _FPS_ALPHA = 0.1  # smoothing of the beat interval: about the last ten beats

    def __init__(
        self, stages: Iterable[str] = (), *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._clock = clock
        self._frames: dict[str, int] = {}
        self._last: dict[str, float | None] = {}
        self._interval_s: dict[str, float | None] = {}
        for stage in stages:
            self.register(stage)

    def register(self, stage: str) -> None:
        """Make ``stage`` known (stale until it beats); registering twice is harmless."""
        self._frames.setdefault(stage, 0)
        self._last.setdefault(stage, None)
        self._interval_s.setdefault(stage, None)

    @property
    def stages(self) -> tuple[str, ...]:
        return tuple(self._frames)

    def beat(self, stage: str) -> None:
        """``stage`` finished one item just now (unknown stages register themselves)."""
        now = self._clock()
        last = self._last.get(stage)
        if last is not None:
            dt = max(now - last, 0.0)
            previous = self._interval_s.get(stage)
            self._interval_s[stage] = (
                dt if previous is None else previous + self._FPS_ALPHA * (dt - previous)
            )
        self._last[stage] = now
        self._frames[stage] = self._frames.get(stage, 0) + 1
        self._interval_s.setdefault(stage, None)

    def snapshot(self, now: float | None = None) -> dict[str, StageBeat]:
        """Every registered stage's beat, ages measured at ``now`` (default: the clock)."""
        now = self._clock() if now is None else now
        out: dict[str, StageBeat] = {}
        for stage, frames in self._frames.items():
            last = self._last[stage]
            interval = self._interval_s[stage]
            out[stage] = StageBeat(
                stage=stage,
                frames=frames,
                last_beat_s=last,
                age_s=None if last is None else max(now - last, 0.0),
                fps=1.0 / interval if interval else 0.0,
            )
        return out

    def stale(
        self, max_age_s: float, stages: Sequence[str] | None = None, now: float | None = None
    ) -> dict[str, str]:
        """Stages whose last beat is older than ``max_age_s`` (or never), with a reason each.

        ``stages`` defaults to every registered stage; an empty result means all are fresh.
        """
        beats = self.snapshot(now)
        reasons: dict[str, str] = {}
        for stage in self.stages if stages is None else stages:
            beat = beats.get(stage)
            if beat is None or beat.age_s is None:
                reasons[stage] = "no beat yet"
            elif beat.age_s > max_age_s:
                reasons[stage] = f"last beat {beat.age_s:.1f} s ago (budget {max_age_s:g} s)"
        return reasons
