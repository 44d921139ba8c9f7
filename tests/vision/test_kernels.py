"""The block flow's compiled kernels against plain per-block references on seeded images."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.config import (
    AppearanceConfig,
    DetectConfig,
    EgoMotionConfig,
    FlowConfig,
    VisionConfig,
)
from service.messages import Detection
from service.vision import kernels
from service.vision.appearance import WatchState, _cell_maps, find_candidates, watch
from service.vision.blockflow import block_flow
from service.vision.detect import Change, change_ratio
from service.vision.egomotion import fit_egomotion, predict
from service.vision.extent import refine_extent
from service.vision.pipeline import FlowEstimator, Perceiver

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]


def _image(height: int, width: int, seed: int, blur: float = 1.2) -> F32:
    rng = np.random.default_rng(seed)
    raw = rng.random((height, width)).astype(np.float32)
    tex = cv2.GaussianBlur(raw, (0, 0), blur)
    return np.asarray((tex - tex.mean()) / tex.std() * 30.0 + 128.0, np.float32)


def _padded(image: F32, n: int) -> F32:
    h, w = image.shape
    hp, wp = -(-h // n) * n, -(-w // n) * n
    return np.asarray(
        cv2.copyMakeBorder(image, 0, hp - h, 0, wp - w, cv2.BORDER_REPLICATE), np.float32
    )


def _sad(cur: F32, prev: F32, block: tuple[int, int, int], u: int, v: int) -> float:
    """Reference: mean |cur - prev at x - (u, v)| over the pixels of the block (row, column,
    side) inside prev."""
    r, c, n = block
    h, w = prev.shape
    ys = np.arange(r * n, min(r * n + n, h))
    xs = np.arange(c * n, min(c * n + n, w))
    py = np.clip(ys - v, 0, h - 1)
    px = np.clip(xs - u, 0, w - 1)
    diff = cur[np.ix_(ys, xs)].astype(np.float64) - prev[np.ix_(py, px)]
    return float(np.abs(diff).mean())


def _random_field(rng: np.random.Generator, rows: int, cols: int, reach: int) -> I32:
    return rng.integers(-reach, reach + 1, (rows, cols, 2)).astype(np.int32)


def test_search_finds_a_whole_frame_shift() -> None:
    """Every block away from the border finds the shift by (2, -1) px, at a SAD of zero."""
    scene = _image(80, 104, seed=1)
    prev = np.ascontiguousarray(scene[8:72, 8:96])
    cur = np.ascontiguousarray(scene[9:73, 6:94])  # cur(x) = prev(x - (2, -1))
    none = np.zeros((0, 8, 11, 2), np.int32)
    vec, sad, sub = kernels.search_blocks(cur, prev, 8, 3, none)
    inner = np.s_[1:-1, 1:-1]
    assert np.all(vec[inner] == (2, -1))
    assert float(sad[inner].max()) < 1e-3
    assert np.allclose(sub[inner], (2.0, -1.0), atol=0.1)  # a V-shaped minimum, fitted


def test_search_matches_the_reference_on_partial_blocks() -> None:
    """On a size that is no multiple of the block, the window's minimum and its SAD are the
    reference's (SADs over the real pixels only), and a better candidate wins."""
    n, radius = 8, 2
    prev = _image(45, 61, seed=2)
    cur = _image(45, 61, seed=3)
    rows, cols = 6, 8
    rng = np.random.default_rng(4)
    cand = _random_field(rng, rows, cols, 6)[None]
    vec, sad, _ = kernels.search_blocks(_padded(cur, n), prev, n, radius, cand)
    for r in range(rows):
        for c in range(cols):
            window = {
                (u, v): _sad(cur, prev, (r, c, n), u, v)
                for v in range(-radius, radius + 1)
                for u in range(-radius, radius + 1)
            }
            best = min(window, key=lambda k: window[k])
            alt = (int(cand[0, r, c, 0]), int(cand[0, r, c, 1]))
            alt_sad = _sad(cur, prev, (r, c, n), *alt)
            expect, expect_sad = (alt, alt_sad) if alt_sad < window[best] else (best, window[best])
            assert tuple(vec[r, c]) == expect
            assert sad[r, c] == pytest.approx(expect_sad, rel=1e-4)


def test_diamond_walks_downhill_to_a_minimum() -> None:
    """Each move lowers the SAD; a block left in place is no higher than its four
    neighbours, whose SADs it reports (the reference's, over real pixels)."""
    n = 8
    scene = _image(90, 110, seed=5, blur=3.0)  # smooth: the SAD falls towards the truth
    prev = np.ascontiguousarray(scene[10:70, 10:90])
    cur = np.ascontiguousarray(scene[13:73, 8:88])  # true flow (2, -3)
    start = np.zeros((8, 10, 2), np.int32)
    start[...] = (2, -2)  # a move from the truth (a 4-neighbour walk stops at diagonal minima)
    none = np.zeros((0, 8, 10, 2), np.int32)
    vec, sad, side, settled = kernels.diamond_blocks(cur, prev, start, none, n, 8, 10)
    for r in range(8):
        for c in range(10):
            u, v = int(vec[r, c, 0]), int(vec[r, c, 1])
            assert sad[r, c] == pytest.approx(_sad(cur, prev, (r, c, n), u, v), rel=1e-4)
            around = [(u + 1, v), (u - 1, v), (u, v + 1), (u, v - 1)]
            for k, (au, av) in enumerate(around):
                assert side[k, r, c] == pytest.approx(_sad(cur, prev, (r, c, n), au, av), rel=1e-4)
            if settled[r, c]:
                assert sad[r, c] <= side[:, r, c].min() + 1e-4
            assert sad[r, c] <= _sad(cur, prev, (r, c, n), 2, -2) + 1e-4
    assert np.all(vec[1:-1, 1:-1] == (2, -3))


def test_diamond_lets_a_winning_candidate_skip_the_first_move() -> None:
    """A block whose candidate beats its own vector takes the candidate, unmoved and not
    settled, when only one move is allowed."""
    n = 8
    scene = _image(64, 64, seed=6)
    prev = np.ascontiguousarray(scene[8:56, 8:56])
    cur = np.ascontiguousarray(scene[8:56, 3:51])  # true flow (5, 0)
    start = np.zeros((6, 6, 2), np.int32)
    cand = np.zeros((1, 6, 6, 2), np.int32)
    cand[0, ..., 0] = 4  # a pixel short of the truth
    vec, _, _, settled = kernels.diamond_blocks(cur, prev, start, cand, n, 1, 10)
    assert np.all(vec[1:-1, 1:-1] == (4, 0))
    assert not settled[1:-1, 1:-1].any()


