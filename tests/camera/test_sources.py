"""OpenCV sources on video files the tests write, and reconnecting with a fake reader."""

from __future__ import annotations

import random
import threading
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.camera.sources import (
    FrameSource,
    ReconnectingSource,
    SourceEvent,
    VideoFileSource,
    backoff_delays,
    gstreamer_available,
    open_camera,
    open_source,
    source_kind,
    v4l2_target,
)
from service.config import CameraConfig
from service.errors import SourceError
from service.messages import Frame

N_FRAMES = 6
FPS = 20.0
SHAPE = (48, 64)  # (H, W)


def brightness(i: int) -> int:
    return 20 + 35 * i


def write_video(path: Path, n: int = N_FRAMES, fps: float = FPS) -> Path:
    """A small MJPG .avi whose i-th frame is uniformly brightness(i)."""
    height, width = SHAPE
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (width, height))
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.full((height, width, 3), brightness(i), np.uint8))
    writer.release()
    return path


@pytest.fixture
def video(tmp_path: Path) -> Path:
    return write_video(tmp_path / "clip.avi")


class FakeTime:
    """A clock whose sleep advances it: pacing becomes arithmetic, not timing."""

    def __init__(self) -> None:
        self.t = 50.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += seconds


def read_all(source: FrameSource, limit: int = 100) -> list[Frame]:
    frames = []
    for _ in range(limit):
        frame = source.read()
        if frame is None:
            break
        frames.append(frame)
    return frames


def test_reads_every_frame_in_order(video: Path) -> None:
    """All frames, ids 0..n-1, monotonic capture times, content in file order, then None."""
    source = VideoFileSource(video, pace=False)
    frames = read_all(source)
    assert [f.frame_id for f in frames] == list(range(N_FRAMES))
    times = [f.t_capture for f in frames]
    assert times == sorted(times)
    means = [float(f.image.mean()) for f in frames]
    assert means == pytest.approx([brightness(i) for i in range(N_FRAMES)], abs=3)
    assert all(f.image.shape == (*SHAPE, 3) and f.image.dtype == np.uint8 for f in frames)
    assert all(f.valid and f.source == str(video) for f in frames)
    assert source.read() is None
    assert source.read() is None  # the end is permanent
    assert "64x48" in source.describe()
    source.close()


def test_paced_at_the_file_rate(video: Path) -> None:
    """Paced reads sleep so that frame n is delivered n / fps after the first."""
    fake = FakeTime()
    source = VideoFileSource(video, pace=True, clock=fake.clock, sleep=fake.sleep)
    assert source.fps == pytest.approx(FPS)
    frames = read_all(source)
    t0 = frames[0].t_capture
    assert [f.t_capture - t0 for f in frames] == pytest.approx([i / FPS for i in range(N_FRAMES)])
    assert len(fake.sleeps) == N_FRAMES - 1
    source.close()


def test_paced_reader_that_stalled_does_not_burst(video: Path) -> None:
    """A reader far behind schedule restarts the schedule instead of reading without pause."""
    fake = FakeTime()
    source = VideoFileSource(video, pace=True, clock=fake.clock, sleep=fake.sleep)
    source.read()
    fake.t += 10.0  # the consumer paused for ten seconds
    source.read()
    fake.sleeps.clear()
    source.read()
    assert fake.sleeps == pytest.approx([1 / FPS])
    source.close()


def test_unpaced_never_sleeps(video: Path) -> None:
    """pace=False reads as fast as the file decodes."""
    fake = FakeTime()
    source = VideoFileSource(video, pace=False, clock=fake.clock, sleep=fake.sleep)
    assert len(read_all(source)) == N_FRAMES
    assert fake.sleeps == []
    source.close()


def test_loop_starts_again_with_increasing_ids(video: Path) -> None:
    """loop=True plays the file again and again; frame ids keep increasing."""
    source = VideoFileSource(video, pace=False, loop=True)
    frames = [source.read() for _ in range(2 * N_FRAMES + 2)]
    assert all(f is not None for f in frames)
    ids = [f.frame_id for f in frames if f is not None]
    assert ids == list(range(2 * N_FRAMES + 2))
    means = [float(f.image.mean()) for f in frames if f is not None]
    expected = [brightness(i % N_FRAMES) for i in range(2 * N_FRAMES + 2)]
    assert means == pytest.approx(expected, abs=3)
    source.close()


def test_missing_file(tmp_path: Path) -> None:
    """A path that does not exist is a SourceError naming it."""
    path = tmp_path / "nope.avi"
    with pytest.raises(SourceError, match=r"nope\.avi: no such video file"):
        VideoFileSource(path)


def test_empty_file(tmp_path: Path) -> None:
    """A zero-byte file is a SourceError that says it is empty."""
    path = tmp_path / "empty.avi"
    path.touch()
    with pytest.raises(SourceError, match=r"empty\.avi: the file is empty"):
        VideoFileSource(path)


def test_undecodable_file(tmp_path: Path) -> None:
    """Bytes that are no video are a SourceError naming the file."""
    path = tmp_path / "noise.avi"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(SourceError, match=r"noise\.avi: (cannot be decoded|has no frames)"):
        VideoFileSource(path)


def test_container_without_frames(tmp_path: Path) -> None:
    """A valid container holding zero frames is a SourceError, not an empty stream."""
    path = write_video(tmp_path / "zero.avi", n=0)
    if not path.exists() or path.stat().st_size == 0:
        pytest.skip("this OpenCV writes nothing for a video without frames")
    with pytest.raises(SourceError, match=r"zero\.avi: (cannot be decoded|has no frames)"):
        VideoFileSource(path)


def test_directory_is_not_a_video(tmp_path: Path) -> None:
    """A folder given as a video file says so."""
    with pytest.raises(SourceError, match="is a directory"):
        VideoFileSource(tmp_path)


