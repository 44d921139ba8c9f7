"""Tests for the synthetic evaluation sequences and their ground truth."""

import itertools

import cv2
import numpy as np
import pytest

from service.sim.scene import Intrinsics, flow_at_points
from service.sim.suite import (
    EGO_MOTIONS,
    SCENES,
    SequenceSpec,
    flow_pair,
    render_sequence,
    suite_specs,
    synthetic_spec,
)


@pytest.fixture(scope="module")
def object_sequences() -> dict[str, list]:
    """One short 320x240 object sequence per ego-motion, rendered once."""
    out = {}
    for i, ego in enumerate(EGO_MOTIONS):
        spec = SequenceSpec(
            seed=40 + i,
            ego_motion=ego,
            scene=SCENES[i % len(SCENES)],
            n_frames=30,
            width=320,
            height=240,
            n_objects=2,
        )
        out[ego] = [spec, list(render_sequence(spec))]
    return out


def test_suite_covers_every_ego_motion_with_every_scene():
    """The default 24 sequences contain all 12 ego-motion x scene combinations twice."""
    specs = suite_specs()
    combos = [(s.ego_motion, s.scene) for s in specs]
    for combo in itertools.product(EGO_MOTIONS, SCENES):
        assert combos.count(combo) == 2


@pytest.mark.parametrize("n", [1, 4, 5, 7, 12, 13, 24, 50])
def test_at_least_a_quarter_of_sequences_have_no_object(n):
    """However many sequences are asked for, at least a quarter have no object."""
    specs = suite_specs(n, n_frames=10)
    assert len(specs) == n
    assert sum(s.n_objects == 0 for s in specs) >= n / 4


def test_no_object_sequences_span_ego_motions_and_scenes():
    """The no-object sequences are not all the same kind of motion or scene."""
    empty = [s for s in suite_specs() if s.n_objects == 0]
    assert {s.ego_motion for s in empty} == set(EGO_MOTIONS)
    assert {s.scene for s in empty} == set(SCENES)


def test_object_sequences_have_one_to_three_objects():
    """Sequences with objects have between one and three."""
    counts = {s.n_objects for s in suite_specs() if s.n_objects}
    assert counts <= {1, 2, 3}


def test_suite_varies_noise_drift_and_jpeg():
    """Noise, brightness drift and JPEG quality differ across the suite."""
    specs = suite_specs()
    assert len({s.noise_sigma for s in specs}) >= 3
    assert len({s.brightness_drift for s in specs}) >= 3
    assert any(s.jpeg_quality is None for s in specs)
    assert any(s.jpeg_quality is not None for s in specs)


def test_suite_specs_are_deterministic():
    """The same arguments give the same specs, another seed different ones."""
    assert suite_specs(seed=3) == suite_specs(seed=3)
    assert suite_specs(seed=3) != suite_specs(seed=4)


def test_render_sequence_yields_n_frames_of_bgr_uint8():
    """render_sequence yields n_frames frames, (H, W, 3) uint8, indexed and timed."""
    spec = SequenceSpec(
        seed=5, ego_motion="pan", scene="horizon", n_frames=4, width=160, height=120
    )
    frames = list(render_sequence(spec))
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.t_s for f in frames] == pytest.approx([0.0, 1 / 30, 2 / 30, 3 / 30])
    for f in frames:
        assert f.image.shape == (120, 160, 3)
        assert f.image.dtype == np.uint8


def test_boxes_lie_inside_the_frame(object_sequences):
    """Every ground-truth box lies inside the image."""
    for spec, frames in object_sequences.values():
        for f in frames:
            for o in f.objects:
                x, y, w, h = o.bbox_px
                assert 0 <= x <= x + w <= spec.width
                assert 0 <= y <= y + h <= spec.height
                assert min(w, h) >= 1


def test_objects_are_in_view_most_of_the_sequence(object_sequences):
    """Each object is reported in most frames."""
    for spec, frames in object_sequences.values():
        for ident in range(1, spec.n_objects + 1):
            seen = sum(any(o.id == ident for o in f.objects) for f in frames)
            assert seen >= 0.7 * len(frames), (spec.ego_motion, ident)


def test_objects_span_three_to_forty_pixels(object_sequences):
    """Reported objects are between about 3 and 40 px across."""
    sizes = [
        o.size_px for _, frames in object_sequences.values() for f in frames for o in f.objects
    ]
    assert min(sizes) >= 2.5
    assert max(sizes) <= 42.0


def test_objects_move_differently_from_the_background(object_sequences):
    """An object's image motion differs from the background flow there by >= 1 px/frame."""
    for spec, frames in object_sequences.values():
        intr = Intrinsics.from_hfov(spec.width, spec.height, spec.hfov_deg)
        relative = []
        for prev, cur in itertools.pairwise(frames):
            before = {o.id: o.center_px for o in prev.objects}
            for o in cur.objects:
                if o.id in before:
                    own = np.subtract(o.center_px, before[o.id])
                    bg = flow_at_points(intr, prev.pose, cur.pose, np.array([o.center_px]))[0]
                    relative.append(float(np.hypot(*(own - bg))))
        assert np.mean(np.array(relative) >= 1.0) >= 0.7, spec.ego_motion


def test_render_sequence_is_deterministic():
    """The same spec renders the same pixels."""
    spec = SequenceSpec(
        seed=8, ego_motion="vibration", scene="sky", n_frames=2, width=96, height=72
    )
    a = [f.image for f in render_sequence(spec)]
    b = [f.image for f in render_sequence(spec)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_synthetic_spec_always_has_an_object():
    """synthetic_spec gives at least one object for any seed, deterministically."""
    for seed in range(30):
        spec = synthetic_spec(seed, n_frames=10)
        assert spec.n_objects >= 1
        assert spec == synthetic_spec(seed, n_frames=10)


def test_flow_pair_flow_explains_the_motion():
    """Warping flow_pair's previous frame by its flow matches the current frame better."""
    prev, cur, flow = flow_pair(2, 320, 240, "pan", "ground")
    assert prev.shape == cur.shape == (240, 320, 3)
    assert flow.shape == (240, 320, 2)
    assert flow.dtype == np.float32
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float32)
    warped = cv2.remap(prev, xx - flow[..., 0], yy - flow[..., 1], cv2.INTER_LINEAR)
    inner = (slice(10, -10), slice(10, -10))
    err = np.abs(warped.astype(float) - cur)[inner].mean()
    still = np.abs(prev.astype(float) - cur)[inner].mean()
    assert err < still / 2


def test_sequence_spec_rejects_unknown_ego_motion():
    """An ego-motion outside EGO_MOTIONS is refused."""
    with pytest.raises(ValueError, match="ego_motion"):
        SequenceSpec(seed=0, ego_motion="loop", scene="sky")
