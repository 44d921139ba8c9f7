"""Flight recorder: what the service saw, thought and did, as JSON lines for replay.

One object per line, each with ``type`` and ``t`` (monotonic seconds: the message's capture,
receive or decision time). Optionally the camera input as MJPG video beside it. Files rotate by
size and the oldest are deleted, so a long flight cannot fill the disk. Lines are written as they
come (line-buffered) and ``close()`` flushes and fsyncs, so SIGTERM loses nothing and a crash
loses at most a line. A full disk stops the recorder, never the flight.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import cv2
import numpy as np
import structlog

from service.config import RecorderConfig
from service.errors import InputError
from service.messages import Frame

log = structlog.get_logger(__name__)

PREFIX = "flight-"
FORMAT_VERSION = 1
_VIDEO_SIZE_CHECK_FRAMES = 25  # stat the video file about once a second, not per frame


def to_jsonable(value: object) -> Any:
    """Plain JSON values from messages: dataclasses, enums, numpy scalars and arrays, tuples.

    Non-finite floats become None (strict JSON, which every reader can parse).
    """
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value)
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [to_jsonable(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot record a {type(value).__name__}")


def image_bytes_estimate(frame: Frame) -> int:
    """What one MJPG frame adds to the video file, roughly (a tenth of the raw image)."""
    return max(int(frame.image.nbytes) // 10, 1)


def _message_time(message: object) -> float | None:
    for name in ("t_capture", "t_receive", "t_decided"):
        t = getattr(message, name, None)
        if isinstance(t, int | float) and t > 0:
            return float(t)
    return None


class FlightRecorder:
    """Writes records to ``cfg.directory``; every method is a no-op when ``cfg.enabled`` is off.

    Call from the event loop for records; ``frame()`` may be called from a worker thread
    (it encodes video), which is why writes take a lock.
    """

    def __init__(
        self,
        cfg: RecorderConfig,
        *,
        video_fps: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self._cfg = cfg
        self._video_fps = video_fps
        self._clock = clock
        self._wall_clock = wall_clock
        self._lock = threading.Lock()
        self._directory = Path(cfg.directory)
        self._stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(wall_clock()))
        self._segment = 0
        self._file: IO[str] | None = None
        self._bytes = 0
        self._video: cv2.VideoWriter | None = None
        self._video_path: Path | None = None
        self._video_size: tuple[int, int] | None = None
        self._video_frames = 0  # in this segment
        self._video_bytes = 0
        self._records = 0  # records in this segment, header excluded
        self.failed: str | None = None  # why recording stopped, if it did
        self.enabled = cfg.enabled
        if self.enabled:
            self._guard(self._open_segment)

    # --- public ---------------------------------------------------------------------------------

    @property
    def path(self) -> Path | None:
        """The JSONL file being written now."""
        return None if self._file is None else Path(self._file.name)

    def record(self, kind: str, message: object, *, t: float | None = None) -> None:
        """Write one record: ``{"type": kind, "t": t, **fields of message}``.

        ``message`` is a dataclass (Detections, Tracks, Command, Telemetry...) or a mapping (a
        state change: ``{"old": ..., "new": ..., "cause": ...}``). ``t`` defaults to the
        message's t_capture / t_receive / t_decided, else now (monotonic).
        """
        if not self.enabled:
            return
        if isinstance(message, Frame):
            raise TypeError("frames go to FlightRecorder.frame(), not into the JSONL")
        body = to_jsonable(message)
        if not isinstance(body, dict):
            body = {"value": body}
        if "type" in body or "t" in body:
            raise ValueError(f"record {kind!r}: 'type' and 't' are reserved field names")
        when = t if t is not None else _message_time(message)
        self._write({"type": kind, "t": self._clock() if when is None else when, **body})

    def frame(self, frame: Frame) -> None:
        """Append ``frame`` to the video (when ``cfg.video``) and note it in the JSONL."""
        if not self.enabled or not self._cfg.video:
            return
        with self._lock:
            self._guard(lambda: self._write_frame(frame))

    def close(self) -> None:
        """Flush and fsync everything: call it on shutdown (SIGTERM), it loses nothing."""
        if not self.enabled:
            return
        with self._lock:
            self._guard(self._close_segment)
            self.enabled = False

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- internals ------------------------------------------------------------------------------

    def _guard(self, action: Callable[[], None]) -> None:
        """Run ``action``; an OSError (disk full, card pulled) stops recording, not the flight."""
        try:
            action()
        except OSError as exc:
            self.failed = f"{type(exc).__name__}: {exc}"
            self.enabled = False
            # The error string says it all; a traceback of a full disk is noise in the journal.
            log.error(  # noqa: TRY400
                "flight recorder stopped", error=self.failed, directory=str(self._directory)
            )
            try:
                self._close_segment()
            except OSError:
                self._file = None  # nothing more can be saved from this segment

    def _write(self, record: dict[str, Any]) -> None:
        line = json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n"
        with self._lock:
            self._guard(lambda: self._write_line(line))

    def _write_line(self, line: str) -> None:
        if self._file is None:
            return
        self._rotate_if_full(len(line.encode()))
        self._put_line(line)

    def _put_line(self, line: str) -> None:
        if self._file is not None:
            self._file.write(line)
            self._bytes += len(line.encode())
            self._records += 1

    def _rotate_if_full(self, incoming_bytes: int) -> None:
        """Start a new segment before ``incoming_bytes`` would overflow this one.

        Checked before writing, and never on an empty segment, so that every segment holds at
        least one record (a record larger than max_bytes gets a segment of its own).
        """
        used = self._bytes + self._video_bytes
        if self._records > 0 and used + incoming_bytes > self._cfg.max_bytes:
            self._close_segment()
            self._open_segment()

    def _write_frame(self, frame: Frame) -> None:
        if self._file is None:
            return
        # Rotate first, so the frame and its note land in the same segment.
        self._rotate_if_full(image_bytes_estimate(frame))
        image = frame.image
        if self._video is None:
            self._open_video(image)
        if self._video is None or self._video_size is None or self._video_path is None:
            return
        if (image.shape[1], image.shape[0]) != self._video_size:
            # A resolution change mid-flight: keep one video size per segment.
            image = np.asarray(cv2.resize(image, self._video_size), dtype=np.uint8)
        if image.ndim == 2:
            image = np.asarray(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
        self._video.write(image)
        index = self._video_frames
        self._video_frames += 1
        self._video_bytes += image_bytes_estimate(frame)
        if self._video_frames % _VIDEO_SIZE_CHECK_FRAMES == 0:
            self._video_bytes = self._video_path.stat().st_size  # correct the estimate
        note = {
            "type": "frame",
            "t": frame.t_capture,
            "frame_id": frame.frame_id,
            "video": self._video_path.name,
            "index": index,
        }
        self._put_line(json.dumps(note, separators=(",", ":")) + "\n")

    def _open_segment(self) -> None:
        self._directory.mkdir(parents=True, exist_ok=True)
        while True:
            self._segment += 1
            path = self._directory / f"{PREFIX}{self._stamp}-{self._segment:04d}.jsonl"
            if not path.exists():
                break
        # Line-buffered: each record reaches the kernel as it is written.
        self._file = path.open("w", encoding="utf-8", buffering=1)
        self._bytes = 0
        self._records = 0  # header excluded
        self._video_bytes = 0
        self._video_frames = 0
        self._prune()
        header = {
            "type": "header",
            "t": self._clock(),
            "format": FORMAT_VERSION,
            "wall_time_s": self._wall_clock(),  # pairs monotonic t with wall time
            "segment": self._segment,
            "video_fps": self._video_fps,
        }
        self._put_line(json.dumps(header, separators=(",", ":")) + "\n")
        self._records = 0

    def _open_video(self, image: np.ndarray[Any, np.dtype[np.uint8]]) -> None:
        if self._file is None:
            return
        path = Path(self._file.name).with_suffix(".avi")
        size = (int(image.shape[1]), int(image.shape[0]))
        writer = cv2.VideoWriter(
            str(path), cv2.VideoWriter.fourcc(*"MJPG"), self._video_fps, size, True
        )
        if not writer.isOpened():
            raise OSError(f"cannot open video writer {path}")
        self._video, self._video_path, self._video_size = writer, path, size

    def _close_segment(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None
            self._video_path = None
            self._video_size = None
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())  # a drone's power can go right after SIGTERM
            self._file.close()
            self._file = None

    def _prune(self) -> None:
        """Keep the newest ``keep_files`` segments (with their videos), this one included.

        Newest by name, i.e. by the wall-clock stamp: a vehicle whose clock jumps back between
        boots may lose its older recordings first, but never the file being written.
        """
        current = self.path
        segments = [p for p in sorted(self._directory.glob(f"{PREFIX}*.jsonl")) if p != current]
        excess = len(segments) + (current is not None) - self._cfg.keep_files
        for old in segments[: max(excess, 0)]:
            old.unlink(missing_ok=True)
            old.with_suffix(".avi").unlink(missing_ok=True)


def recording_files(path: str | Path) -> list[Path]:
    """The JSONL segments of a recording directory, oldest first (or ``[path]`` for a file)."""
    p = Path(path)
    if p.is_dir():
        return sorted(p.glob(f"{PREFIX}*.jsonl"))
    if not p.exists():
        raise InputError(f"{p}: no such recording")
    return [p]


def read_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """Every record of a recording file, or of every segment in a directory, in order.

    A last line cut short (power lost mid-write) is skipped; a bad line elsewhere is an error.
    """
    for file in recording_files(path):
        with file.open(encoding="utf-8") as handle:
            lines = handle.readlines()
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                if number == len(lines) and not line.endswith("\n"):
                    break
                raise InputError(f"{file}:{number}: not a JSON record ({exc.msg})") from None
            if not isinstance(record, dict) or "type" not in record:
                raise InputError(f"{file}:{number}: a record needs a 'type'")
            yield record
