"""The capture stage: frames from the camera, stamped at grab, into the latest-wins frame channel.

``source.read`` blocks (a camera waits for its next frame, a reconnecting source for its camera
to come back), so it runs in a worker thread. The stage returns when ``stop`` is set or a finite
source ends, and always closes its channel so that the stages downstream drain and end too.
"""

from __future__ import annotations

import asyncio

import structlog

from service.camera.sources import FrameSource
from service.channels import Heartbeat, LatestChannel
from service.errors import SourceError
from service.health import Metrics, ServiceStatus
from service.messages import Frame
from service.recorder import FlightRecorder

log = structlog.get_logger(__name__)

STAGE = "capture"


def _read(source: FrameSource, recorder: FlightRecorder) -> Frame | None:
    frame = source.read()
    if frame is not None:
        recorder.frame(frame)  # video encoding stays off the loop (a no-op unless enabled)
    return frame


async def run(
    source: FrameSource,
    frames_out: LatestChannel[Frame],
    *,
    stop: asyncio.Event,
    heartbeat: Heartbeat,
    status: ServiceStatus,
    metrics: Metrics,
    recorder: FlightRecorder,
) -> None:
    """Read frames until ``stop`` is set or the source ends; then close ``frames_out``.

    The source is closed here once its last read has returned, also when that read raised (a
    SourceError once ``stop`` is set ends the stage quietly: a camera may go down with the
    shutdown). A cancelled stage leaves it open: a read may still be running in the worker
    thread, and closing an OpenCV capture under a running read is not safe (a cancelled stage
    means the process is exiting anyway).
    """
    try:
        while not stop.is_set():
            try:
                frame = await asyncio.to_thread(_read, source, recorder)
            except SourceError:
                if stop.is_set():
                    break  # the camera went down with the shutdown: no fault
                raise
            if stop.is_set():
                break  # intake has stopped: a frame read meanwhile goes nowhere
            if frame is None:
                log.info("camera_stream_ended", source=source.describe())
                break
            frames_out.put(frame)
            status.on_frame(frame)
            metrics.frame_captured()
            heartbeat.beat(STAGE)
    except Exception:
        # The read raised, so it has returned: closing is safe, and frees the camera (or the
        # synthetic camera's render process) now rather than at the interpreter's exit.
        await asyncio.to_thread(source.close)
        raise
    finally:
        frames_out.close()
    await asyncio.to_thread(source.close)
