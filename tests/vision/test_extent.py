"""A detection's extent from its own pixels: centre and size finer than its blocks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.config import DetectConfig
from service.messages import Detection
from service.vision import extent
from service.vision.detect import Change
from service.vision.extent import block_size_px, refine_extent

CFG = DetectConfig()
BLOCK = 16


def _detection(bbox: tuple[int, int, int, int]) -> Detection:
    x, y, w, h = bbox
    return Detection(bbox, (x + w / 2, y + h / 2), (1.0, 0.0), 0.0, 1, 2.0)


def _sky(seed: int, shape: tuple[int, int] = (240, 320), noise: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = np.linspace(170.0, 200.0, shape[0])[:, None]  # a gentle gradient, as sky has
    return rows + rng.normal(0.0, noise, shape) + np.zeros(shape)


def _blocks_around(x0: float, y0: float, x1: float, y1: float) -> tuple[int, int, int, int]:
    bx0, by0 = int(x0 // BLOCK) * BLOCK, int(y0 // BLOCK) * BLOCK
    bx1, by1 = (int(x1 // BLOCK) + 1) * BLOCK, (int(y1 // BLOCK) + 1) * BLOCK
    return bx0, by0, bx1 - bx0, by1 - by0


@settings(max_examples=30, deadline=None)
@given(
    rect=st.tuples(
        st.floats(100.0, 220.0), st.floats(80.0, 160.0), st.floats(6.0, 30.0), st.floats(4.0, 20.0)
    ),
    dark=st.booleans(),
    seed=st.integers(0, 1000),
)
def test_an_object_on_sky_gets_its_own_centre_and_size(
    rect: tuple[float, float, float, float], dark: bool, seed: int
) -> None:
    """A rectangle on noisy sky, found as whole blocks: the refined centre is within half a pixel
    and the size within 10 % of the rectangle's (partial pixels at its edges included)."""
    cx, cy, w, h = rect
    sky = _sky(seed)
    ys, xs = np.indices(sky.shape)
    # Exact area coverage of each pixel [i, i+1) by the rectangle [x0, x1) x [y0, y1).
    x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2
    cover = np.clip(np.minimum(xs + 1, x1) - np.maximum(xs, x0), 0, 1) * np.clip(
        np.minimum(ys + 1, y1) - np.maximum(ys, y0), 0, 1
    )
    image = np.clip(sky + (-90.0 if dark else 60.0) * cover, 0, 255).astype(np.uint8)
    det = _detection(_blocks_around(x0, y0, x1, y1))
    out = refine_extent(det, image, BLOCK, CFG)
    # Pixel i's centre is at index i: the rectangle's centre in index coordinates is c - 0.5.
    assert out.center_px[0] == pytest.approx(cx - 0.5, abs=0.5)
    assert out.center_px[1] == pytest.approx(cy - 0.5, abs=0.5)
    assert out.size_px == pytest.approx(math.sqrt(w * h), rel=0.1)
    assert out.span_px == pytest.approx(max(w, h), abs=2.0)  # whole pixels, partial ones in
    bx, by, bw, bh = out.bbox_px
    assert bx <= x0 + 1
    assert by <= y0 + 1
    assert bx + bw >= x1 - 1
    assert by + bh >= y1 - 1


def test_a_textured_background_keeps_the_blocks() -> None:
    """Over texture the background's spread swamps the object: the blocks' estimate stays."""
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (240, 320)).astype(np.uint8)
    image[100:110, 150:162] = 0
    det = _detection((144, 96, 32, 16))
    out = refine_extent(det, image, BLOCK, CFG)
    assert out.bbox_px == det.bbox_px
    assert out.center_px == det.center_px
    assert out.span_px == 0.0  # no span from blocks
    assert out.size_px == pytest.approx(block_size_px(det))