def test_fetch_is_bilinear_with_the_edge_replicated() -> None:
    """A sub-pixel fetch is the bilinear interpolation of the previous image, its edge
    replicated beyond its border (a plain reference, point by point): a whole block's tile
    (8 x 8: the code compiled with that size) and other sizes alike."""
    prev = _image(40, 50, seed=7).astype(np.float64)
    h, w = prev.shape

    def at(x: float, y: float) -> float:
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        ax, ay = x - x0, y - y0
        xs = [min(max(k, 0), w - 1) for k in (x0, x0 + 1)]
        ys = [min(max(k, 0), h - 1) for k in (y0, y0 + 1)]
        top = (1 - ax) * prev[ys[0], xs[0]] + ax * prev[ys[0], xs[1]]
        bottom = (1 - ax) * prev[ys[1], xs[0]] + ax * prev[ys[1], xs[1]]
        return float((1 - ay) * top + ay * bottom)

    for (th, tw), (x, y) in itertools.product(
        ((8, 8), (10, 10), (6, 9)), ((10.3, 7.6), (-3.25, 12.5), (44.9, 35.2))
    ):
        tile = np.full((10, 10), -1.0, np.float32)
        kernels._fetch(tile, prev.astype(np.float32), x, y, th, tw)
        ref = np.array([[at(x + j, y + i) for j in range(tw)] for i in range(th)])
        assert np.abs(tile[:th, :tw] - ref).max() < 1e-3
        assert np.all(tile[th:] == -1.0)  # only the first th x tw are written
        assert np.all(tile[:, tw:] == -1.0)


def test_refine_recovers_a_subpixel_shift_and_never_ends_above_the_winner() -> None:
    """Lucas-Kanade steps from the integer vector find a (0.3, -0.4) px shift, and no block
    ends at a SAD above the integer winner's."""
    n = 8
    scene = _image(80, 80, seed=8)
    shift = np.array([[1.0, 0.0, 0.3], [0.0, 1.0, -0.4]], np.float32)
    moved = cv2.warpAffine(scene, shift, (80, 80), flags=cv2.INTER_CUBIC)
    prev = np.ascontiguousarray(scene[8:72, 8:72])
    cur = np.ascontiguousarray(moved[8:72, 8:72])
    start = np.zeros((8, 8, 2), np.int32)
    none = np.zeros((0, 8, 8, 2), np.int32)
    sub, centre, _, means = kernels.refine_blocks(cur, prev, start, none, n, 2, 0.05, 1.5, 0.5)
    assert np.array_equal(means, kernels.block_tensor(cur, n, 64, 64))
    inner = np.s_[1:-1, 1:-1]
    err = np.hypot(sub[inner][..., 0] - 0.3, sub[inner][..., 1] + 0.4)
    assert float(np.median(err)) < 0.05
    assert float(err.max()) < 0.12
    for r in range(8):
        for c in range(8):
            assert centre[r, c] <= _sad(cur, prev, (r, c, n), 0, 0) + 1e-4


def test_refine_on_partial_blocks_matches_whole_ones() -> None:
    """On a size that is no multiple of the block, the partial blocks along the edges (the
    kernels' code with variable sizes) refine as the whole ones (constant sizes) do: the
    shift recovered, no SAD above the integer winner's."""
    n = 8
    scene = _image(80, 80, seed=8)
    shift = np.array([[1.0, 0.0, 0.3], [0.0, 1.0, -0.4]], np.float32)
    moved = cv2.warpAffine(scene, shift, (80, 80), flags=cv2.INTER_CUBIC)
    prev = np.ascontiguousarray(scene[8:70, 8:69])  # 62 x 61: the last row and column partial
    cur = _padded(np.ascontiguousarray(moved[8:70, 8:69]), n)
    start = np.zeros((8, 8, 2), np.int32)
    none = np.zeros((0, 8, 8, 2), np.int32)
    sub, centre, _, _ = kernels.refine_blocks(cur, prev, start, none, n, 2, 0.05, 1.5, 0.5)
    err = np.hypot(sub[..., 0] - 0.3, sub[..., 1] + 0.4)
    partial = np.concatenate([err[1:-1, -1], err[-1, 1:-1]])  # away from the image's corners
    assert float(np.median(err[1:-1, 1:-1])) < 0.05
    # Fewer pixels (5 and 6 wide), more border: a looser fit, but the same shift.
    assert float(np.median(partial)) < 0.15
    assert float(partial.max()) < 0.25
    for r in range(8):
        for c in range(8):
            assert centre[r, c] <= _sad(cur[:62, :61], prev, (r, c, n), 0, 0) + 1e-4


