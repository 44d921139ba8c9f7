"""Helpers for the stage tests: what app.py would pass to a stage, and small fake sources."""

from __future__ import annotations

import threading
from collections.abc import Iterator, MutableMapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from structlog.testing import LogCapture

from service.channels import Heartbeat
from service.config import RecorderConfig
from service.health import Metrics, ServiceStatus
from service.messages import FlowField, Frame
from service.recorder import FlightRecorder

TIMEOUT_S = 10.0


@dataclass
class Deps:
    heartbeat: Heartbeat
    status: ServiceStatus
    metrics: Metrics
    recorder: FlightRecorder


@pytest.fixture
def deps() -> Iterator[Deps]:
    recorder = FlightRecorder(RecorderConfig(enabled=False))
    heartbeat = Heartbeat(("capture", "flow", "perceive", "decide"))
    yield Deps(heartbeat, ServiceStatus(vehicle_required=False), Metrics(), recorder)
    recorder.close()


@pytest.fixture
def recording(tmp_path: Path) -> Iterator[FlightRecorder]:
    recorder = FlightRecorder(RecorderConfig(enabled=True, directory=str(tmp_path)))
    yield recorder
    recorder.close()


@pytest.fixture
def logs() -> Iterator[list[MutableMapping[str, Any]]]:
    """Captured log events with the contextvars merged in (capture_logs alone drops them)."""
    capture = LogCapture()
    old = structlog.get_config()
    structlog.configure(processors=[structlog.contextvars.merge_contextvars, capture])
    try:
        yield capture.entries
    finally:
        structlog.configure(**old)
        structlog.contextvars.clear_contextvars()


def frame(frame_id: int, t_capture: float, shape: tuple[int, int] = (48, 64)) -> Frame:
    image = np.full((*shape, 3), frame_id % 255, np.uint8)
    return Frame(frame_id, t_capture, True, image, "test")


def flow_field(frame_id: int, t_capture: float, valid: bool = True) -> FlowField:
    zeros = np.zeros((6, 8), np.float32)
    return FlowField(
        frame_id=frame_id,
        t_capture=t_capture,
        valid=valid,
        u_px=zeros,
        v_px=zeros,
        weight=zeros,
        centers_x_px=np.arange(8, dtype=np.float32) * 8 + 4,
        centers_y_px=np.arange(6, dtype=np.float32) * 8 + 4,
        block_px=8,
        frame_shape=(48, 64),
    )


class ListSource:
    """A finite FrameSource over given frames; records that it was closed."""

    def __init__(self, frames: Sequence[Frame]) -> None:
        self._frames = list(frames)
        self.closed = False
        self.reads = 0

    def read(self) -> Frame | None:
        if self.closed or not self._frames:
            return None
        self.reads += 1
        return self._frames.pop(0)

    def close(self) -> None:
        self.closed = True

    def describe(self) -> str:
        return f"list of {len(self._frames)} frames"


class EndlessSource:
    """A FrameSource that never ends; ``read`` waits on ``gate`` (set: flowing)."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.gate.set()
        self.closed = False
        self._next = 0

    def read(self) -> Frame | None:
        self.gate.wait(TIMEOUT_S)
        if self.closed:
            return None
        f = frame(self._next, float(self._next) / 30.0)
        self._next += 1
        return f

    def close(self) -> None:
        self.closed = True

    def describe(self) -> str:
        return "endless"
