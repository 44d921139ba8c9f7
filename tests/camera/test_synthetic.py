"""The synthetic camera: rendered frames from a pose and intruders, as a FrameSource."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from service.camera.sources import FrameSource
from service.camera.synthetic import SyntheticSource, intrinsics_for
from service.config import CameraConfig
from service.errors import SourceError
from service.sim.scene import CameraPose, Intruder, World

CFG = CameraConfig(width=96, height=72, fps=25.0)
REPO = Path(__file__).resolve().parents[2]
POSE = CameraPose((0.0, 0.0, -30.0), 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def world() -> World:
    return World(3)  # building the textures is the slow part: share it


class Encounter:
    """Records the times it was asked about; one bird ahead."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def __call__(self, t_s: float) -> Sequence[Intruder]:
        self.times.append(t_s)
        return [Intruder(1, (30.0, 0.0, -30.0), 1.0, "bird", "dark")]


def test_is_a_frame_source_with_truth(world: World) -> None:
    """Frames of the configured size with increasing ids and ground truth of the bird."""
    encounter = Encounter()
    source: FrameSource = SyntheticSource(
        CFG, pose=lambda: POSE, intruders=encounter, world=world, pace=False
    )
    frames = [source.read() for _ in range(3)]
    assert [f.frame_id for f in frames if f is not None] == [0, 1, 2]
    assert all(f is not None and f.image.shape == (72, 96, 3) for f in frames)
    assert encounter.times == pytest.approx([0.0, 0.04, 0.08])  # frame_id / fps, unpaced
    assert isinstance(source, SyntheticSource)
    assert [o.id for o in source.last_truth] == [1]
    assert "96x72" in source.describe()
    source.close()
    assert source.read() is None


def test_same_seed_same_frames(world: World) -> None:
    """Rendering is deterministic in the seed (replays are reproducible)."""
    images = []
    for _ in range(2):
        source = SyntheticSource(
            CFG, pose=lambda: POSE, intruders=Encounter(), world=world, seed=5, pace=False
        )
        frame = source.read()
        assert frame is not None
        images.append(frame.image)
    assert np.array_equal(images[0], images[1])


def test_paced_at_the_configured_rate(world: World) -> None:
    """Paced, frame n is delivered n / fps after the first and intruders see that time."""
    now = [10.0]
    encounter = Encounter()
    source = SyntheticSource(
        CFG,
        pose=lambda: POSE,
        intruders=encounter,
        world=world,
        clock=lambda: now[0],
        sleep=lambda s: now.__setitem__(0, now[0] + s),
    )
    stamps = []
    for _ in range(3):
        frame = source.read()
        assert frame is not None
        stamps.append(frame.t_capture)
    assert [t - stamps[0] for t in stamps] == pytest.approx([0.0, 0.04, 0.08])
    assert encounter.times == pytest.approx([0.0, 0.04, 0.08])


def test_intrinsics_from_config() -> None:
    """Explicit fx/fy/cx/cy win over hfov_deg."""
    explicit = CameraConfig(width=96, height=72, fx=100.0, fy=100.0, cx=47.5, cy=35.5)
    assert intrinsics_for(explicit).fx == 100.0
    assert intrinsics_for(CFG).cx == pytest.approx(47.5)


def test_a_render_process_renders_the_same_frames(world: World) -> None:
    """Rendered in a child process, the frames and their truth are the in-process ones, frame
    for frame (the child's noise comes from the same seed); closing ends the child."""
    sources = [
        SyntheticSource(
            CFG,
            pose=lambda: POSE,
            intruders=Encounter(),
            world=world,
            seed=5,
            pace=False,
            process=process,
        )
        for process in (False, True)
    ]
    local, remote = sources
    assert remote.renderer is not None
    assert "child process" in remote.describe()
    try:
        for _ in range(3):
            a, b = local.read(), remote.read()
            assert a is not None
            assert b is not None
            assert np.array_equal(a.image, b.image)
            assert local.last_truth == remote.last_truth
            assert len(remote.last_truth) == 1
        assert remote.renderer.cpu_s() > 0.0  # the child did the work
    finally:
        remote.close()
    assert remote.renderer.pid is not None
    assert not _alive(remote.renderer.pid)


