"""Detection: the threshold T_V = |mu| + K sigma on residual speed, clustering, the vetoes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from service.config import DetectConfig, VisionConfig
from service.messages import Detection, EgoMotion, FlowField
from service.vision.detect import (
    Change,
    DetectorState,
    Focus,
    Residual,
    detect,
    present_at_tracks,
    residual_flow,
)
from service.vision.egomotion import no_motion
from service.vision.pipeline import Pipeline

F32 = NDArray[np.float32]
BLOCK = 16


def _field(u: F32, v: F32, weight: F32, shape: tuple[int, int] | None = None) -> FlowField:
    rows, cols = u.shape
    h, w = shape if shape is not None else (rows * BLOCK, cols * BLOCK)
    xs = np.minimum(np.arange(cols) * BLOCK + BLOCK / 2 - 0.5, w - 1).astype(np.float32)
    ys = np.minimum(np.arange(rows) * BLOCK + BLOCK / 2 - 0.5, h - 1).astype(np.float32)
    return FlowField(
        0,
        0.0,
        True,
        u.astype(np.float32),
        v.astype(np.float32),
        weight.astype(np.float32),
        xs,
        ys,
        BLOCK,
        (h, w),
    )


def _still(rows: int = 30, cols: int = 40) -> tuple[F32, F32, F32]:
    """A still, well-textured scene with 0.1 px of flow noise."""
    rng = np.random.default_rng(0)
    u = rng.normal(0.0, 0.1, (rows, cols)).astype(np.float32)
    v = rng.normal(0.0, 0.1, (rows, cols)).astype(np.float32)
    return u, v, np.full((rows, cols), 0.8, np.float32)


def _identity() -> EgoMotion:
    return EgoMotion("homography", np.eye(3), True, 1.0, 0.1)


def _warm(cfg: DetectConfig, frames: int = 20) -> DetectorState:
    """Statistics after some frames of the still scene."""
    state = DetectorState()
    for _ in range(frames):
        _, _, state, _ = detect(_field(*_still()), _identity(), cfg, state)
    return state


def test_no_motion_gives_no_detection() -> None:
    """A still camera over a still scene detects nothing, frame after frame."""
    cfg = DetectConfig()
    state = DetectorState()
    for _ in range(30):
        objects, _, state, _ = detect(_field(*_still()), _identity(), cfg, state)
        assert objects == ()


def test_a_moving_block_group_is_one_object() -> None:
    """Four blocks moving 3 px/frame against a still background merge into one detection with
    their centre and velocity."""
    cfg = DetectConfig()
    u, v, w = _still()
    u[10:12, 20:22] += 3.0
    objects, threshold, _, _ = detect(_field(u, v, w), _identity(), cfg, _warm(cfg))
    assert len(objects) == 1
    (obj,) = objects
    assert obj.area_blocks == 4
    assert obj.bbox_px == (320, 160, 32, 32)
    assert obj.center_px == pytest.approx((335.5, 175.5), abs=3.0)
    assert obj.velocity_px_per_frame[0] == pytest.approx(3.0, abs=0.3)
    assert threshold >= cfg.min_speed_px_per_frame


def test_a_poorly_textured_block_must_move_more() -> None:
    """The same residual counts in full on a textured block, not on a faint one."""
    cfg = DetectConfig()
    u, v, w = _still()
    u[10, 10] += 1.5
    u[20, 30] += 1.5
    w[20, 30] = 0.2
    objects, _, _, _ = detect(_field(u, v, w), _identity(), cfg, _warm(cfg))
    assert [o.center_px for o in objects] == [pytest.approx((167.5, 167.5), abs=1.0)]


def test_a_block_the_ego_motion_explains_is_vetoed() -> None:
    """A block whose flow says it moves, but whose compensated difference is no larger than
    its surroundings', is a mismatch, not an object."""
    cfg = DetectConfig()
    u, v, w = _still()
    u[10, 10] += 3.0
    u[20, 30] += 3.0
    peak = np.full(u.shape, 2.0, np.float32)
    peak[10, 10] = 20.0  # changed: something is there that the background does not explain
    change = Change(mean=(peak / 2).astype(np.float32), peak=peak)
    objects, _, _, _ = detect(_field(u, v, w), _identity(), cfg, _warm(cfg), change=change)
    assert [o.center_px for o in objects] == [pytest.approx((167.5, 167.5), abs=1.0)]


