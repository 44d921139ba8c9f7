"""Block-matching flow: seeded synthetic shifts with a tolerance, identity, weights, bad input."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from service.config import FlowConfig
from service.vision.blockflow import (
    BlockFlow,
    block_centers,
    block_flow,
    edge_normals,
    grid_shape,
    rescan,
)

F32 = NDArray[np.float32]
CFG = FlowConfig()
PAD = 40  # texture margin around the frames, larger than any shift used here


def _texture(height: int, width: int, seed: int, blur: float = 1.5) -> F32:
    """Smoothed random texture, about 30 grey levels of contrast around 128."""
    rng = np.random.default_rng(seed)
    raw = rng.random((height + 2 * PAD, width + 2 * PAD)).astype(np.float32)
    tex = cv2.GaussianBlur(raw, (0, 0), blur)
    return np.asarray((tex - tex.mean()) / tex.std() * 30.0 + 128.0, np.float32)


def _pair(scene: F32, dx: float, dy: float, height: int, width: int) -> tuple[F32, F32]:
    """(prev, cur) crops of ``scene`` where cur(x) = prev(x - (dx, dy)): flow (dx, dy)."""
    shift = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], np.float32)
    moved = cv2.warpAffine(scene, shift, scene.shape[::-1], flags=cv2.INTER_CUBIC)
    window = np.s_[PAD : PAD + height, PAD : PAD + width]
    return scene[window].copy(), np.asarray(moved[window], np.float32).copy()


def _inner(field: F32) -> F32:
    """Blocks away from the frame border (no new content, no padding)."""
    return field[1:-1, 1:-1]


def _errors(bf: BlockFlow, dx: float, dy: float) -> F32:
    return np.asarray(np.hypot(bf.u - dx, bf.v - dy), np.float32)


def test_integer_shift_recovered() -> None:
    """A textured frame shifted by whole pixels gives that vector in every inner block."""
    prev, cur = _pair(_texture(96, 128, seed=1), 3.0, -2.0, 96, 128)
    bf = block_flow(prev, cur, CFG)
    assert float(_inner(_errors(bf, 3.0, -2.0)).max()) < 0.1


def test_subpixel_shift_recovered() -> None:
    """A sub-pixel shift is recovered to a tenth of a pixel in the inner blocks."""
    prev, cur = _pair(_texture(96, 128, seed=2), 1.3, -0.6, 96, 128)
    bf = block_flow(prev, cur, CFG)
    err = _inner(_errors(bf, 1.3, -0.6))
    assert float(np.median(err)) < 0.1
    assert float(err.max()) < 0.2


def test_identity_gives_zero_flow() -> None:
    """A frame against itself gives zero flow everywhere, with full trust in texture."""
    frame = _texture(96, 128, seed=3)[PAD : PAD + 96, PAD : PAD + 128].copy()
    bf = block_flow(frame, frame, CFG)
    assert float(np.abs(bf.u).max()) < 1e-3
    assert float(np.abs(bf.v).max()) < 1e-3
    assert float(np.median(bf.weight)) > 0.8


def test_textured_distinct_block_weighs_near_one() -> None:
    """Inner blocks of a well-textured, well-matched pair weigh near 1."""
    prev, cur = _pair(_texture(96, 128, seed=4), 2.0, 1.0, 96, 128)
    bf = block_flow(prev, cur, CFG)
    assert float(np.median(_inner(bf.weight))) > 0.85


def test_textureless_frame_weighs_little() -> None:
    """A flat frame with sensor noise gives low weights everywhere."""
    rng = np.random.default_rng(5)
    prev = (128.0 + rng.normal(0.0, 0.5, (96, 128))).astype(np.float32)
    cur = (128.0 + rng.normal(0.0, 0.5, (96, 128))).astype(np.float32)
    assert float(block_flow(prev, cur, CFG).weight.max()) < 0.2


def test_edge_only_image_weighs_little() -> None:
    """Vertical stripes fix only the horizontal motion (aperture): every block weighs little."""
    xs = np.arange(128 + 2 * PAD, dtype=np.float32)
    stripes = np.tile(128.0 + 40.0 * np.sin(xs / 3.0), (96 + 2 * PAD, 1)).astype(np.float32)
    prev, cur = _pair(stripes, 1.0, 2.0, 96, 128)
    assert float(block_flow(prev, cur, CFG).weight.max()) < 0.1


def test_stripes_give_their_flow_across_themselves_as_edges() -> None:
    """The stripes' blocks weigh too little to trust, yet they are edges with a normal along x
    and their own flow across it, the 1.0 px of the 1.0, 2.0 px motion, to 0.1 px."""
    xs = np.arange(128 + 2 * PAD, dtype=np.float32)
    stripes = np.tile(128.0 + 40.0 * np.sin(xs / 3.0), (96 + 2 * PAD, 1)).astype(np.float32)
    prev, cur = _pair(stripes, 1.0, 2.0, 96, 128)
    bf = block_flow(prev, cur, CFG)
    edges = edge_normals(bf, CFG, below=0.1)
    rows, cols = bf.u.shape
    r, c = np.divmod(edges.flat, cols)
    inner = (r > 0) & (r < rows - 1) & (c > 0) & (c < cols - 1)
    assert inner.sum() == (rows - 2) * (cols - 2)  # every inner block is an edge
    np.testing.assert_allclose(np.abs(edges.ex[inner]), 1.0, atol=1e-3)
    np.testing.assert_allclose(edges.normal[inner] * edges.ex[inner], 1.0, atol=0.1)
    assert (edges.weight >= 0.5).all()
    # A textured block is no edge, and one trusted is none either.
    scene = _texture(96, 128, seed=5)
    prev, cur = _pair(scene, 1.0, 2.0, 96, 128)
    textured = block_flow(prev, cur, CFG)
    assert edge_normals(textured, CFG, below=0.1).flat.size == 0
    assert edge_normals(bf, CFG, below=0.0).flat.size == 0


def _edge_normals_reference(bf: BlockFlow, below: float) -> tuple[NDArray[np.generic], ...]:
    """``edge_normals`` as numpy's elementwise expressions over the whole grid."""
    assert bf.tensor is not None
    t = bf.tensor.astype(np.float32)
    sxx, sxy, syy = t[..., 0], t[..., 1], t[..., 2]
    half_tr = np.float32(0.5) * (sxx + syy)
    d = sxx - syy
    disc = np.sqrt(np.maximum(np.float32(0.25) * (d * d) + sxy * sxy, np.float32(0.0)))
    lam_max, lam_min = half_tr + disc, np.maximum(half_tr - disc, np.float32(0.0))
    ex, ey = sxy, lam_max - sxx
    norm = np.hypot(ex, ey)
    flat_axis = norm < np.float32(1e-9)
    safe = np.where(flat_axis, np.float32(1.0), norm)
    ex = np.where(flat_axis, np.float32(1.0), ex / safe)
    ey = np.where(flat_axis, np.float32(0.0), ey / safe)
    vec = bf.raw if bf.raw is not None else bf.vectors
    u, v = vec[..., 0], vec[..., 1]
    n, (h, w) = bf.block_px, bf.shape
    rows, cols = u.shape
    x0 = (np.arange(cols, dtype=np.float32) * n)[None, :]
    y0 = (np.arange(rows, dtype=np.float32) * n)[:, None]
    x1, y1 = np.minimum(x0 + n, np.float32(w)), np.minimum(y0 + n, np.float32(h))
    frac = ((y1 - y0) * (x1 - x0) / float(n * n)).astype(np.float32)
    wide = np.minimum(x1 - u, np.float32(w)) - np.maximum(x0 - u, np.float32(0.0))
    tall = np.minimum(y1 - v, np.float32(h)) - np.maximum(y0 - v, np.float32(0.0))
    f = np.maximum(wide, 0) * np.maximum(tall, 0) / ((x1 - x0) * (y1 - y0))
    inside = np.clip(2 * f - 1, 0, 1).astype(np.float32)
    weight = (lam_max / (lam_max + CFG.texture_floor**2)) * frac * inside
    edge = (
        (bf.weight < below)
        & (lam_min < 0.25 * lam_max)
        & (weight >= 0.5)
        & np.isfinite(u)
        & np.isfinite(v)
    )
    edge[0, :] = edge[-1, :] = False
    edge[:, 0] = edge[:, -1] = False
    e = edge.ravel()
    normal = (ex * u + ey * v).ravel()[e]
    return np.flatnonzero(edge), ex.ravel()[e], ey.ravel()[e], normal, weight.ravel()[e]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_edge_normals_are_numpys_expressions_per_block(seed: int) -> None:
    """The compiled selection of the edge blocks gives what numpy's elementwise expressions
    give, to the bit: stripes at an angle with a textured patch, an odd size (partial blocks),
    a vector field with a NaN, with and without the raw field."""
    rng = np.random.default_rng(seed)
    h, w = 93, 125
    yy, xx = np.mgrid[: h + 2 * PAD, : w + 2 * PAD].astype(np.float32)
    angle = rng.uniform(0.0, np.pi)
    scene = 128.0 + 40.0 * np.sin((np.cos(angle) * xx + np.sin(angle) * yy) / 3.0)
    scene[PAD : PAD + 40, PAD : PAD + 40] = _texture(40, 40, seed)[PAD : PAD + 40, PAD : PAD + 40]
    prev, cur = _pair(scene.astype(np.float32), 1.2, -0.7, h, w)
    bf = block_flow(prev, cur, CFG)
    assert bf.raw is not None
    raw = bf.raw.copy()
    raw[3, 4, 0] = np.nan
    for flow in (bf, replace(bf, raw=raw), replace(bf, raw=None)):
        for below in (0.1, 0.5):
            got = edge_normals(flow, CFG, below=below)
            ref = _edge_normals_reference(flow, below)
            assert got.flat.size > 0
            for a, b in zip((got.flat, got.ex, got.ey, got.normal, got.weight), ref, strict=True):
                assert a.dtype == b.dtype
                assert np.array_equal(a, b)