def test_an_object_overflowing_the_largest_window_keeps_the_blocks() -> None:
    """Only part of a large object moved enough to be found, and the object runs on past even
    the largest window: the extent cannot be measured."""
    image = _sky(1).astype(np.uint8)
    image[40:200, 60:260] = 30
    det = _detection((144, 96, 16, 16))
    out = refine_extent(det, image, BLOCK, CFG)
    assert out.bbox_px == det.bbox_px
    assert out.size_px == pytest.approx(block_size_px(det))


def test_nothing_standing_out_keeps_the_blocks() -> None:
    """Plain sky inside the blocks (a detection from flow alone): nothing to measure."""
    image = _sky(2).astype(np.uint8)
    det = _detection((144, 96, 16, 16))
    out = refine_extent(det, image, BLOCK, CFG)
    assert out.center_px == det.center_px
    assert out.size_px == pytest.approx(16.0)


def test_an_object_at_the_frame_edge_keeps_the_blocks() -> None:
    """The window is clipped at the frame's edge; an object touching it may go on past it."""
    image = _sky(4).astype(np.uint8)
    image[0:6, 0:9] = 20
    det = _detection((0, 0, 16, 16))
    out = refine_extent(det, image, BLOCK, CFG)
    assert out.bbox_px == det.bbox_px
    assert out.size_px == pytest.approx(16.0)


@pytest.mark.parametrize("dark", [True, False])
def test_an_object_on_the_horizon_gets_its_own_size(dark: bool) -> None:
    """Bright sky above, darker textured ground below, the object sitting on the edge between
    them (at our own altitude, as one on a collision course is): the ring's median reads that as
    texture, the top-hat (what a closing or an opening leaves) still measures the object."""
    rng = np.random.default_rng(5)
    image = np.zeros((240, 320))
    image[:120] = 190.0 + rng.normal(0.0, 2.0, (120, 320))
    image[120:] = 110.0 + rng.normal(0.0, 6.0, (120, 320))
    w, h = 12, 4
    image[116:120, 150:162] = 40.0 if dark else 250.0  # on the horizon, above the edge
    det = _detection(_blocks_around(150, 116, 161, 119))
    out = refine_extent(det, image.astype(np.uint8), BLOCK, CFG)
    assert out.size_px == pytest.approx(math.sqrt(w * h), rel=0.25)
    assert out.center_px[0] == pytest.approx(155.5, abs=1.0)
    assert out.center_px[1] == pytest.approx(117.5, abs=1.0)