def test_blank_sky_statistics_are_not_the_object() -> None:
    """With only the object's blocks trusted (open sky), the threshold stays near its prior
    instead of becoming the object's own speed."""
    cfg = DetectConfig()
    u = np.zeros((30, 40), np.float32)
    v = np.zeros_like(u)
    w = np.zeros_like(u)
    u[14:16, 19:21], w[14:16, 19:21] = 1.5, 0.8
    state = DetectorState()
    hits = 0
    for _ in range(20):
        objects, threshold, state, _ = detect(_field(u, v, w), no_motion(), cfg, state)
        hits += len(objects)
        assert threshold < 1.5
    assert hits == 20


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(2, 12),
    cols=st.integers(2, 12),
    h_extra=st.integers(0, BLOCK - 1),
    w_extra=st.integers(0, BLOCK - 1),
    seed=st.integers(0, 2**16),
)
def test_detections_never_leave_the_frame(
    rows: int, cols: int, h_extra: int, w_extra: int, seed: int
) -> None:
    """Whatever the field (clipped edge blocks included), boxes and centres lie in the frame."""
    rng = np.random.default_rng(seed)
    h, w = (rows - 1) * BLOCK + 1 + h_extra, (cols - 1) * BLOCK + 1 + w_extra
    u = rng.normal(0.0, 4.0, (rows, cols)).astype(np.float32)
    v = rng.normal(0.0, 4.0, (rows, cols)).astype(np.float32)
    weight = rng.uniform(0.0, 1.0, (rows, cols)).astype(np.float32)
    cfg = DetectConfig(max_area_fraction=1.0)
    objects, _, _, _ = detect(_field(u, v, weight, (h, w)), _identity(), cfg, DetectorState())
    for o in objects:
        x, y, bw, bh = o.bbox_px
        assert x >= 0
        assert y >= 0
        assert bw > 0
        assert bh > 0
        assert x + bw <= w
        assert y + bh <= h
        assert 0.0 <= o.center_px[0] <= w - 1
        assert 0.0 <= o.center_px[1] <= h - 1


def _overlaps(a: tuple[float, ...], b: tuple[float, ...], margin: float = 8.0) -> bool:
    return (
        a[0] < b[0] + b[2] + margin
        and b[0] - margin < a[0] + a[2]
        and a[1] < b[1] + b[3] + margin
        and b[1] - margin < a[1] + a[3]
    )


# One scenario per ego-motion (seeded), an intruder of 6-20 px crossing the sky at speeds the
# block search resolves at 320x240 (objects much faster than a block per frame, or much smaller
# than one, are the block flow's limits, not the detector's).
@pytest.mark.parametrize(
    ("ego_motion", "seed"), [("pan", 1), ("roll", 0), ("forward", 2), ("vibration", 3)]
)
def test_one_moving_object_is_detected_over_each_ego_motion(ego_motion: str, seed: int) -> None:
    """A rendered intruder against the sky is a confirmed, detected track in most frames of a
    short 320x240 sequence, whatever the camera does."""
    from service.sim.suite import SequenceSpec, render_sequence

    spec = SequenceSpec(
        seed=seed,
        ego_motion=ego_motion,
        scene="sky",
        n_frames=24,
        width=320,
        height=240,
        n_objects=1,
        noise_sigma=1.0,
        brightness_drift=0.0,
    )
    pipe = Pipeline(VisionConfig())
    found = counted = 0
    for k, frame in enumerate(render_sequence(spec)):
        tracks = pipe.step(frame.image, k, k / spec.fps).tracks
        if k < 8 or not frame.objects:
            continue
        truth = frame.objects[0].bbox_px
        counted += 1
        found += any(
            t.confirmed
            and t.last_detection is not None
            and _overlaps(t.last_detection.bbox_px, truth)
            for t in tracks.tracks
        )
    assert counted >= 8
    assert found >= 0.75 * counted


def test_residual_along_an_edge_is_not_significant() -> None:
    """On a vertical edge (texture only across x) a vertical residual is the aperture
    problem, not motion; the same residual across the edge is detected."""
    cfg = DetectConfig()
    u, v, w = _still()
    tensor = np.zeros((*u.shape, 3), np.float32)
    tensor[..., 0] = tensor[..., 2] = 10.0  # isotropic texture everywhere ...
    tensor[10, 10] = tensor[20, 30] = (10.0, 0.0, 0.01)  # ... but two blocks on vertical edges
    v[10, 10] += 1.5  # along its edge
    u[20, 30] += 1.5  # across its edge
    objects, _, _, _ = detect(_field(u, v, w), _identity(), cfg, _warm(cfg), tensor=tensor)
    assert [o.center_px for o in objects] == [pytest.approx((487.5, 327.5), abs=1.0)]