def test_an_edge_keeps_its_own_flow_beside_trusted_texture() -> None:
    """Stripes moving 1 px across themselves beside a texture moving 3 px: the fill gives the
    weak stripe blocks next to the texture its vector, but as an edge each keeps its own flow
    across the stripes."""
    height, width = 96, 128
    xs = np.arange(width + 2 * PAD, dtype=np.float32)
    stripes = np.tile(128.0 + 40.0 * np.sin(xs / 3.0), (height + 2 * PAD, 1)).astype(np.float32)
    tex_prev, tex_cur = _pair(_texture(height, width, seed=6), 3.0, 0.0, height, width)
    str_prev, str_cur = _pair(stripes, 1.0, 0.0, height, width)
    half = width // 2
    prev = np.concatenate([tex_prev[:, :half], str_prev[:, half:]], axis=1)
    cur = np.concatenate([tex_cur[:, :half], str_cur[:, half:]], axis=1)
    bf = block_flow(prev, cur, CFG)
    rows, cols = bf.u.shape
    first = half // CFG.block_px + 1  # the first column of stripe blocks clear of the seam
    assert np.abs(bf.u[1:-1, first] - 1.0).max() > 0.5  # filled from the texture
    edges = edge_normals(bf, CFG, below=0.1)
    r, c = np.divmod(edges.flat, cols)
    column = (c == first) & (r > 0) & (r < rows - 1)
    assert column.sum() >= rows - 4  # nearly all of them are edges
    np.testing.assert_allclose(edges.normal[column] * edges.ex[column], 1.0, atol=0.1)


