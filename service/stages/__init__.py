"""The stages: thin asynchronous shells around the pure steps (capture, flow, perceive, decide,
act), each one module with one ``run``."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import TypeVar

from service.health import Metrics

T = TypeVar("T")


async def offload(metrics: Metrics, stage: str, step: Callable[..., T], *args: object) -> T:
    """``step(*args)`` in a worker thread (``asyncio.to_thread``: OpenCV releases the GIL, the
    loop stays responsive), metered: the stage's latency as the loop sees it (the thread hops
    included) and the CPU time the worker thread spent on it, which tells what of the process's
    CPU the stage's own work is."""

    def metered() -> tuple[T, float]:
        cpu0 = time.thread_time()
        out = step(*args)
        return out, time.thread_time() - cpu0

    t0 = time.perf_counter()
    out, cpu_s = await asyncio.to_thread(metered)
    metrics.observe_stage_latency(stage, time.perf_counter() - t0)
    metrics.add_stage_cpu(stage, cpu_s)
    return out
