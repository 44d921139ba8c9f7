"""The synthetic camera: rendered frames from a pose and intruders, as a FrameSource."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from service.camera.sources import FrameSource
from service.camera.synthetic import SyntheticSource, intrinsics_for
from service.config import CameraConfig
from service.sim.scene import CameraPose, Intruder, World

CFG = CameraConfig(width=96, height=72, fps=25.0)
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