def test_entered_content_weighs_nothing() -> None:
    """Blocks whose content came into view (more than half the block) weigh about 0."""
    prev, cur = _pair(_texture(96, 128, seed=6), 6.0, 0.0, 96, 128)
    bf = block_flow(prev, cur, CFG)
    assert float(bf.weight[:, 0].max()) < 0.05
    assert float(np.median(bf.weight[:, 1:])) > 0.8


def test_border_blocks_when_size_is_not_a_multiple_of_the_block() -> None:
    """Partial blocks on the right and bottom get the grid shape and the right vectors."""
    height, width = 100, 130  # 8-px blocks: 13 x 17, the last row and column partial
    prev, cur = _pair(_texture(height, width, seed=7), -2.0, -1.5, height, width)
    bf = block_flow(prev, cur, CFG)
    assert bf.u.shape == grid_shape(height, width, CFG.block_px) == (13, 17)
    assert float(_errors(bf, -2.0, -1.5)[-1, :-1].max()) < 0.3  # bottom row
    assert float(_errors(bf, -2.0, -1.5)[:-1, -1].max()) < 0.3  # right column
    xs, ys = block_centers(height, width, CFG.block_px)
    assert xs[-1] == pytest.approx((16 * 8 + 130) / 2.0 - 0.5)
    assert ys[-1] == pytest.approx((12 * 8 + 100) / 2.0 - 0.5)