def _rendered_apart(world: World) -> SyntheticSource:
    """An unpaced synthetic camera of ``world`` rendering in a child process."""
    return SyntheticSource(
        CFG, pose=lambda: POSE, intruders=Encounter(), world=world, pace=False, process=True
    )


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize(
    ("sig", "survives"), [(signal.SIGKILL, False), (signal.SIGTERM, True)], ids=["KILL", "TERM"]
)
def test_a_signal_to_the_render_process(world: World, sig: signal.Signals, survives: bool) -> None:
    """Killed (a crash): the next read fails naming the synthetic camera, without hanging.
    SIGTERM (systemd's stop reaches the whole cgroup): the child lives on, since the service
    ends it by closing the pipe, so a shutdown is not mistaken for a failed camera."""
    source = _rendered_apart(world)
    assert source.renderer is not None
    assert source.renderer.pid is not None
    try:
        assert source.read() is not None
        os.kill(source.renderer.pid, sig)
        if survives:
            assert source.read() is not None
        else:
            with pytest.raises(SourceError, match="synthetic camera: the renderer process ended"):
                source.read()
    finally:
        source.close()
    assert not _alive(source.renderer.pid)


def test_a_render_that_times_out_breaks_the_renderer(world: World) -> None:
    """No answer in time: the read fails, the child is ended, and every later read fails too
    (a late reply must never answer the next request)."""
    source = _rendered_apart(world)
    renderer = source.renderer
    assert renderer is not None
    assert renderer.pid is not None
    try:
        assert source.read() is not None
        os.kill(renderer.pid, signal.SIGSTOP)  # stuck
        renderer.timeout_s = 0.2  # a short deadline for the test
        with pytest.raises(SourceError, match=r"no frame within 0\.2 s"):
            source.read()
        with pytest.raises(SourceError, match=r"no frame within 0\.2 s"):
            source.read()
    finally:
        source.close()
    assert not _alive(renderer.pid)


def test_an_unclosed_render_process_does_not_hold_up_the_exit(tmp_path: Path) -> None:
    """A renderer nobody closed (a stage cancelled mid-read, a reference cycle) still lets the
    interpreter exit: its pipe closes before multiprocessing joins its children."""
    script = tmp_path / "leave_it_open.py"
    script.write_text(
        "from service.camera.synthetic import SyntheticSource\n"
        "from service.config import CameraConfig\n"
        "from service.sim.scene import CameraPose, World\n"
        "if __name__ == '__main__':\n"
        "    pose = CameraPose((0.0, 0.0, -30.0), 0.0, 0.0, 0.0)\n"
        "    source = SyntheticSource(CameraConfig(width=96, height=72), pose=lambda: pose,\n"
        "        intruders=lambda t: [], world=World(1), pace=False, process=True)\n"
        "    assert source.read() is not None\n"
        "    kept = [source]\n"
        "    kept.append(kept)  # a cycle: nothing closes it before the exit\n"
    )
    done = subprocess.run(
        [sys.executable, str(script)],
        check=False,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr


def test_a_render_process_builds_a_world_not_given_itself() -> None:
    """Without a world the child builds the seed's own (its textures stay out of the service):
    the frames are those of that world rendered here."""
    here = SyntheticSource(CFG, pose=lambda: POSE, intruders=Encounter(), seed=4, pace=False)
    apart = SyntheticSource(
        CFG, pose=lambda: POSE, intruders=Encounter(), seed=4, pace=False, process=True
    )
    try:
        a, b = here.read(), apart.read()
        assert a is not None
        assert b is not None
        assert np.array_equal(a.image, b.image)
    finally:
        apart.close()