@pytest.mark.parametrize(
    ("source", "kind"),
    [
        ("synthetic", "synthetic"),
        ("0", "v4l2"),
        ("/dev/video2", "v4l2"),
        ("/dev/v4l/by-id/usb-cam-video-index0", "v4l2"),
        ("rtsp://10.0.0.2:8554/cam", "url"),
        ("http://127.0.0.1:8000/stream.mjpg", "url"),
        ("v4l2src device=/dev/video0 ! videoconvert ! appsink", "gstreamer"),
        ("flight.mp4", "file"),
    ],
)
def test_source_kind(source: str, kind: str) -> None:
    """Each way of naming a camera is recognised."""
    assert source_kind(source) == kind


def test_v4l2_target() -> None:
    """Device paths become indices; other paths pass through."""
    assert v4l2_target("3") == 3
    assert v4l2_target("/dev/video3") == 3
    assert v4l2_target("/dev/v4l/missing-link") == "/dev/v4l/missing-link"


def test_open_source_file_and_synthetic(video: Path) -> None:
    """A file opens with the config's pacing; 'synthetic' is refused with directions."""
    source = open_source(CameraConfig(source=str(video), pace=False))
    assert isinstance(source, VideoFileSource)
    source.close()
    with pytest.raises(SourceError, match="SyntheticSource"):
        open_source(CameraConfig(source="synthetic"))


def test_missing_v4l2_device() -> None:
    """A camera device that is not there is a SourceError naming it."""
    with pytest.raises(SourceError, match=r"/dev/video97: cannot open v4l2 camera"):
        open_source(CameraConfig(source="/dev/video97"))


def test_gstreamer_without_support_is_explained() -> None:
    """Without GStreamer in the OpenCV build, a pipeline string says exactly that."""
    if gstreamer_available():
        pytest.skip("this OpenCV has GStreamer")
    with pytest.raises(SourceError, match="no GStreamer support"):
        open_source(CameraConfig(source="videotestsrc ! appsink"))


def test_open_camera_wraps_only_live_sources(video: Path) -> None:
    """Files are opened as they are; a file cannot come back, so it is not wrapped."""
    source = open_camera(CameraConfig(source=str(video), pace=False))
    assert isinstance(source, VideoFileSource)
    source.close()


# --- reconnecting -------------------------------------------------------------------------------


class FakeCamera:
    """Delivers ``good`` frames, then fails every read (the cable came out)."""

    def __init__(self, good: int) -> None:
        self.good = good
        self.reads = 0
        self.closed = False

    def read(self) -> Frame | None:
        if self.reads >= self.good:
            raise SourceError("fake: read failed")
        self.reads += 1
        return Frame(self.reads - 1, float(self.reads), True, np.zeros((4, 4), np.uint8), "fake")

    def close(self) -> None:
        self.closed = True

    def describe(self) -> str:
        return "fake camera"


def flaky_opener(cameras: list[FakeCamera], failures: int) -> Callable[[], FrameSource]:
    """Opens a new FakeCamera, except ``failures`` times in a row after the first open."""
    calls = {"n": 0}

    def opener() -> FrameSource:
        calls["n"] += 1
        if 1 < calls["n"] <= 1 + failures:
            raise SourceError("fake: no device")
        camera = FakeCamera(good=3)
        cameras.append(camera)
        return camera

    return opener


def test_reconnects_with_lost_then_back_events() -> None:
    """A failing read: 'lost', backoff retries, 'back'; ids keep increasing across it."""
    cameras: list[FakeCamera] = []
    events: list[SourceEvent] = []
    source = ReconnectingSource(
        flaky_opener(cameras, failures=2),
        initial_s=0.001,
        max_s=0.004,
        on_event=events.append,
        rng=random.Random(1),
    )
    frames = [source.read() for _ in range(6)]
    assert [f.frame_id for f in frames if f is not None] == list(range(6))
    assert [e.kind for e in events] == ["lost", "back"]
    lost, back = events
    assert "read failed" in lost.reason
    assert back.attempts == 3  # two failed reopens, then one that worked
    assert back.down_s >= 0.0
    assert cameras[0].closed  # the failed camera was released before reopening
    assert source.connected
    assert source.last_event == back
    source.close()
    assert cameras[1].closed


def test_first_open_failure_is_loud() -> None:
    """A camera missing at start is raised, not retried: it is a set-up error."""

    def opener() -> FrameSource:
        raise SourceError("fake: no device")

    with pytest.raises(SourceError, match="no device"):
        ReconnectingSource(opener, initial_s=0.001, max_s=0.001)


def test_close_ends_a_reconnect_wait() -> None:
    """close() from another thread ends a read blocked in backoff; it returns None."""
    cameras: list[FakeCamera] = []
    source = ReconnectingSource(flaky_opener(cameras, failures=10**6), initial_s=30.0, max_s=30.0)
    for _ in range(3):
        source.read()
    result: list[Frame | None] = []
    reader = threading.Thread(target=lambda: result.append(source.read()))
    reader.start()
    while source.connected:  # the read has failed and the wait begun
        threading.Event().wait(0.001)
    source.close()
    reader.join(timeout=5.0)
    assert not reader.is_alive()
    assert result == [None]


def test_backoff_grows_to_the_cap_with_jitter() -> None:
    """Attempt k waits within [d/2, d] where d doubles from initial up to max."""
    delays = backoff_delays(0.5, 10.0, random.Random(7))
    caps = [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0, 10.0]
    got = [next(delays) for _ in caps]
    for delay, cap in zip(got, caps, strict=True):
        assert cap / 2 <= delay <= cap
    assert len(set(got[-3:])) == 3  # jittered, not lock-step