def test_prior_follows_motion_beyond_search_range() -> None:
    """A motion beyond the hierarchical search's reach is found from last frame's vectors."""
    height, width, dx = 96, 128, 22.0
    prev, cur = _pair(_texture(height, width, seed=8), dx, 0.0, height, width)
    rows, cols = grid_shape(height, width, CFG.block_px)
    prior = np.broadcast_to(np.array([dx - 0.4, 0.3], np.float32), (rows, cols, 2)).copy()
    lost = block_flow(prev, cur, CFG)
    found = block_flow(prev, cur, CFG, prior=prior)
    # Blocks 3+ columns in see content that was in the previous frame.
    assert float(np.median(_errors(lost, dx, 0.0)[1:-1, 3:])) > 3.0
    assert float(np.median(_errors(found, dx, 0.0)[1:-1, 3:])) < 0.1


def test_predicted_follows_motion_beyond_search_range() -> None:
    """The global-motion prediction alone, too, lets the search follow a large motion."""
    height, width, dy = 96, 128, -18.0
    prev, cur = _pair(_texture(height, width, seed=9), 0.0, dy, height, width)
    rows, cols = grid_shape(height, width, CFG.block_px)
    predicted = np.broadcast_to(np.array([0.5, dy + 0.5], np.float32), (rows, cols, 2)).copy()
    found = block_flow(prev, cur, CFG, predicted=predicted)
    assert float(np.median(_errors(found, 0.0, dy)[1:-4, 1:-1])) < 0.1


def test_the_previous_pyramid_is_taken_as_it_is_when_it_is_the_previous_images() -> None:
    """Each flow carries its image's pyramid; handed to the next pair it is used as it is (the
    same flow to the bit as reducing the image again), and one that is not the previous
    image's (another array first, or too few levels) is reduced again, not trusted."""
    scene = _texture(96, 128, seed=5)
    first, second = _pair(scene, 1.5, -0.5, 96, 128)
    _, third = _pair(scene, 3.0, -1.0, 96, 128)
    a = block_flow(first, second, CFG)
    assert a.pyramid is not None
    assert a.pyramid[0] is second
    assert [p.shape for p in a.pyramid] == [(96, 128), (48, 64), (24, 32)]
    fresh = block_flow(second, third, CFG)
    reused = block_flow(second, third, CFG, prev_pyramid=a.pyramid)
    wrong_first = (second.copy() + 50.0, *a.pyramid[1:])
    wrong_levels = (a.pyramid[0], np.zeros((48, 64), np.float32) + 50.0)
    bogus = (
        block_flow(second, third, CFG, prev_pyramid=wrong_first),
        block_flow(second, third, CFG, prev_pyramid=wrong_levels),
    )
    for other in (reused, *bogus):
        for name in ("u", "v", "weight", "sad"):
            assert np.array_equal(getattr(fresh, name), getattr(other, name)), name
    # A pyramid that is taken matters: the coarse levels' content decides the coarse search.
    taken = (a.pyramid[0], *(np.zeros_like(p) for p in a.pyramid[1:]))
    misled = block_flow(second, third, CFG, prev_pyramid=taken)
    assert not np.array_equal(fresh.u, misled.u)


@pytest.mark.parametrize("method", ["parabola", "equiangular", "none"])
def test_sad_fit_methods_recover_a_shift(method: str) -> None:
    """The SAD-minimum fits (and no sub-pixel step) find an integer shift too."""
    prev, cur = _pair(_texture(96, 128, seed=10), -3.0, 2.0, 96, 128)
    bf = block_flow(prev, cur, FlowConfig(subpixel=method))
    assert float(np.median(_inner(_errors(bf, -3.0, 2.0)))) < 0.15


