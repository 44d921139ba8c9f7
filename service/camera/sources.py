"""Camera sources through OpenCV: V4L2 devices, video files, RTSP/HTTP streams, GStreamer.

All of them are one small synchronous interface (``FrameSource``); the capture stage calls
``read()`` through ``asyncio.to_thread``. A live source raises ``SourceError`` when a read
fails and ``ReconnectingSource`` turns that into "camera lost", backoff, reopen, "camera back";
``read()`` returns None only at the end of a finite source (a video file that does not loop).
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import CameraConfig
from service.errors import SourceError
from service.messages import Frame

SourceKind = Literal["synthetic", "v4l2", "url", "gstreamer", "file"]
_URL = re.compile(r"^(rtsps?|rtmp|https?|udp|tcp|srt)://", re.IGNORECASE)
_MAX_FILE_FPS = 1000.0  # beyond this a container's fps field is garbage, not a frame rate
_REANCHOR_S = 1.0  # a paced reader this far behind restarts its schedule instead of bursting


class FrameSource(Protocol):
    """Where frames come from. Synchronous: the capture stage runs ``read`` in a thread."""

    def read(self) -> Frame | None:
        """The next frame, stamped with time.monotonic() at grab; None at end of stream.

        Raises SourceError when a live source fails (the ReconnectingSource handles it).
        """
        ...

    def close(self) -> None: ...

    def describe(self) -> str:
        """One line naming the source for logs and /status."""
        ...


def source_kind(source: str) -> SourceKind:
    """What ``CameraConfig.source`` names: '!' marks a GStreamer pipeline, digits a V4L2 index."""
    text = source.strip()
    if text == "synthetic":
        return "synthetic"
    if "!" in text:
        return "gstreamer"
    if text.isdigit() or text.startswith(("/dev/video", "/dev/v4l/")):
        return "v4l2"
    if _URL.match(text):
        return "url"
    return "file"


def gstreamer_available() -> bool:
    """Whether this OpenCV build can run GStreamer pipelines (the PyPI wheels cannot)."""
    if cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
        return True
    match = re.search(r"GStreamer:\s*(\S+)", cv2.getBuildInformation())
    return bool(match and match.group(1).upper() == "YES")


def v4l2_target(name: str) -> int | str:
    """'0', '/dev/video0' or a udev link to it (/dev/v4l/by-id/...) -> index 0.

    OpenCV's V4L2 backend opens indices most reliably; a path that is no /dev/videoN is
    passed through as it is.
    """
    if name.isdigit():
        return int(name)
    match = re.fullmatch(r"/dev/video(\d+)", os.path.realpath(name))
    return int(match.group(1)) if match else name


def _as_image(image: object) -> NDArray[np.uint8]:
    # OpenCV hands back a Mat-like; the pipeline works on uint8 arrays (no copy when it is one).
    return np.asarray(image, dtype=np.uint8)


class CaptureSource:
    """A live OpenCV capture: a V4L2 device, an RTSP/HTTP stream or a GStreamer pipeline."""

    def __init__(self, cfg: CameraConfig, kind: Literal["v4l2", "url", "gstreamer"]) -> None:
        self._kind = kind
        self._name = cfg.source.strip()
        self._next_id = 0
        self._cap = self._open(cfg)
        self._description = self._describe_opened()

    def _open(self, cfg: CameraConfig) -> cv2.VideoCapture:
        timeout_ms = int(cfg.frame_timeout_s * 1000)
        if self._kind == "v4l2":
            cap = cv2.VideoCapture(v4l2_target(self._name), cv2.CAP_V4L2)
            if cap.isOpened():
                # FOURCC before the size: drivers pick the modes a format offers.
                if cfg.fourcc:
                    cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*cfg.fourcc[:4]))
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
                cap.set(cv2.CAP_PROP_FPS, cfg.fps)
                cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
                cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, timeout_ms)  # ignored where unsupported
        elif self._kind == "url":
            if not cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG):
                raise SourceError(f"{self._name}: this OpenCV build has no FFmpeg for streams")
            # Bounded waits: a dead RTSP server must not hang the capture thread for minutes.
            params = [
                cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
                max(timeout_ms, 5000),
                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                timeout_ms,
            ]
            cap = cv2.VideoCapture(self._name, cv2.CAP_FFMPEG, params)
        else:
            if not gstreamer_available():
                raise SourceError(
                    f"{self._name!r}: this OpenCV build has no GStreamer support (the PyPI "
                    "opencv-python wheels have none); use a V4L2 device, a URL or a file, or "
                    "install an OpenCV built with GStreamer"
                )
            cap = cv2.VideoCapture(self._name, cv2.CAP_GSTREAMER)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self._name}: cannot open {self._kind} camera")
        return cap

    def _describe_opened(self) -> str:
        width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        return f"{self._kind} {self._name} {width}x{height} @ {fps:g} fps"

    def read(self) -> Frame | None:
        try:
            grabbed = self._cap.grab()
            t_capture = time.monotonic()  # at grab: what the flow's timing must rest on
            ok, image = self._cap.retrieve() if grabbed else (False, None)
        except cv2.error as exc:
            raise SourceError(f"{self._name}: read failed: {exc}") from exc
        if not ok or image is None:
            raise SourceError(f"{self._name}: read failed (device gone or stream stopped)")
        frame = Frame(self._next_id, t_capture, True, _as_image(image), self._name)
        self._next_id += 1
        return frame

    def close(self) -> None:
        self._cap.release()

    def describe(self) -> str:
        return self._description


class Pacer:
    """A source's schedule at ``fps``: the n-th frame is due n / fps after the first.

    ``wait(n)`` sleeps until frame n is due. A reader more than ``_REANCHOR_S`` behind (it
    stalled: a paused consumer) restarts the schedule from now, so that it resumes at the rate
    instead of bursting through the frames it missed. ``clock`` and ``sleep`` are injectable so
    that pacing is testable without timing; ``t0`` is the schedule's start (None before the
    first wait).
    """

    def __init__(
        self,
        fps: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.fps = fps
        self._clock = clock
        self._sleep = sleep
        self.t0: float | None = None

    def wait(self, n: int) -> None:
        now = self._clock()
        if self.t0 is None:
            self.t0 = now
        due = self.t0 + n / self.fps
        if now - due > _REANCHOR_S:
            self.t0 = now - n / self.fps
        elif due > now:
            self._sleep(due - now)


class VideoFileSource:
    """A video file, delivered at its own frame rate (``pace``) or as fast as it decodes.

    The n-th frame is due ``n / fps`` after the first (container timestamps are unreliable
    across OpenCV backends; the nominal rate is what a camera would have delivered).
    ``clock`` and ``sleep`` are injectable so that pacing is testable without timing.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        pace: bool = True,
        loop: bool = False,
        fallback_fps: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self._path = Path(path)
        self._pace = pace
        self._loop = loop
        self._clock = clock
        if not self._path.exists():
            raise SourceError(f"{self._path}: no such video file")
        if self._path.is_dir():
            raise SourceError(f"{self._path}: is a directory, not a video file")
        if self._path.stat().st_size == 0:
            raise SourceError(f"{self._path}: the file is empty (0 bytes)")
        self._cap = self._open()
        fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        self.fps = fps if math.isfinite(fps) and 0.0 < fps <= _MAX_FILE_FPS else fallback_fps
        self._pending: NDArray[np.uint8] | None = self._decode()
        if self._pending is None:
            self._cap.release()
            raise SourceError(f"{self._path}: has no frames (none that decode)")
        self._width = int(self._pending.shape[1])
        self._height = int(self._pending.shape[0])
        self._next_id = 0
        self._pacer = Pacer(self.fps, clock, sleep)
        self._ended = False

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self._path))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self._path}: cannot be decoded (no OpenCV backend opens it)")
        return cap

    def _decode(self) -> NDArray[np.uint8] | None:
        try:
            ok, image = self._cap.read()
        except cv2.error:
            return None  # a corrupt tail ends the file like its end does
        return _as_image(image) if ok and image is not None else None

    def read(self) -> Frame | None:
        if self._ended:
            return None
        image, self._pending = self._pending, None
        if image is None:
            image = self._decode()
        if image is None and self._loop:
            self._cap.release()
            self._cap = self._open()
            image = self._decode()
        if image is None:
            self._ended = True
            return None
        if self._pace:
            self._pacer.wait(self._next_id)
        t_capture = self._clock()
        frame = Frame(self._next_id, t_capture, True, image, str(self._path))
        self._next_id += 1
        return frame

    def close(self) -> None:
        self._ended = True
        self._cap.release()

    def describe(self) -> str:
        mode = "paced" if self._pace else "unpaced"
        looping = ", looping" if self._loop else ""
        return (
            f"file {self._path} {self._width}x{self._height} @ {self.fps:g} fps ({mode}{looping})"
        )