def test_a_changed_edge_sliding_along_itself_is_no_object() -> None:
    """Two blocks on vertical edges whose content changed a lot (the edge of a roof against
    bright sky, its match slipped along it): the one that slid 0.9 px along its edge is no
    object; one that moves 0.9 px along it and 0.6 px across it (an object over the edge)
    is, on its plain speed (the default configuration). With ``own_change_speed_ratio`` 0 both
    count."""
    u, v, w = _still()
    tensor = np.zeros((*u.shape, 3), np.float32)
    tensor[..., 0] = tensor[..., 2] = 10.0
    tensor[10, 10] = tensor[20, 30] = (10.0, 0.0, 0.01)  # vertical edges
    v[10, 10] += 0.9  # along its edge only
    v[20, 30] += 0.9  # along its edge ...
    u[20, 30] += 0.6  # ... and across it
    peak = np.full(u.shape, 2.0, np.float32)
    peak[10, 10] = peak[20, 30] = 20.0  # both changed a lot
    change = Change(mean=(peak / 2).astype(np.float32), peak=peak)
    found = {}
    default = DetectConfig().own_change_speed_ratio
    for ratio in (default, 0.0):
        cfg = DetectConfig(own_change_speed_ratio=ratio)
        objects, threshold, _, _ = detect(
            _field(u, v, w), _identity(), cfg, _warm(cfg), change=change, tensor=tensor
        )
        assert 0.8 <= threshold < 0.95  # both plain speeds above it, neither tested speed
        found[ratio] = sorted(o.center_px for o in objects)
    assert found[default] == [pytest.approx((487.5, 327.5), abs=1.0)]
    assert found[0.0] == [
        pytest.approx((167.5, 167.5), abs=1.0),
        pytest.approx((487.5, 327.5), abs=1.0),
    ]


def _wisps_under_a_pan() -> tuple[F32, F32, F32]:
    """A frame the ego-motion could not be fitted to: 40 scattered wisps of cloud (trusted
    blocks) that the camera's pan moves by -8 +- 0.6 px/frame, the rest blank sky, and a
    2x2-block object moving at -4 px/frame: 4 px/frame against the cloud."""
    rng = np.random.default_rng(3)
    u = np.zeros((30, 40), np.float32)
    v = np.zeros_like(u)
    w = np.zeros_like(u)
    cells = rng.choice(30 * 40, size=40, replace=False)
    r, c = np.divmod(cells, 40)
    away = (np.abs(r - 15) > 3) | (np.abs(c - 20) > 3)  # none next to the object
    r, c = r[away], c[away]
    u[r, c] = -8.0 + rng.normal(0.0, 0.6, r.size)
    v[r, c] = rng.normal(0.0, 0.6, r.size)
    w[r, c] = 0.8
    u[14:16, 19:21], w[14:16, 19:21] = -4.0, 0.8
    return u, v, w


def test_without_an_ego_fit_the_object_moves_against_the_rest() -> None:
    """Ego-motion not fitted (identity, not valid): against no motion every wisp of cloud
    "moves" (faster than the object); against the trusted blocks outside its own patch, only
    the object does."""
    field = _field(*_wisps_under_a_pan())
    state = DetectorState()
    for _ in range(10):
        objects, _, state, _ = detect(field, no_motion(), DetectConfig(), state)
        (obj,) = objects
        assert obj.center_px == pytest.approx((319.5, 239.5), abs=4.0)
        # Its velocity is against the cloud's: -4 - (-8) px/frame.
        assert obj.velocity_px_per_frame[0] == pytest.approx(4.0, abs=0.5)
    # Off: the wisps are detections until the statistics take the pan's speed for noise;
    # then the object, slower than the pan, is lost too.
    state, wisps = DetectorState(), 0
    for _ in range(10):
        objects, _, state, _ = detect(field, no_motion(), DetectConfig(against_rest=False), state)
        wisps += sum(o.center_px != pytest.approx((319.5, 239.5), abs=16.0) for o in objects)
    assert wisps > 20
    assert objects == ()


def test_without_an_ego_fit_a_lone_object_on_blank_sky_stays() -> None:
    """With too few trusted blocks besides the object there is no rest to take the
    background's motion from: the object is detected against no motion, as before."""
    u = np.zeros((30, 40), np.float32)
    v = np.zeros_like(u)
    w = np.zeros_like(u)
    u[14:16, 19:21], w[14:16, 19:21] = -4.0, 0.8
    u[2, 2], w[2, 2] = -8.0, 0.8  # one wisp: fewer than a rest needs
    cfg = DetectConfig()
    state = DetectorState()
    for _ in range(10):
        objects, _, state, _ = detect(_field(u, v, w), no_motion(), cfg, state)
        assert [o.velocity_px_per_frame[0] for o in objects if o.area_blocks == 4] == [
            pytest.approx(-4.0, abs=0.1)
        ]