def test_output_is_float32_per_block() -> None:
    """Every per-block output is a float32 (rows, cols) array; weights in [0, 1]."""
    prev, cur = _pair(_texture(64, 80, seed=11), 1.0, 1.0, 64, 80)
    bf = block_flow(prev, cur, CFG)
    for field in (bf.u, bf.v, bf.weight, bf.sad):
        assert field.dtype == np.float32
        assert field.shape == (8, 10)
    assert bf.vectors.shape == (8, 10, 2)
    assert float(bf.weight.min()) >= 0.0
    assert float(bf.weight.max()) <= 1.0


@pytest.mark.parametrize(
    ("prev", "cur", "message"),
    [
        (np.zeros((64, 64), np.uint8), np.zeros((64, 64), np.float32), "prev must be float32"),
        (np.zeros((64, 64), np.float32), np.zeros((64, 64), np.float64), "cur must be float32"),
        (np.zeros((64, 64, 3), np.float32), np.zeros((64, 64, 3), np.float32), "prev must be"),
        (np.zeros((64, 64), np.float32), np.zeros((64, 72), np.float32), "differ"),
        (np.zeros((4, 64), np.float32), np.zeros((4, 64), np.float32), "smaller than one"),
        ([[0.0]], np.zeros((64, 64), np.float32), "prev must be a numpy array"),
    ],
)
def test_bad_images_raise_value_error_naming_the_input(
    prev: object, cur: object, message: str
) -> None:
    """Wrong types, dtypes and shapes raise ValueError saying which input is wrong."""
    with pytest.raises(ValueError, match=message):
        block_flow(prev, cur, CFG)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["prior", "predicted"])
def test_bad_candidate_field_raises_value_error_naming_it(name: str) -> None:
    """A prior or prediction of the wrong grid shape raises ValueError naming it."""
    frame = np.zeros((64, 64), np.float32)
    with pytest.raises(ValueError, match=name):
        block_flow(frame, frame, CFG, **{name: np.zeros((3, 3, 2), np.float32)})


@settings(max_examples=20, deadline=None)
@given(
    dx=st.floats(-7.0, 7.0),
    dy=st.floats(-7.0, 7.0),
    seed=st.integers(0, 2**16),
)
# Shifts that once sent a corner of the coarse level astray (without the median candidate).
@example(dx=6.0, dy=6.0, seed=143)
@example(dx=6.0, dy=6.0, seed=2)
@example(dx=-5.9375, dy=-6.0, seed=21914)
def test_random_shift_of_texture_is_recovered(dx: float, dy: float, seed: int) -> None:
    """Property: any shift within the search range of a textured pair is recovered."""
    prev, cur = _pair(_texture(64, 96, seed=seed), dx, dy, 64, 96)
    err = _inner(_errors(block_flow(prev, cur, CFG), dx, dy))
    assert float(np.median(err)) < 0.1
    assert float(np.quantile(err, 0.9)) < 0.3