def _change(shape: tuple[int, int], moved: tuple[int, int, int, int] | None) -> Change:
    """A compensated difference per block: noise everywhere, and high over the blocks of the
    ``moved`` box (x, y, w, h in pixels)."""
    peak = np.full((shape[0] // BLOCK, shape[1] // BLOCK), 2.0, np.float32)
    if moved is not None:
        x, y, w, h = moved
        peak[y // BLOCK : -(-(y + h) // BLOCK), x // BLOCK : -(-(x + w) // BLOCK)] = 30.0
    return Change(mean=peak / 2, peak=peak)


@pytest.mark.parametrize("with_change", [True, False])
def test_a_large_object_found_by_one_block_gets_its_whole_extent(with_change: bool) -> None:
    """A helicopter close by: only one block of it (its tail, at a corner) moved enough to be
    found. Its pixels run past that block's window, which grows until the whole object fits;
    the object moved (its blocks changed), so its extent is what the tracker gets."""
    image = _sky(6)
    image[90:150, 100:170] -= 100.0  # 70 x 60, dark
    det = _detection((96, 80, 16, 16))  # the block over its top left corner
    change = _change(image.shape, (100, 90, 70, 60)) if with_change else None
    out = refine_extent(det, image.astype(np.uint8), BLOCK, CFG, change)
    assert out.center_px[0] == pytest.approx(134.5, abs=0.5)
    assert out.center_px[1] == pytest.approx(119.5, abs=0.5)
    assert out.size_px == pytest.approx(math.sqrt(70 * 60), rel=0.1)
    assert out.bbox_px == (100, 90, 70, 60)


def test_a_still_cloud_beside_a_block_keeps_the_blocks() -> None:
    """What the grown window takes in did not move (a cloud the detection's block overlaps):
    the motion-compensated difference over it is the frame's noise, and the blocks' measure
    stands."""
    image = _sky(7)
    image[90:150, 100:170] += 40.0  # a bright cloud, still against the background
    det = _detection((96, 80, 16, 16))
    out = refine_extent(det, image.astype(np.uint8), BLOCK, CFG, _change(image.shape, None))
    assert out.bbox_px == det.bbox_px
    assert out.size_px == pytest.approx(block_size_px(det))


def test_a_line_past_the_window_keeps_the_blocks() -> None:
    """A dark band (a roof's edge, a wire) that the grown window follows to its ends: a line,
    not an object, even where it changed."""
    image = _sky(8)
    image[110:116, 110:210] -= 100.0  # 100 x 6
    det = _detection((144, 112, 16, 16))
    change = _change(image.shape, (110, 110, 100, 6))
    out = refine_extent(det, image.astype(np.uint8), BLOCK, CFG, change)
    assert out.bbox_px == det.bbox_px
    assert out.size_px == pytest.approx(block_size_px(det))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    block=st.tuples(st.integers(0, 19), st.integers(0, 14), st.integers(1, 4), st.integers(1, 4)),
    blob=st.tuples(
        st.integers(-40, 340), st.integers(-40, 260), st.integers(1, 200), st.integers(1, 160)
    ),
    moved=st.booleans(),
)
def test_any_detection_gets_a_box_inside_the_frame(
    seed: int,
    block: tuple[int, int, int, int],
    blob: tuple[int, int, int, int],
    moved: bool,
) -> None:
    """Whatever the image (a blob of any size anywhere, the frame's edges included) and
    wherever the detection's blocks are, the extent (grown or not) is a box inside the frame
    with a positive size and its centre inside that box."""
    image = _sky(seed)
    x, y, w, h = blob
    image[max(y, 0) : max(y + h, 0), max(x, 0) : max(x + w, 0)] -= 100.0
    c, r, nc, nr = block
    det = _detection((c * BLOCK, r * BLOCK, min(nc, 20 - c) * BLOCK, min(nr, 15 - r) * BLOCK))
    change = _change(image.shape, (max(x, 0), max(y, 0), w, h) if moved else None)
    out = refine_extent(det, np.clip(image, 0, 255).astype(np.uint8), BLOCK, CFG, change)
    bx, by, bw, bh = out.bbox_px
    assert bx >= 0
    assert by >= 0
    assert bw >= 1
    assert bh >= 1
    assert bx + bw <= 320
    assert by + bh <= 240
    assert bx - 0.5 <= out.center_px[0] <= bx + bw - 0.5 + 1e-6
    assert by - 0.5 <= out.center_px[1] <= by + bh - 0.5 + 1e-6
    assert out.size_px > 0


def test_a_core_past_the_window_is_taken_as_numpy_slices_it() -> None:
    """The compiled extent reads its core unchecked: a core that runs past the window (or is
    given from its end) measures what the same core, sliced as numpy slices it, measures."""
    diff = np.zeros((40, 40), np.float32)
    diff[18:23, 17:24] = 30.0  # an object in the middle
    ring = np.zeros((40, 40), bool)
    ring[:2, :] = ring[-2:, :] = ring[:, :2] = ring[:, -2:] = True
    sides = (True, True, True, True)
    inside = extent._Window(0, 0, diff, ring, (slice(12, 28), slice(12, 28)), sides)
    past = extent._Window(0, 0, diff, ring, (slice(12, 90), slice(-28, 28)), sides)
    clipped = extent._Window(0, 0, diff, ring, (slice(12, 40), slice(12, 28)), sides)
    cfg = DetectConfig()
    measured = extent._extent(diff, inside, 1.0, cfg)
    assert isinstance(measured, tuple)
    assert extent._extent(diff, past, 1.0, cfg) == extent._extent(diff, clipped, 1.0, cfg)
