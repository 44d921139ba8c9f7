"""The appearance cue: spots on a plain background, promoted when they loom or drift."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from service.config import AppearanceConfig
from service.vision.appearance import Candidate, WatchState, find_candidates, watch

CFG = AppearanceConfig()
H, W = 240, 320
HORIZON = 120
AXIS = (0.5 * (W - 1), 0.5 * (H - 1))  # the frame's centre, about which the camera rolls


def _scene(seed: int, texture: bool = False) -> np.ndarray:
    """Sky (a gentle gradient) over hazy ground, the horizon at row HORIZON; float grey."""
    rng = np.random.default_rng(seed)
    img = np.empty((H, W))
    img[:HORIZON] = np.linspace(190.0, 205.0, HORIZON)[:, None]
    img[HORIZON:] = 140.0 - np.linspace(0.0, 30.0, H - HORIZON)[:, None]
    if texture:  # fields and trees: blobs of every size below the horizon
        blobs = rng.normal(0.0, 40.0, (H // 4, W // 4))
        img[HORIZON:] += np.kron(blobs, np.ones((4, 4)))[HORIZON:]
    return img + rng.normal(0.0, 2.0, img.shape)


def _spot(img: np.ndarray, x: float, y: float, sigma: float, contrast: float) -> np.ndarray:
    rows, cols = np.indices(img.shape)
    return img + contrast * np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / (2 * sigma * sigma))


def _u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("contrast", [-60.0, 40.0])
@pytest.mark.parametrize("y", [60.0, HORIZON + 0.5])  # on the sky, and astride the horizon
def test_a_spot_on_sky_or_horizon_is_the_only_candidate(contrast: float, y: float) -> None:
    found = find_candidates(_u8(_spot(_scene(1), 200.0, y, 1.5, contrast)), CFG)
    assert len(found) == 1
    (c,) = found
    assert c.center_px == pytest.approx((200.0, y), abs=0.7)
    assert 2.0 < c.size_px < 8.0
    assert c.ratio >= CFG.min_ratio


def test_the_horizon_alone_gives_no_candidate() -> None:
    assert find_candidates(_u8(_scene(2)), CFG) == ()


def test_a_spot_in_texture_is_not_a_candidate_but_one_on_the_sky_is() -> None:
    img = _spot(_spot(_scene(4, texture=True), 100.0, 200.0, 1.5, -60.0), 250.0, 50.0, 1.5, -60.0)
    found = find_candidates(_u8(img), CFG)
    assert tuple(round(v) for v in found[0].center_px) == (250, 50)  # the highest ratio
    # the spot in the texture is not told from it (the texture's own extremes may be, a few)
    assert not any(abs(c.center_px[0] - 100) < 3 and abs(c.center_px[1] - 200) < 3 for c in found)
    assert found[0].ratio > 2 * max((c.ratio for c in found[1:]), default=0.0)


def test_a_larger_spot_measures_larger() -> None:
    sizes = [
        find_candidates(_u8(_spot(_scene(5), 160.0, 60.0, s, -60.0)), CFG)[0].size_px
        for s in (1.0, 2.0, 3.0)
    ]
    assert sizes[0] < sizes[1] < sizes[2]


@pytest.mark.parametrize(
    "image",
    [np.zeros((10, 10), np.float32), np.zeros((10, 10, 3), np.uint8)],
    ids=["float", "colour"],
)
def test_bad_images_are_refused(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match="2-D uint8"):
        find_candidates(image, CFG)


def _candidate(x: float, y: float, size: float) -> Candidate:
    box = (int(x - size / 2), int(y - size / 2), int(size), int(size))
    return Candidate(box, (x, y), size, size, 50.0, 10.0)


def _run(
    n: int,
    center: Callable[[int], tuple[float, float]],
    size: Callable[[int], float],
    ego: np.ndarray | Callable[[int], np.ndarray | None] | None = None,
    cfg: AppearanceConfig = CFG,
) -> list[int]:
    """Frames (0-based) at which a detection came out; ``ego`` may change with the frame."""
    state, out = WatchState(), []
    for k in range(n):
        m = ego(k) if callable(ego) else ego
        state, dets = watch(
            state, (_candidate(*center(k), size(k)),), cfg, axis_px=AXIS, fps=30.0, ego=m
        )
        if dets:
            assert [d.cue for d in dets] == ["appearance"]
            out.append(k)
    return out


def _zoom(s: float, cx: float = 160.0, cy: float = 120.0) -> np.ndarray:
    """current -> previous for a background that grows by ``s`` per frame about (cx, cy)."""
    inv = 1.0 / s
    return np.array([[inv, 0, cx * (1 - inv)], [0, inv, cy * (1 - inv)], [0, 0, 1.0]])


def test_a_still_spot_of_steady_size_is_never_promoted() -> None:
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.08, 200)
    assert _run(200, lambda k: (100.0, 60.0), lambda k: 5.0 * math.exp(noise[k])) == []


def test_a_looming_spot_is_promoted_after_min_frames_and_stays() -> None:
    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 0.08, 90)  # a flapping bird's size is noisy
    frames = _run(90, lambda k: (100.0, 60.0), lambda k: 5.0 * math.exp(0.4 * k / 30 + noise[k]))
    assert frames, "never promoted"
    assert CFG.min_frames + CFG.promote_frames - 2 <= frames[0] <= 60
    assert len(frames) >= 0.8 * (90 - frames[0])  # a detection while it goes on looming


def test_a_spot_whose_size_stepped_up_once_is_not_looming() -> None:
    """A far spot on the horizon whose measured size steps from 5.5 to 8.3 px once (merging
    with a neighbour, as in the real clip V_DRONE_032) and then holds fits a rising line over
    its window; it is not promoted while the recent half of its samples is flat, and not
    after the step leaves the window either. A spot that rises as much, steadily, is."""
    rng = np.random.default_rng(2)
    noise = rng.normal(0.0, 0.02, 120)

    def stepped(k: int) -> float:
        return (5.5 if k < 60 else 8.3) * math.exp(noise[k])

    frames = _run(120, lambda k: (100.0, 60.0), stepped)
    half = CFG.history_frames // 2
    # Only while the step is still inside the recent half, if at all.
    assert all(60 <= k < 60 + half for k in frames), frames
    rise = math.log(8.3 / 5.5) / CFG.history_frames  # the same rise, spread over the window
    steady = _run(120, lambda k: (100.0, 60.0), lambda k: 5.5 * math.exp(rise * k + noise[k]))
    assert len(steady) > 60


def test_a_spot_drifting_against_the_background_is_promoted() -> None:
    frames = _run(60, lambda k: (100.0 + 0.5 * k, 60.0), lambda k: 5.0)
    first = CFG.min_frames - 1 + CFG.promote_frames - 1  # the first frame both allow
    assert frames[:1] == [first]


def test_a_spot_growing_with_the_background_is_not_promoted() -> None:
    """Forward flight: every far thing grows with the ego-motion's zoom; only growth beyond
    the background's counts."""
    s = math.exp(0.3 / 30)
    ego = _zoom(s)
    # a fixed point of the background 40 px right of the centre, carried by the zoom
    frames = _run(90, lambda k: (160.0 + 40.0 * s**k, 120.0), lambda k: 5.0 * s**k, ego=ego)
    assert frames == []
    # the same growth with the camera still is looming
    assert _run(90, lambda k: (200.0, 120.0), lambda k: 5.0 * s**k) != []