def test_block_tensor_is_the_block_mean_of_the_products() -> None:
    """The tensor's five means over each block's real pixels are those of cv2.Sobel's
    gradients (its edge reflected) and the image: the whole 8 x 8 blocks (compiled with
    constant sizes) and the partial ones along the edges (4 x 3 real pixels in the corner)."""
    n = 8
    image = _padded(_image(20, 27, seed=9), n)  # 24 x 32: the blocks read their real part
    gx = cv2.Sobel(image, cv2.CV_64F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(image, cv2.CV_64F, 0, 1, ksize=3, scale=0.125)
    means = kernels.block_tensor(image, n, 20, 27)
    assert means.shape == (5, 3, 4)
    expect = [gx * gx, gx * gy, gy * gy, gx * image, gy * image]
    for r in range(3):
        for c in range(4):
            ys, xs = np.s_[r * n : min(r * n + n, 20)], np.s_[c * n : min(c * n + n, 27)]
            for k, product in enumerate(expect):
                assert means[k, r, c] == pytest.approx(float(product[ys, xs].mean()), rel=1e-4)


def test_warm_up_compiles_what_the_pipeline_calls() -> None:
    """After warm_up, a frame pair through the block flow (both sub-pixel methods) and a frame
    with a spot through the appearance cue compile no new kernel specialisation: the first
    frame of a service pays nothing."""
    kernels.warm_up()
    names = (
        "block_tensor",
        "search_blocks",
        "diamond_blocks",
        "refine_blocks",
        "grow_spot",
        "grow_seeds",
        "upright_top_hat",
        "seed_points",
        "fit_model",
        "model_residuals",
        "model_flow",
        "model_flow_grid",
        "model_flow_field",
        "ring_ratio",
        "three_point_affines",
        "spread_score",
        "grid_vectors",
        "beyond",
        "odd_neighbour",
        "parabola_subpixel",
        "inside_weight",
        "principal_axes",
        "push_pull",
        "block_confidence",
        "fill_in",
        "local_change",
        "residual_field",
        "fit_blocks",
        "edge_rows",
        "narrow_spread",
        "rescan_blocks",
        "spot_seeds",
        "associate",
        "aperture_speed",
        "edge_blocks",
        "looming",
        "object_extent",
    )
    compiled = {name: len(getattr(kernels, name).signatures) for name in names}
    prev, cur = _image(60, 84, seed=12), _image(60, 84, seed=13)
    block_flow(prev, cur, FlowConfig())
    block_flow(prev, cur, FlowConfig(subpixel="parabola"))
    sky = np.full((120, 160), 180, np.uint8)
    sky[60:64, 80:84] = 90
    spots = find_candidates(sky, AppearanceConfig())
    assert spots  # the spot went through grow_spot
    state, _ = watch(WatchState(), spots, AppearanceConfig(), axis_px=(80.0, 60.0))
    state, _ = watch(state, spots, AppearanceConfig(), axis_px=(80.0, 60.0))  # seen again
    assert state.watches[0].frames == 1
    det = Detection((72, 56, 16, 16), (80.0, 60.0), (1.0, 0.0), 0.0, 1, 2.0)
    assert refine_extent(det, sky, 16, DetectConfig()).size_px < 8  # its own pixels
    xs, ys = np.arange(8, 320, 16, dtype=np.float32), np.arange(8, 240, 16, dtype=np.float32)
    u = np.full((len(ys), len(xs)), 1.5, np.float32)
    weight = np.ones_like(u)
    prior = np.eye(3)
    assert fit_egomotion(u, u, weight, xs, ys, EgoMotionConfig(), norm_px=200.0, prior=prior).valid
    grid = predict(prior, xs[None, :], ys[:, None])  # the grid, and points
    assert predict(prior, xs, xs)[0].shape == xs.shape
    peak = np.abs(grid[0] + 1.0).astype(np.float32)
    assert change_ratio(Change(peak, peak), above=0.5).shape == peak.shape
    ground = np.clip(_image(240, 320, seed=14, blur=2.0), 0, 255).astype(np.uint8)
    ground[100:104, 150:154] = 20  # and a dark spot
    for scene in (sky, ground):  # the whole frame path, without and with a valid ego-motion
        flow, perceiver = FlowEstimator(VisionConfig()), Perceiver(VisionConfig())
        for i in range(4):
            perceiver.step(flow.step(np.roll(scene, i, axis=1), i, i / 30.0))
    after = {name: len(getattr(kernels, name).signatures) for name in compiled}
    assert after == compiled


def _grow(response: NDArray[np.uint8], x: int, y: int) -> tuple[object, ...]:
    """grow_spot with the appearance cue's constants, a plain other top-hat and the same
    image standing in for the image whose bright top-hat by the vertical line is taken (a
    spot on black: its own response)."""
    other = np.zeros_like(response)
    return tuple(
        kernels.grow_spot(
            response, response, 1, 13, other, x, y, 6.0, 7, 3.0, 0.3, 6.0, 0.3, 3, 0.75, 2, 0.3
        )
    )


def test_grow_measures_a_plain_spot() -> None:
    """A 3 x 2 spot of response 40 on nothing: its box, centre, area, span and contrast."""
    response = np.zeros((40, 40), np.uint8)
    response[20:22, 10:13] = 40
    spot, bx, by, bw, bh, cx, cy, area, span, contrast = _grow(response, 11, 20)
    assert spot
    assert (bx, by, bw, bh) == (10, 20, 3, 2)
    assert (cx, cy) == pytest.approx((11.0, 20.5))
    assert area == pytest.approx(6.0)
    assert contrast == 40.0
    assert span == pytest.approx(np.sqrt(12.0 * 2.0 / 3.0) + 1.0)  # x variance of 3 columns


def test_grow_rejects_streaks_bands_and_texture() -> None:
    """A streak (aspect), a band reaching the window's edge and a spot in a textured ring are
    no spots; a seed below the floor grows nothing."""
    streak = np.zeros((40, 40), np.uint8)
    streak[20, 15:24] = 40
    band = np.zeros((40, 40), np.uint8)
    band[18:22, :] = 40
    textured = np.zeros((40, 40), np.uint8)
    textured[16:25:2, 16:25:2] = 30
    textured[20, 20] = 40
    assert not _grow(streak, 19, 20)[0]
    assert not _grow(band, 20, 19)[0]
    assert not _grow(textured, 20, 20)[0]
    assert not _grow(np.zeros((40, 40), np.uint8), 20, 20)[0]


# --- the ego-motion fit ----------------------------------------------------------------------


def _mapped(
    h: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den


_HOMOGRAPHY = np.array([[1.02, 0.03, 0.05], [-0.02, 0.99, -0.04], [0.04, -0.03, 1.0]])
_NO_EDGES = (np.zeros((0, 6), np.float64), np.zeros(0, np.bool_))


def _points(n: int, seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, n), rng.uniform(-0.75, 0.75, n)


def test_model_residuals_are_the_distances_each_model_leaves() -> None:
    """Per model and point, the distance between the mapped point and its partner, against the
    formula evaluated in numpy; a point the model sends to infinity counts with 1e-9."""
    x, y = _points(30, seed=1)
    px, py = _mapped(_HOMOGRAPHY, x, y)
    shifted = np.eye(3)
    shifted[0, 2] = 0.1
    out = kernels.model_residuals(np.stack([_HOMOGRAPHY, np.eye(3), shifted]), x, y, px, py)
    assert out.shape == (3, 30)
    np.testing.assert_allclose(out[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(out[1], np.hypot(x - px, y - py), rtol=1e-12)
    np.testing.assert_allclose(out[2], np.hypot(x + 0.1 - px, y - py), rtol=1e-12)
    at_infinity = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    zero, one = np.zeros(1), np.ones(1)
    far = kernels.model_residuals(at_infinity[None], zero, zero, one, one)
    assert far[0, 0] == pytest.approx(np.sqrt(2.0))  # (0 / 1e-9 - 1, 0 / 1e-9 - 1)


@pytest.mark.parametrize("params", [2, 4, 6, 8])
def test_fit_model_recovers_each_model_exactly(params: int) -> None:
    """Noise-free points of a translation, a similarity, an affine map and a homography: each
    model is recovered to rounding from the identity, with residuals of zero."""
    truth = {
        2: np.array([[1.0, 0.0, 0.07], [0.0, 1.0, -0.03], [0.0, 0.0, 1.0]]),
        4: np.array([[1.01, -0.02, 0.07], [0.02, 1.01, -0.03], [0.0, 0.0, 1.0]]),
        6: np.array([[1.01, 0.04, 0.07], [-0.02, 0.98, -0.03], [0.0, 0.0, 1.0]]),
        8: _HOMOGRAPHY,
    }[params]
    x, y = _points(60, seed=2)
    px, py = _mapped(truth, x, y)
    w0 = np.ones(60)
    h, resid, _ = kernels.fit_model(
        x, y, px, py, w0, w0 > 0, np.eye(3), params, 10, 0.01, 0.1, 1e-12, *_NO_EDGES
    )
    np.testing.assert_allclose(h, truth, atol=1e-9)
    np.testing.assert_allclose(resid, 0.0, atol=1e-9)


def test_fit_model_agrees_with_numpy_weighted_least_squares() -> None:
    """One solve (one iteration) on noisy points with uneven weights is numpy's weighted least
    squares of the linearised homography, and leaves out the points not inlying."""
    x, y = _points(80, seed=3)
    px, py = _mapped(_HOMOGRAPHY, x, y)
    rng = np.random.default_rng(4)
    px, py = px + rng.normal(0.0, 0.01, 80), py + rng.normal(0.0, 0.01, 80)
    w0 = rng.uniform(0.2, 1.0, 80)
    inlier = rng.random(80) > 0.2
    h, _, _ = kernels.fit_model(
        x, y, px, py, w0, inlier, np.eye(3), 8, 1, 1.0, 2.0, 0.0, *_NO_EDGES
    )
    zero, one = np.zeros(80), np.ones(80)
    a = np.concatenate([
        np.stack([x, y, one, zero, zero, zero, -x * px, -y * px], axis=1),
        np.stack([zero, zero, zero, x, y, one, -x * py, -y * py], axis=1),
    ])  # fmt: skip
    sw = np.sqrt(np.concatenate([w0 * inlier, w0 * inlier]))
    q = np.linalg.lstsq(a * sw[:, None], np.concatenate([px, py]) * sw, rcond=None)[0]
    np.testing.assert_allclose(h, np.append(q, 1.0).reshape(3, 3), rtol=1e-9, atol=1e-12)


def test_fit_model_gives_outliers_no_pull() -> None:
    """A quarter of the points displaced far (an object, mismatches), all of them inlying at the
    start: the first solve is pulled off (by 0.07), then the displaced points lie beyond the
    cut-off, weigh nothing, and the second solve is the background's model exactly."""
    x, y = _points(80, seed=5)
    px, py = _mapped(_HOMOGRAPHY, x, y)
    px[:20] += 0.3
    w0 = np.ones(80)
    fits = [
        kernels.fit_model(x, y, px, py, w0, w0 > 0, np.eye(3), 8, k, 0.02, 0.15, 1e-12, *_NO_EDGES)[
            :2
        ]
        for k in (1, 20)
    ]
    assert np.abs(fits[0][0] - _HOMOGRAPHY).max() > 0.05
    h, resid = fits[1]
    np.testing.assert_allclose(h, _HOMOGRAPHY, atol=1e-9)
    assert (resid[:20] > 0.2).all()
    np.testing.assert_allclose(resid[20:], 0.0, atol=1e-9)


def test_fit_model_keeps_its_start_when_nothing_determines_it() -> None:
    """No inlying point (a singular system): the start and its residuals come back."""
    x, y = _points(10, seed=6)
    start = np.eye(3)
    start[0, 2] = 0.2
    w0 = np.ones(10)
    h, resid, _ = kernels.fit_model(x, y, x, y, w0, w0 < 0, start, 8, 4, 1.0, 2.0, 1e-9, *_NO_EDGES)
    np.testing.assert_array_equal(h, start)
    np.testing.assert_allclose(resid, 0.2)


def _edges(h: NDArray[np.float64], n: int, seed: int) -> NDArray[np.float64]:
    """``n`` edges at random points with random normals, where ``h`` says each point was across
    its edge: rows x, y, ex, ey, e . x_prev, weight 1."""
    x, y = _points(n, seed=seed)
    angle = np.random.default_rng(seed + 100).uniform(0.0, np.pi, n)
    ex, ey = np.cos(angle), np.sin(angle)
    px, py = _mapped(h, x, y)
    return np.stack([x, y, ex, ey, ex * px + ey * py, np.ones(n)], axis=1)


def test_fit_model_recovers_a_homography_that_edges_determine() -> None:
    """Three points (six equations: too few for eight parameters) and 40 edges, each known only
    across itself: together they fix the homography, recovered to rounding with every residual
    zero."""
    x, y = _points(3, seed=7)
    px, py = _mapped(_HOMOGRAPHY, x, y)
    w0 = np.ones(3)
    edges = _edges(_HOMOGRAPHY, 40, seed=8)
    h, resid, eres = kernels.fit_model(
        x, y, px, py, w0, w0 > 0, np.eye(3), 8, 30, 1.0, 2.0, 1e-13, edges, edges[:, 5] > 0
    )
    np.testing.assert_allclose(h, _HOMOGRAPHY, atol=1e-8)
    np.testing.assert_allclose(resid, 0.0, atol=1e-8)
    np.testing.assert_allclose(eres, 0.0, atol=1e-8)


def test_an_edge_gives_one_equation_across_itself() -> None:
    """A translation from vertical edges (normals along x) and two points: one solve is numpy's
    weighted least squares with one row per edge, the x row alone (the along-edge part, y, is
    the start's and drops out)."""
    t = np.array([[1.0, 0.0, 0.04], [0.0, 1.0, -0.02], [0.0, 0.0, 1.0]])
    x, y = _points(2, seed=9)
    px, py = _mapped(t, x, y)
    ex_, ey_ = _points(6, seed=10)
    rng = np.random.default_rng(11)
    edges = np.stack(
        [ex_, ey_, np.ones(6), np.zeros(6), ex_ + 0.04 + rng.normal(0, 0.01, 6), np.full(6, 0.5)],
        axis=1,
    )
    w0 = np.ones(2)
    h, _, _ = kernels.fit_model(
        x, y, px, py, w0, w0 > 0, np.eye(3), 2, 1, 1.0, 2.0, 0.0, edges, edges[:, 5] > 0
    )
    # Unknowns (tx, ty): points give tx = px - x and ty = py - y; an edge gives tx = pn - x.
    a = np.concatenate([np.tile([1.0, 0.0], (2, 1)), np.tile([0.0, 1.0], (2, 1)),
                        np.tile([1.0, 0.0], (6, 1))])  # fmt: skip
    b = np.concatenate([px - x, py - y, edges[:, 4] - ex_])
    sw = np.sqrt(np.concatenate([w0, w0, edges[:, 5]]))
    q = np.linalg.lstsq(a * sw[:, None], b * sw, rcond=None)[0]
    np.testing.assert_allclose(h[:2, 2], q, rtol=1e-12, atol=1e-12)


def test_fit_model_gives_outlying_edges_no_pull() -> None:
    """Ten of 40 edges measured 0.3 off (a moving object's edges): once beyond the cut-off they
    weigh nothing and the fit is the others' homography exactly."""
    x, y = _points(20, seed=12)
    px, py = _mapped(_HOMOGRAPHY, x, y)
    edges = _edges(_HOMOGRAPHY, 40, seed=13)
    edges[:10, 4] += 0.3
    w0 = np.ones(20)
    h, _, eres = kernels.fit_model(
        x, y, px, py, w0, w0 > 0, np.eye(3), 8, 20, 0.02, 0.15, 1e-12, edges, edges[:, 5] > 0
    )
    np.testing.assert_allclose(h, _HOMOGRAPHY, atol=1e-9)
    assert (np.abs(eres[:10]) > 0.2).all()
    np.testing.assert_allclose(eres[10:], 0.0, atol=1e-9)


def test_grow_seeds_skips_seeds_inside_a_spot_found_and_stops_at_most() -> None:
    """Seeds in order: a second maximum inside a spot already found is not grown again, a
    seed that is no spot (on plain background) gives nothing, and no more than ``most``
    spots come back, each as grow_spot measures it."""
    response = np.zeros((60, 90), np.uint8)
    for x0 in (10, 40, 70):
        response[28:32, x0 : x0 + 4] = 80
    other = np.zeros_like(response)
    params = (13, 3.0, 0.3, 6.0, 0.3, 3, 0.75, 2, 0.3)
    seeds = np.array(
        [[1, 11, 29], [1, 12, 30], [1, 50, 10], [1, 41, 29], [1, 71, 29]], np.int64
    )  # two in the first spot, one on plain background, one in each other spot
    floors = np.full(len(seeds), 6.0)
    index, boxes, measures = kernels.grow_seeds(
        (other, response), response, 13, seeds, floors, 2, params
    )
    assert index.tolist() == [0, 3]  # the second seed is inside the first spot; the third no spot
    assert boxes.tolist() == [[10, 28, 4, 4], [40, 28, 4, 4]]
    alone = kernels.grow_spot(response, response, 1, 13, other, 41, 29, 6.0, *params)
    assert alone[0]
    assert tuple(measures[1]) == pytest.approx(alone[5:])


@pytest.mark.parametrize("side", [3, 7, 13, 25])
def test_upright_top_hat_is_opencvs_at_every_pixel(side: int) -> None:
    """The top-hats by a vertical line, pixel by pixel, are what cv2.morphologyEx's BLACKHAT
    and TOPHAT give over the whole image: inside it, within half a line of its top and
    bottom (the pixels beyond ignored) and on an image shorter than the line."""
    rng = np.random.default_rng(side)
    line = cv2.getStructuringElement(cv2.MORPH_RECT, (1, side))
    for shape in ((40, 23), (side - 1, 9)):
        image = np.asarray(
            cv2.GaussianBlur((rng.random(shape) * 255).astype(np.uint8), (3, 3), 0.8), np.uint8
        )
        dark = cv2.morphologyEx(image, cv2.MORPH_BLACKHAT, line)
        bright = cv2.morphologyEx(image, cv2.MORPH_TOPHAT, line)
        assert dark.any()
        assert bright.any()
        got_dark = np.zeros_like(dark)
        got_bright = np.zeros_like(bright)
        for y in range(shape[0]):
            for x in range(shape[1]):
                got_dark[y, x] = kernels.upright_top_hat(image, x, y, side, False)
                got_bright[y, x] = kernels.upright_top_hat(image, x, y, side, True)
        np.testing.assert_array_equal(got_dark, dark)
        np.testing.assert_array_equal(got_bright, bright)


@pytest.mark.parametrize("shape", [(240, 320), (180, 320), (61, 83)])
def test_seed_points_are_opencvs_local_maxima_over_the_cells_bars(shape: tuple[int, int]) -> None:
    """The seeds are the pixels away from the edge that reach their cell's bar (the bars
    stretched over the image as cv2.resize's nearest neighbour does, also where the cells do
    not divide the image) and equal the 3 x 3 dilation: what OpenCV's compare, dilate and
    findNonZero give, in the same order."""
    h, w = shape
    rng = np.random.default_rng(h + w)
    response = np.asarray(
        cv2.GaussianBlur((rng.random(shape) ** 6 * 255).astype(np.uint8), (3, 3), 0.8)
    )
    gw, gh = -(-w // 8), -(-h // 8)
    bar = rng.integers(0, 40, (gh, gw)).astype(np.uint8)
    edge = 6
    stretched = cv2.resize(bar, (w, h), interpolation=cv2.INTER_NEAREST)
    seed = cv2.bitwise_and(
        cv2.compare(response, stretched, cv2.CMP_GE),
        cv2.compare(response, cv2.dilate(response, np.ones((3, 3), np.uint8)), cv2.CMP_GE),
    )
    seed[:edge], seed[h - edge :], seed[:, :edge], seed[:, w - edge :] = 0, 0, 0, 0
    expect = cv2.findNonZero(seed).reshape(-1, 2)
    got = kernels.seed_points(response, bar, *_cell_maps((gh, gw), (h, w)), edge)
    assert len(expect) > 10
    assert np.array_equal(got, expect)


def _push_pull_reference(planes: F32, fill: float, trust: float) -> tuple[F32, F32]:
    """The push-pull with OpenCV's own pyramid and bilinear resize."""
    pyramid = [planes]
    while min(pyramid[-1].shape[:2]) > 2:
        pyramid.append(np.asarray(cv2.pyrDown(pyramid[-1]), np.float32))
    wsum = pyramid[-1][..., 2:3]
    est = pyramid[-1][..., :2] / np.maximum(wsum, 1e-6)
    support = wsum / (wsum + trust)
    for level in reversed(pyramid[:-1]):
        wsum = level[..., 2:3]
        seen = wsum / (wsum + trust)
        size = level.shape[1::-1]
        up = cv2.resize(est, size, interpolation=cv2.INTER_LINEAR)
        up_support = cv2.resize(support, size, interpolation=cv2.INTER_LINEAR).reshape(wsum.shape)
        est = (level[..., :2] + fill * up) / (wsum + fill)
        support = seen + (1.0 - seen) * up_support
    return np.asarray(est, np.float32), np.asarray(support[..., 0], np.float32)


@pytest.mark.parametrize("shape", [(30, 40), (23, 40), (17, 9)])
def test_push_pull_is_opencvs_pyramid_and_bilinear_fill(shape: tuple[int, int]) -> None:
    """The compiled push-pull gives what cv2.pyrDown and cv2.resize give (float rounding
    apart), also on sizes that halve unevenly: a trusted patch fills the untrusted rest, with
    a support that falls off away from it."""
    rng = np.random.default_rng(shape[0])
    rows, cols = shape
    weight = np.zeros(shape, np.float32)
    weight[2:6, 3:8] = rng.random((4, 5)).astype(np.float32)
    u = rng.normal(3.0, 0.5, shape).astype(np.float32)
    v = rng.normal(-1.0, 0.5, shape).astype(np.float32)
    planes = np.ascontiguousarray(np.stack([weight * u, weight * v, weight], axis=-1))
    est, support = kernels.push_pull(planes, 0.05, 0.002)
    ref_est, ref_support = _push_pull_reference(planes, 0.05, 0.002)
    assert est.shape == (rows, cols, 2)
    assert np.abs(est - ref_est).max() < 1e-5
    assert np.abs(support - ref_support).max() < 1e-5
    assert support[3, 4] > 0.9
    assert support[-1, -1] < support[3, 4]


def _extent_reference(
    diff: F32, core: tuple[slice, slice], bar: float, spread: float, open_sides: tuple[bool, ...]
) -> tuple[int, tuple[int, int, int, int] | None, tuple[float, float, float] | None]:
    """The object's extent with OpenCV's connected components, bounding rect and dilation and
    numpy's percentile: (status, box, (centre x, centre y, size))."""
    mask = (diff > bar).astype(np.uint8)
    count, labels = cv2.connectedComponents(mask, connectivity=8)
    keep = np.bincount(labels[core].ravel(), minlength=count) > 0
    keep[0] = False
    if not keep.any():
        return 0, None, None
    selected = keep[labels]
    sx, sy, sw, sh = cv2.boundingRect(selected.astype(np.uint8))
    box = (sx, sy, sw, sh)
    touching = (sx == 0, sy == 0, sx + sw == diff.shape[1], sy + sh == diff.shape[0])
    contrast = float(np.percentile(diff[selected], 90.0))
    if spread > 0.35 * contrast:
        return 0, box, None
    if any(touching):
        return (
            (1 if any(t and o for t, o in zip(touching, open_sides, strict=True)) else 0),
            box,
            None,
        )
    edge = cv2.dilate(selected.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    cover = np.where(edge, np.clip(diff / contrast, 0.0, 1.0), 0.0).astype(np.float64)
    area = float(cover.sum())
    if area < 1.0:
        return 0, box, None
    rows, cols = np.indices(diff.shape)
    centre = (float((cover * cols).sum() / area), float((cover * rows).sum() / area))
    return 2, box, (*centre, float(np.sqrt(area)))


@pytest.mark.parametrize("seed", range(8))
def test_object_extent_is_opencvs_components_and_numpys_percentile(seed: int) -> None:
    """The compiled extent of a window's object gives what OpenCV's connected components,
    bounding rect and dilation and numpy's percentile give: the components through the core
    only (a second blob beside it is not the object), overflow only on an open side, nothing
    over texture; the centre and size to float rounding."""
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(24, 80)), int(rng.integers(24, 80))
    ys, xs = np.indices((h, w))
    diff = rng.normal(0.0, 1.5, (h, w)).astype(np.float32)
    cy, cx, r = h / 2 + rng.normal(0, 3), w / 2 + rng.normal(0, 3), rng.uniform(2, 0.6 * min(h, w))
    diff += (40.0 * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * (r / 2) ** 2))).astype(
        np.float32
    )
    diff[2:6, 2:6] += 30.0  # a blob away from the core
    diff = np.abs(diff)
    core = (slice(h // 2 - 4, h // 2 + 4), slice(w // 2 - 4, w // 2 + 4))
    open_sides = tuple(bool(b) for b in rng.integers(0, 2, 4))
    for bar, spread in ((6.0, 1.0), (2.0, 1.0), (6.0, 20.0), (1e6, 1.0)):
        status, box, found = _extent_reference(diff, core, bar, spread, open_sides)
        got = kernels.object_extent(
            diff,
            np.array([core[0].start, core[0].stop, core[1].start, core[1].stop], np.int64),
            bar,
            spread,
            np.array(open_sides, np.bool_),
            0.35,
            90.0,
        )
        assert got[0] == status, (bar, spread)
        if box is not None and status:
            assert tuple(int(v) for v in got[1]) == box
        if found is not None:
            assert np.allclose(got[2:], found, rtol=1e-5, atol=1e-5)


def test_residual_field_is_numpys_prediction_and_coverage() -> None:
    """The compiled residual gives, to the bit, what numpy's elementwise code gives: measured
    minus predicted flow (float64 prediction, float32 result), its float32 speed, and whether
    the block's content was at least 0.9 inside the previous frame (float32 arithmetic)."""
    rng = np.random.default_rng(5)
    h, w, n = 240, 320, 16
    xs = (np.arange(w // n) * n + n / 2 - 0.5).astype(np.float32)
    ys = (np.arange(h // n) * n + n / 2 - 0.5).astype(np.float32)
    matrix = np.array([[1.01, 0.002, -3.5], [-0.001, 0.99, 2.25], [1e-5, -2e-5, 1.0]])
    u = rng.normal(2.0, 3.0, (len(ys), len(xs))).astype(np.float32)
    v = rng.normal(-1.0, 3.0, (len(ys), len(xs))).astype(np.float32)
    ru, rv, speed, in_view = kernels.residual_field(matrix, u, v, xs, ys, n / 2, h, w, 0.9)
    pu, pv = predict(matrix, xs[None, :], ys[:, None])
    ref_u, ref_v = (u - pu).astype(np.float32), (v - pv).astype(np.float32)
    assert np.array_equal(ru, ref_u)
    assert np.array_equal(rv, ref_v)
    assert np.array_equal(speed, np.hypot(ref_u, ref_v).astype(np.float32))
    sx, sy = xs[None, :] - (u - ref_u), ys[:, None] - (v - ref_v)
    half = n / 2
    ox = np.clip(sx + half - (w - 0.5), 0.0, None) + np.clip(-0.5 - (sx - half), 0.0, None)
    oy = np.clip(sy + half - (h - 0.5), 0.0, None) + np.clip(-0.5 - (sy - half), 0.0, None)
    covered = np.clip(1.0 - ox / float(n), 0.0, 1.0) * np.clip(1.0 - oy / float(n), 0.0, 1.0)
    expect = covered >= 0.9
    assert np.array_equal(in_view, expect)
    assert 0 < int((~expect).sum()) < expect.size // 4  # the edge blocks, some of them


def test_aperture_speed_is_numpys_expression_on_the_principal_axes() -> None:
    """The compiled aperture speed gives, to the bit, numpy's float32 expression on the
    principal axes: the residual along an edge scaled down, isotropic texture unchanged."""
    rng = np.random.default_rng(6)
    rows, cols = 15, 20
    gx, gy = rng.normal(0, 5, (2, rows, cols)).astype(np.float32)
    tensor = np.stack([gx * gx + 0.5, gx * gy, gy * gy + 0.01], axis=-1).astype(np.float32)
    tensor[0, 0] = (4.0, 0.0, 4.0)  # isotropic
    ru, rv = rng.normal(0, 2, (2, rows, cols)).astype(np.float32)
    scale = rng.random((rows, cols)).astype(np.float32)
    got = kernels.aperture_speed(ru, rv, tensor, 0.1, scale)
    lam_max, lam_min, ex, ey = kernels.principal_axes(tensor)
    across, along = ru * ex + rv * ey, rv * ex - ru * ey
    ratio = np.maximum(lam_min / np.maximum(lam_max, 1e-9), 0.1)
    expect = np.sqrt(across * across + ratio * along * along).astype(np.float32) * scale
    assert np.array_equal(got, expect)
    assert np.isclose(got[0, 0], np.hypot(ru[0, 0], rv[0, 0]) * scale[0, 0], rtol=1e-6)


def test_fit_blocks_and_edge_rows_are_numpys_selection_and_normalisation() -> None:
    """The ego-motion fit's rows: the trusted blocks (weight, finite flow) thinned to every
    k-th, in normalised coordinates, and the edges' rows, as numpy's indexing gives them, to
    the bit; the narrow spread is the weighted principal-axis formula with unit weights."""
    rng = np.random.default_rng(7)
    rows, cols, most = 30, 40, 400
    xs = (np.arange(cols) * 16 + 7.5).astype(np.float32)
    ys = (np.arange(rows) * 16 + 7.5).astype(np.float32)
    u, v = rng.normal(0, 3, (2, rows, cols)).astype(np.float32)
    weight = rng.random((rows, cols)).astype(np.float32)
    u[3, 4] = np.nan
    gx, gy = np.tile(xs.astype(np.float64), rows), np.repeat(ys.astype(np.float64), cols)
    cx, cy, norm = float(gx.mean()), float(gy.mean()), 400.0
    idx, nx, ny, npx, npy, w0, n_good = kernels.fit_blocks(
        u, v, weight, gx, gy, (cx, cy), norm, 0.1, most
    )
    fu, fv, fw = (a.ravel().astype(np.float64) for a in (u, v, weight))
    good = np.flatnonzero((fw >= 0.1) & np.isfinite(fu) & np.isfinite(fv))
    assert n_good == good.size > most
    ref = good[:: -(-good.size // most)]
    assert np.array_equal(idx, ref)
    assert np.array_equal(nx, (gx[ref] - cx) / norm)
    assert np.array_equal(npx, (gx[ref] - cx) / norm - fu[ref] / norm)
    assert np.array_equal(npy, (gy[ref] - cy) / norm - fv[ref] / norm)
    assert np.array_equal(w0, fw[ref])
    flat = np.sort(rng.choice(rows * cols, 500, replace=False)).astype(np.intp)
    ex, ey, normal, strength = rng.normal(0, 1, (4, 500)).astype(np.float32)
    got = kernels.edge_rows(flat, ex, ey, normal, strength, gx, gy, (cx, cy), norm, most)
    keep = slice(None, None, 2)
    x, y = (gx[flat[keep]] - cx) / norm, (gy[flat[keep]] - cy) / norm
    a, b = ex[keep].astype(np.float64), ey[keep].astype(np.float64)
    pn = a * x + b * y - normal[keep].astype(np.float64) / norm
    expect = np.stack([x, y, a, b, pn, strength[keep].astype(np.float64)], axis=1)
    assert np.array_equal(got, expect)
    inlier = rng.random(nx.size) < 0.5
    px, py = nx[inlier], ny[inlier]
    cov = np.cov(np.stack([px, py]), bias=True)
    assert np.isclose(kernels.narrow_spread(nx, ny, inlier), np.sqrt(np.linalg.eigvalsh(cov)[0]))


def _rescan_reference(
    images: tuple[F32, F32], predicted: F32, block: tuple[int, int], n: int, radius: int
) -> tuple[float, float] | None:
    """One block searched again with cv2.matchTemplate over the replicated window and the
    rescan's tests (blockflow's constants): its new vector, or None where it keeps its own."""
    prev, cur = images
    r, c = block
    h, w = prev.shape
    y0, x0 = r * n, c * n
    wx = round(x0 - float(predicted[r, c, 0])) - radius
    wy = round(y0 - float(predicted[r, c, 1])) - radius
    side = n + 2 * radius
    ys, xs = (
        np.clip(np.arange(wy, wy + side), 0, h - 1),
        np.clip(np.arange(wx, wx + side), 0, w - 1),
    )
    window = np.ascontiguousarray(prev[ys[:, None], xs[None, :]])
    ssd = cv2.matchTemplate(window, cur[y0 : y0 + n, x0 : x0 + n], cv2.TM_SQDIFF)
    _, _, (mx, my), _ = cv2.minMaxLoc(ssd)
    best = float(ssd[my, mx]) + n * n
    ego = float(ssd[radius - 1 : radius + 2, radius - 1 : radius + 2].min())
    far = max(abs(mx - radius), abs(my - radius)) > 1
    inside = 0 < mx < 2 * radius and 0 < my < 2 * radius
    apart = ssd.copy()
    apart[max(my - 2, 0) : my + 3, max(mx - 2, 0) : mx + 3] = np.inf
    if not (far and best < 0.5 * ego and inside and best < 0.5 * float(apart.min())):
        return None

    def vertex(a: float, b: float, d: float) -> float:
        den = a - 2.0 * b + d
        return float(np.clip(0.5 * (a - d) / den, -0.5, 0.5)) if den > 0 else 0.0

    at = float(ssd[my, mx])
    sx = vertex(float(ssd[my, mx - 1]), at, float(ssd[my, mx + 1]))
    sy = vertex(float(ssd[my - 1, mx]), at, float(ssd[my + 1, mx]))
    return x0 - (wx + mx + sx), y0 - (wy + my + sy)


def test_rescan_blocks_is_matchtemplate_and_the_rescans_tests() -> None:
    """The compiled rescan replaces the blocks that cv2.matchTemplate and the rescan's tests
    replace (a patch moved far from where the ego-motion says, some of them at the image's
    edge, where the window is replicated), with the same vectors to float rounding, and
    leaves the rest alone."""
    n, radius = 8, 10
    prev = _image(96, 128, seed=21, blur=1.5)
    cur = np.asarray(np.roll(prev, (1, -2), axis=(0, 1)), np.float32)  # the background: (-2, 1)
    cur[40:56, 48:64] = prev[33:49, 55:71]  # an object: (-7, 7)
    cur[0:8, 0:8] = prev[5:13, 3:11]  # one at the edge
    rows, cols = 96 // n, 128 // n
    predicted = np.tile(np.array([-2.0, 1.0], np.float32), (rows, cols, 1))
    predicted[2, 3] = (-2.4, 0.6)  # rounded to the nearest pixel
    blocks = np.arange(rows * cols, dtype=np.intp)
    u, v = predicted[..., 0].copy(), predicted[..., 1].copy()
    replaced = kernels.rescan_blocks(
        prev, cur, u, v, predicted, blocks, n, radius, float(n * n), 1, 0.5, 2, 0.5
    )
    expect = {
        (r, c): _rescan_reference((prev, cur), predicted, (r, c), n, radius)
        for r in range(rows)
        for c in range(cols)
    }
    found = {(int(r), int(c)) for r, c in np.argwhere(replaced)}
    assert found == {k for k, m in expect.items() if m is not None}
    assert (5, 6) in found
    assert (0, 0) in found
    for (r, c), moved in expect.items():
        if moved is not None:
            assert abs(u[r, c] - moved[0]) < 1e-3
            assert abs(v[r, c] - moved[1]) < 1e-3
        else:
            assert (u[r, c], v[r, c]) == tuple(predicted[r, c])


def test_spot_seeds_are_opencvs_blur_and_numpys_ratio_order() -> None:
    """The compiled seeds of both top-hats: the local maxima that reach min_ratio times the
    mean response around them (cv2.blur of the cells) and min_contrast, the highest ratio
    first (ties in the order found), with their floors and ratios, as the OpenCV and numpy
    expressions give them, to the bit."""
    rng = np.random.default_rng(9)
    h, w, cell, win, edge, most = 120, 160, 8, 3, 6, 24
    gh, gw = h // cell, w // cell
    responses = [
        np.asarray(cv2.GaussianBlur((rng.random((h, w)) ** 8 * 255).astype(np.uint8), (3, 3), 0.8))
        for _ in range(2)
    ]
    cells = [np.asarray(cv2.resize(r, (gw, gh), interpolation=cv2.INTER_AREA)) for r in responses]
    maps = _cell_maps((gh, gw), (h, w))
    chosen, floors, ratios = kernels.spot_seeds(
        *responses, *cells, win, 3.0, 12.0, *maps, edge, cell, most
    )
    parts = []
    for which, (response, c) in enumerate(zip(responses, cells, strict=True)):
        local = np.asarray(cv2.blur(c.astype(np.float32), (win, win)), np.float32)
        bar = np.ceil(np.maximum(3.0 * local, 12.0))
        points = kernels.seed_points(response, np.minimum(bar, 255).astype(np.uint8), *maps, edge)
        xs, ys = points[:, 0], points[:, 1]
        around = local[ys // cell, xs // cell]
        ratio = (response[ys, xs] / np.maximum(around, 1.0)).astype(np.float32)
        parts.append((ratio, np.full(xs.size, which), xs, ys, around))
    ratio, which_of, xs, ys, around = (np.concatenate(p) for p in zip(*parts, strict=True))
    best = np.argsort(-ratio, kind="stable")[:most]
    assert len(best) == most
    assert np.array_equal(chosen, np.stack([which_of[best], xs[best], ys[best]], axis=1))
    assert np.array_equal(floors, np.maximum(12.0, 3.0 * around[best].astype(np.float64)))
    assert np.array_equal(ratios, ratio[best])
    assert {0, 1} <= set(chosen[:, 0].tolist())


def test_associate_is_the_greedy_nearest_first_of_numpys_stable_sort() -> None:
    """The compiled association pairs what a stable sort of all in-gate distances (numpy)
    and a greedy pass give, ties included (points on a grid: many equal distances)."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        n, m = int(rng.integers(1, 12)), int(rng.integers(1, 12))
        pred = rng.integers(0, 6, (n, 2)).astype(np.float64)
        found = rng.integers(0, 6, (m, 2)).astype(np.float64)
        gate = rng.uniform(0.5, 3.0, n)
        dist = np.hypot(found[None, :, 0] - pred[:, None, 0], found[None, :, 1] - pred[:, None, 1])
        pi_s, fi_s = np.nonzero(dist <= gate[:, None])
        expect: dict[int, int] = {}
        for k in np.argsort(dist[pi_s, fi_s], kind="stable").tolist():
            p, f = int(pi_s[k]), int(fi_s[k])
            if p not in expect and f not in expect.values():
                expect[p] = f
        got = {int(p): int(f) for p, f in kernels.associate(pred, found, gate).tolist()}
        assert got == expect


def test_selection_and_smallest_first_are_numpys_sort() -> None:
    """The kernels' selection gives the k-th smallest (numpy's sort), the smallest-first
    indices a stable argsort's first few, ties (repeated values) included."""
    rng = np.random.default_rng(12)
    for n in (1, 2, 7, 64, 301):
        values = rng.integers(0, 9, n).astype(np.float32)
        for k in {0, n // 2, n - 1}:
            assert kernels._select(values.copy(), k) == np.sort(values)[k]
        for most in (1, 5, n, n + 3):
            expect = np.argsort(values, kind="stable")[:most]
            assert np.array_equal(kernels._smallest_first(values, most), expect)