_PRESENCE = DetectConfig()  # on by default: presence_ratio 8


def _presence_scene() -> tuple[FlowField, Residual, Change]:
    """A still scene whose compensated difference is 2 grey levels but 24 at blocks (10, 10)
    and (10, 11), and 24 at (20, 30), far from anything tracked."""
    u, v, w = _still()
    field = _field(u, v, w)
    peak = np.full(u.shape, 2.0, np.float32)
    peak[10, 10:12] = 24.0
    peak[20, 30] = 24.0
    return field, residual_flow(field, _identity()), Change(mean=peak / 2, peak=peak)


def test_a_confirmed_track_stays_present_where_the_difference_shows_it() -> None:
    """A track expected at the changed pair of blocks is present there (one detection, cue
    "change", centred between them); the changed block nobody expects starts nothing."""
    field, res, change = _presence_scene()
    focus = [Focus(175.5, 167.5, 24.0)]
    found = present_at_tracks(field, res, change, _PRESENCE, focus=focus, objects=())
    assert len(found) == 1
    assert found[0].cue == "change"
    assert found[0].center_px == pytest.approx((175.5, 167.5), abs=1.0)
    assert found[0].area_blocks == 2
    assert present_at_tracks(field, res, change, _PRESENCE, focus=(), objects=()) == ()


def test_presence_needs_a_miss_a_large_change_and_the_option_on() -> None:
    """No presence where a detection of this frame is near the track already, where the change
    is below presence_min_change grey levels or presence_ratio times its surroundings', or
    with presence_ratio 0 (off)."""
    field, res, change = _presence_scene()
    focus = [Focus(175.5, 167.5, 24.0)]
    seen = Detection((160, 160, 32, 16), (176.0, 168.0), (1.0, 0.0), 0.0, 2, 1.5)
    cfg = _PRESENCE
    assert present_at_tracks(field, res, change, cfg, focus=focus, objects=(seen,)) == ()
    for off in (
        _PRESENCE.model_copy(update={"presence_min_change": 30.0}),
        _PRESENCE.model_copy(update={"presence_ratio": 15.0}),
        _PRESENCE.model_copy(update={"presence_ratio": 0.0}),
    ):
        assert present_at_tracks(field, res, change, off, focus=focus, objects=()) == ()
    assert present_at_tracks(field, res, change, cfg, focus=focus, objects=())


def test_the_floor_from_the_frames_own_tail_finds_a_slow_object_on_a_clean_frame() -> None:
    """A 2 x 2 block object at 0.65 px/frame on a clean background (0.1 px of noise): the fixed
    floor (0.8) hides it; the floor from the frame's own tail (2 x its 99th percentile, about
    0.3 px, not below 0.4) lets it through. Off by default, and never above the fixed floor."""
    u, v, w = _still()
    u[10:12, 20:22] = 0.65
    v[10:12, 20:22] = 0.0
    fixed = DetectConfig()
    assert fixed.tail_floor_ratio == 0.0
    objects, threshold, _, _ = detect(_field(u, v, w), _identity(), fixed, _warm(fixed))
    assert objects == ()
    assert threshold == fixed.min_speed_px_per_frame
    tail = DetectConfig(tail_floor_ratio=2.0, tail_floor_min_px_per_frame=0.4)
    objects, threshold, _, _ = detect(_field(u, v, w), _identity(), tail, _warm(tail))
    assert 0.4 <= threshold < 0.65
    assert [o.bbox_px for o in objects] == [(320, 160, 32, 32)]
    # A noisy frame's tail (2 x about 1.8 px) lies above the fixed floor, which stands (the
    # statistics, warmed on the clean scene, stay below it for one frame).
    noisy_u, noisy_v = (a * 6.0 for a in _still()[:2])
    _, threshold, _, _ = detect(_field(noisy_u, noisy_v, w), _identity(), tail, _warm(tail))
    assert threshold == tail.min_speed_px_per_frame
    # A minimum set above the fixed floor does not raise it.
    high = DetectConfig(tail_floor_ratio=2.0, tail_floor_min_px_per_frame=1.0)
    _, threshold, _, _ = detect(_field(u, v, w), _identity(), high, _warm(high))
    assert threshold == high.min_speed_px_per_frame
    # Too few trusted blocks to tell a tail: the fixed floor.
    few = np.zeros_like(w)
    few[:5, :5] = 0.8
    _, threshold, _, _ = detect(_field(u, v, few), _identity(), tail, _warm(tail))
    assert threshold == tail.min_speed_px_per_frame