def test_a_spot_not_seen_for_longer_than_max_misses_is_forgotten() -> None:
    state, _ = watch(WatchState(), (_candidate(50.0, 50.0, 5.0),), CFG, axis_px=AXIS)
    for _ in range(CFG.max_misses):
        state, _ = watch(state, (), CFG, axis_px=AXIS)
    assert len(state.watches) == 1
    state, _ = watch(state, (), CFG, axis_px=AXIS)
    assert state.watches == ()


def _roll(deg: float, cx: float = 160.0, cy: float = 120.0) -> np.ndarray:
    """current -> previous for a camera rolling by ``deg`` per frame about (cx, cy)."""
    a = math.radians(-deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, cx - c * cx + s * cy], [s, c, cy - s * cx - c * cy], [0, 0, 1.0]])


def test_a_looming_spot_swept_across_the_image_is_watched_afresh() -> None:
    """The camera turns: the background (and the spot with it) races across the image, and
    the spot's growth is not trusted; its own jitter (wings beating) is no sweep."""
    grow = lambda k: 5.0 * math.exp(0.6 * k / 30)  # noqa: E731
    pan = np.array([[1.0, 0, -2.0], [0, 1.0, 0], [0, 0, 1.0]])  # 2 px/frame to the right
    assert _run(60, lambda k: (60.0 + 2.0 * k, 60.0), grow, ego=pan) == []
    jitter = lambda k: (100.0 + 2.0 * (k % 2), 60.0)  # noqa: E731
    assert _run(60, jitter, grow) != []


def test_a_looming_spot_the_camera_rolls_is_watched_afresh() -> None:
    """Rolled by more than max_roll_deg, its extent along the line is another: start over."""
    grow = lambda k: 5.0 * math.exp(0.6 * k / 30)  # noqa: E731
    ego = _roll(0.5)  # 0.5 deg a frame: past 3 deg within 7 frames, before min_frames
    # the spot at the roll's centre, so it does not move in the image
    assert _run(60, lambda k: (160.0, 120.0), grow, ego=ego) == []
    assert _run(60, lambda k: (160.0, 120.0), grow) != []  # without the roll it is promoted


def test_a_detection_stays_one_for_hold_frames_when_the_camera_starts_rolling() -> None:
    """Promoted, then our own sidestep banks the camera: the roll has the spot watched afresh
    every few frames (never long enough to be promoted again), yet it stays a detection for
    hold_frames sightings; without the hold it vanishes as soon as the roll passes max_roll_deg."""
    grow = lambda k: 5.0 * math.exp(0.6 * k / 30)  # noqa: E731
    banking = lambda k: None if k < 60 else _roll(0.5)  # noqa: E731
    at_centre = lambda k: (160.0, 120.0)  # noqa: E731
    held = _run(150, at_centre, grow, ego=banking)
    assert 59 in held  # promoted before the roll
    first_reset = 60 + math.ceil(CFG.max_roll_deg / 0.5)
    assert set(range(60, first_reset + CFG.hold_frames - 2)) <= set(held)
    assert [k for k in held if k >= first_reset + CFG.hold_frames + 1] == []
    dropped = _run(150, at_centre, grow, ego=banking, cfg=CFG.model_copy(update={"hold_frames": 0}))
    assert 59 in dropped
    assert [k for k in dropped if k > first_reset] == []


def test_a_detection_that_stops_looming_ends_as_without_the_hold() -> None:
    """The hold is for a spot watched afresh, which cannot be judged yet: one still watched
    and judged no longer looming ends as it would without the hold (false alarms do not
    linger)."""
    grow = lambda k: 5.0 * math.exp(0.6 * min(k, 60) / 30)  # noqa: E731 - grows, then holds
    at = lambda k: (100.0, 60.0)  # noqa: E731
    frames = _run(150, at, grow)
    assert 59 in frames
    assert max(frames) < 60 + CFG.history_frames
    assert frames == _run(150, at, grow, cfg=CFG.model_copy(update={"hold_frames": 0}))