@pytest.mark.parametrize("subpixel", ["gradient", "parabola"])
def test_the_structure_tensor_comes_with_the_flow(subpixel: str) -> None:
    """Each block's mean gx*gx, gx*gy, gy*gy of the current image (Sobel, grey levels per
    pixel): the directions its texture fixes the flow in, computed once for weights and
    detection alike."""
    h, w = 64, 96
    prev, cur = _pair(_texture(h, w, seed=5), 1.0, 0.0, h, w)
    bf = block_flow(prev, cur, CFG.model_copy(update={"subpixel": subpixel}))
    assert bf.tensor is not None
    assert bf.tensor.shape == (*bf.u.shape, 3)
    gx = cv2.Sobel(cur, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(cur, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    n = CFG.block_px
    rows, cols = bf.u.shape
    for k, prod in enumerate((gx * gx, gx * gy, gy * gy)):
        expected = prod.reshape(rows, n, cols, n).mean(axis=(1, 3))
        # the outermost blocks see the replicated border
        np.testing.assert_allclose(bf.tensor[1:-1, 1:-1, k], expected[1:-1, 1:-1], rtol=1e-4)


def test_an_edge_has_its_structure_tensor_across_itself() -> None:
    """A vertical step edge fixes only the horizontal motion: gx*gx, no gy*gy."""
    prev = np.full((64, 96), 100.0, np.float32)
    prev[:, 43:] = 160.0
    cur = np.roll(prev, 1, axis=1)
    bf = block_flow(prev, cur, CFG)
    assert bf.tensor is not None
    edge = bf.tensor[1:-1, 44 // CFG.block_px]
    assert (edge[:, 0] > 100.0).all()
    assert np.abs(edge[:, 1:]).max() < 1e-3


def _fast_object(speed: int) -> tuple[F32, F32, tuple[int, int]]:
    """A static textured background and a bright textured 8x8 patch that jumps ``speed`` px
    to the right between the frames, filling block (4, 6) of the current frame."""
    h, w = 80, 112
    background = _texture(h, w, seed=11)[PAD : PAD + h, PAD : PAD + w].copy()
    patch = _texture(8, 8, seed=12)[PAD : PAD + 8, PAD : PAD + 8] + 80.0
    prev, cur = background.copy(), background.copy()
    row, col = 4, 6
    y, x = row * 8, col * 8
    prev[y : y + 8, x - speed : x - speed + 8] = patch
    cur[y : y + 8, x : x + 8] = patch
    return prev, cur, (row, col)


def test_rescan_finds_an_object_faster_than_the_candidates() -> None:
    """A block whose content jumped further than the coarse-to-fine search and the candidate
    vectors reach keeps the background's vector; searched again around the ego-motion's
    (here: none), it gets the object's."""
    prev, cur, (row, col) = _fast_object(speed=9)
    cfg = CFG.model_copy(update={"levels": 1, "coarse_radius_px": 2})
    bf = block_flow(prev, cur, cfg)
    assert abs(bf.u[row, col] - 9.0) > 2.0  # the search missed it
    zero = np.zeros((*bf.u.shape, 2), np.float32)
    cell = np.array([row * bf.u.shape[1] + col], np.intp)
    out = rescan(prev, cur, bf, zero, cell, radius=12, cfg=cfg)
    assert out.u[row, col] == pytest.approx(9.0, abs=0.3)
    assert out.v[row, col] == pytest.approx(0.0, abs=0.3)
    assert out.weight[row, col] > 0.5
    others = np.ones(bf.u.shape, bool)
    others[row, col] = False
    np.testing.assert_array_equal(out.u[others], bf.u[others])


def test_rescan_leaves_an_edge_alone() -> None:
    """A block on a straight edge matches all along it: no distinct minimum, no new vector,
    however wrong the ego-motion's vector (here 3 px off across the edge)."""
    prev = np.full((64, 96), 90.0, np.float32)
    prev[36:, :] = 170.0  # a horizon through block row 4
    cur = prev.copy()
    bf = block_flow(prev, cur, CFG)
    cells = np.arange(bf.u.size, dtype=np.intp)
    off = np.zeros((*bf.u.shape, 2), np.float32)
    off[..., 1] = 3.0
    out = rescan(prev, cur, bf, off, cells, radius=8, cfg=CFG)
    np.testing.assert_array_equal(out.u, bf.u)
    np.testing.assert_array_equal(out.v, bf.v)
    # The same off prediction on a textured frame: every inner block is found again.
    tex = _texture(64, 96, seed=4)[PAD : PAD + 64, PAD : PAD + 96].copy()
    out = rescan(tex, tex, block_flow(tex, tex, CFG), off, cells, radius=8, cfg=CFG)
    assert np.abs(out.v[2:-2, 2:-2]).max() < 0.3


def test_rescan_keeps_a_match_near_the_ego_motion() -> None:
    """Within a pixel of the ego-motion's vector the refinement has looked: no change, even
    where the rounded prediction matches worse than its neighbour."""
    prev, cur = _pair(_texture(64, 96, seed=3), 0.6, 0.0, 64, 96)
    bf = block_flow(prev, cur, CFG)
    cells = np.arange(bf.u.size, dtype=np.intp)
    out = rescan(prev, cur, bf, np.zeros((*bf.u.shape, 2), np.float32), cells, radius=8, cfg=CFG)
    np.testing.assert_array_equal(out.u, bf.u)


def test_rescan_radius_zero_is_off() -> None:
    prev, cur, (row, col) = _fast_object(speed=9)
    bf = block_flow(prev, cur, CFG)
    cell = np.array([row * bf.u.shape[1] + col], np.intp)
    out = rescan(prev, cur, bf, np.zeros((*bf.u.shape, 2), np.float32), cell, radius=0, cfg=CFG)
    assert out is bf
