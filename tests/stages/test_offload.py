"""``offload``: a stage's step in a worker thread, its latency and its own CPU time metered."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from stagekit import TIMEOUT_S

from service.health import Metrics
from service.stages import offload


class RecordingMetrics(Metrics):
    def __init__(self) -> None:
        super().__init__()
        self.latency: list[tuple[str, float]] = []
        self.cpu: list[tuple[str, float]] = []

    def observe_stage_latency(self, stage: str, seconds: float) -> None:
        super().observe_stage_latency(stage, seconds)
        self.latency.append((stage, seconds))

    def add_stage_cpu(self, stage: str, seconds: float) -> None:
        super().add_stage_cpu(stage, seconds)
        self.cpu.append((stage, seconds))


def _burn(cpu_s: float, tag: str) -> tuple[str, int]:
    """Spin until this thread has used ``cpu_s`` of CPU; say which thread ran it."""
    start = time.thread_time()
    while time.thread_time() - start < cpu_s:
        pass
    return tag, threading.get_ident()


def _wait(seconds: float) -> str:
    time.sleep(seconds)  # wall time, next to no CPU
    return "slept"


async def test_offload_runs_the_step_off_the_loop_and_meters_its_cpu() -> None:
    metrics = RecordingMetrics()
    async with asyncio.timeout(TIMEOUT_S):
        tag, thread = await offload(metrics, "flow", _burn, 0.05, "busy")
    assert tag == "busy"
    assert thread != threading.get_ident()  # not on the event loop's thread
    ((stage, cpu_s),) = metrics.cpu
    assert stage == "flow"
    assert cpu_s >= 0.05  # the worker's own CPU time, all of the spin
    ((stage, latency_s),) = metrics.latency
    assert stage == "flow"
    assert latency_s >= cpu_s  # the loop waited for it, thread hops included


async def test_a_step_that_waits_costs_latency_but_no_cpu() -> None:
    metrics = RecordingMetrics()
    async with asyncio.timeout(TIMEOUT_S):
        assert await offload(metrics, "perceive", _wait, 0.2) == "slept"
    ((_, latency_s),) = metrics.latency
    ((_, cpu_s),) = metrics.cpu
    assert latency_s >= 0.2
    assert cpu_s < 0.1  # thread CPU time, not wall time


async def test_a_failing_step_raises_in_the_stage_and_is_not_metered() -> None:
    metrics = RecordingMetrics()

    def fail() -> None:
        raise ValueError("frame 3: bad")

    with pytest.raises(ValueError, match="frame 3: bad"):
        await offload(metrics, "flow", fail)
    assert metrics.cpu == []
    assert metrics.latency == []