def open_source(cfg: CameraConfig) -> FrameSource:
    """Open the OpenCV source ``cfg.source`` names; SourceError says why it cannot be.

    "synthetic" is not an OpenCV source: build ``camera.synthetic.SyntheticSource`` instead.
    """
    kind = source_kind(cfg.source)
    if kind == "synthetic":
        raise SourceError(
            "camera source 'synthetic' renders the scene: build SyntheticSource, not open_source"
        )
    if kind == "file":
        return VideoFileSource(cfg.source, pace=cfg.pace, loop=cfg.loop, fallback_fps=cfg.fps)
    return CaptureSource(cfg, kind)


# --- reconnecting -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SourceEvent:
    """The camera went away ("lost") or came back ("back")."""

    kind: Literal["lost", "back"]
    source: str
    reason: str  # lost: the error; back: how it came back
    t_s: float  # monotonic
    attempts: int  # back: reopen attempts it took
    down_s: float  # back: how long it was gone


def backoff_delays(initial_s: float, max_s: float, rng: random.Random) -> Iterator[float]:
    """Exponential backoff with jitter: attempt k waits in [d/2, d], d = min(max, initial*2**k).

    Half the delay is jitter so that a camera and a stream server restarting together do not
    meet retries in lock step; the other half keeps the wait from collapsing to nothing.
    """
    delay = initial_s
    while True:
        capped = min(delay, max_s)
        yield capped / 2 + rng.uniform(0.0, capped / 2)
        delay = min(delay * 2, max_s)


class ReconnectingSource:
    """A live source that reopens itself when a read fails, with backoff, until closed.

    The first open happens here and fails loudly (a missing camera at start is a set-up error).
    Later failures emit ``SourceEvent("lost")``, then retry ``opener`` with backoff until it
    opens (``SourceEvent("back")``); ``read`` blocks meanwhile. Frame ids keep increasing
    across reconnects. ``on_event`` is called from the reading thread: keep it to attribute
    writes, metrics and logs. ``close()`` (from any thread) ends a wait in progress.
    """

    def __init__(
        self,
        opener: Callable[[], FrameSource],
        *,
        initial_s: float,
        max_s: float,
        on_event: Callable[[SourceEvent], None] | None = None,
        rng: random.Random | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._opener = opener
        self._initial_s = initial_s
        self._max_s = max_s
        self._on_event = on_event
        self._rng = rng or random.Random()
        self._clock = clock
        self._stop = threading.Event()
        self._lock = threading.Lock()  # held by read(); close() releases only when free
        self._source: FrameSource | None = opener()
        self._description = self._source.describe()
        self._next_id = 0
        self.last_event: SourceEvent | None = None

    @property
    def connected(self) -> bool:
        return self._source is not None

    def read(self) -> Frame | None:
        with self._lock:
            try:
                return self._read_locked()
            finally:
                if self._stop.is_set():
                    self._release()

    def _read_locked(self) -> Frame | None:
        while not self._stop.is_set():
            if self._source is None and not self._reconnect():
                return None
            assert self._source is not None
            try:
                frame = self._source.read()
            except SourceError as exc:
                self._release()
                self._emit(SourceEvent("lost", self._description, str(exc), self._clock(), 0, 0.0))
                continue
            if frame is None:
                return None  # a finite source ended: nothing to reconnect to
            frame = dataclasses.replace(frame, frame_id=self._next_id)
            self._next_id += 1
            return frame
        return None

    def _reconnect(self) -> bool:
        """Reopen with backoff; False when closed meanwhile."""
        lost_at = self._clock()
        attempts = 0
        for delay_s in backoff_delays(self._initial_s, self._max_s, self._rng):
            if self._stop.wait(delay_s):
                return False
            attempts += 1
            try:
                source = self._opener()
            except SourceError:
                continue
            self._source = source
            self._description = source.describe()
            now = self._clock()
            self._emit(
                SourceEvent("back", self._description, "reopened", now, attempts, now - lost_at)
            )
            return True
        return False  # pragma: no cover - backoff_delays never ends

    def _emit(self, event: SourceEvent) -> None:
        self.last_event = event
        if self._on_event is not None:
            self._on_event(event)

    def _release(self) -> None:
        source, self._source = self._source, None
        if source is not None:
            source.close()

    def close(self) -> None:
        self._stop.set()
        if self._lock.acquire(blocking=False):
            try:
                self._release()
            finally:
                self._lock.release()
        # else: the reading thread sees the stop flag and releases on its way out

    def describe(self) -> str:
        return f"{self._description} (reconnecting)"


def open_camera(
    cfg: CameraConfig,
    *,
    on_event: Callable[[SourceEvent], None] | None = None,
    rng: random.Random | None = None,
) -> FrameSource:
    """The camera ``cfg`` names, live sources wrapped to reconnect (a file cannot come back)."""
    if source_kind(cfg.source) == "file":
        return open_source(cfg)
    return ReconnectingSource(
        lambda: open_source(cfg),
        initial_s=cfg.reconnect_initial_s,
        max_s=cfg.reconnect_max_s,
        on_event=on_event,
        rng=rng,
    )
