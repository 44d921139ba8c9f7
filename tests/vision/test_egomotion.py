"""Ego-motion: the robust fit of the camera's own motion to a weighted block flow field."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from service.config import EgoMotionConfig
from service.messages import EgoMotion
from service.vision.blockflow import EdgeNormals
from service.vision.egomotion import Pinhole, fit_egomotion, predict, rotation_matrix

W, H, BLOCK = 640, 480, 16
F64 = NDArray[np.float64]


def _grid() -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    xs = (np.arange(W // BLOCK) * BLOCK + BLOCK / 2 - 0.5).astype(np.float32)
    ys = (np.arange(H // BLOCK) * BLOCK + BLOCK / 2 - 0.5).astype(np.float32)
    return xs, ys


def _field(
    matrix: F64, noise_px: float = 0.0, seed: int = 0
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The block flow (u, v) that ``matrix`` (current -> previous) gives, plus noise."""
    xs, ys = _grid()
    gx, gy = np.meshgrid(xs, ys)
    u, v = predict(matrix, gx, gy)
    rng = np.random.default_rng(seed)
    u = u + rng.normal(0.0, noise_px, u.shape)
    v = v + rng.normal(0.0, noise_px, v.shape)
    return u.astype(np.float32), v.astype(np.float32)


def _fit(
    u: NDArray[np.float32],
    v: NDArray[np.float32],
    weight: NDArray[np.float32],
    cfg: EgoMotionConfig | None = None,
    camera: Pinhole | None = None,
) -> EgoMotion:
    xs, ys = _grid()
    return fit_egomotion(
        u,
        v,
        weight,
        xs,
        ys,
        cfg or EgoMotionConfig(),
        norm_px=0.5 * float(np.hypot(W, H)),
        camera=camera,
    )


def _flow_error(fitted: F64, truth: F64) -> float:
    """Largest difference (px/frame) between the flows two models predict over the frame."""
    xs, ys = _grid()
    gx, gy = np.meshgrid(xs, ys)
    fu, fv = predict(fitted, gx, gy)
    tu, tv = predict(truth, gx, gy)
    return float(np.hypot(fu - tu, fv - tv).max())


def _rotation(deg: float, focal_px: float = 450.0, yaw_deg: float = 0.0) -> F64:
    """K R K^-1 for a camera rotating by ``deg`` about its optical axis (and a little yaw)."""
    k = np.array([[focal_px, 0, W / 2], [0, focal_px, H / 2], [0, 0, 1.0]])
    a, b = np.radians(deg), np.radians(yaw_deg)
    roll = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    yaw = np.array([[np.cos(b), 0, np.sin(b)], [0, 1.0, 0], [-np.sin(b), 0, np.cos(b)]])
    m = k @ roll @ yaw @ np.linalg.inv(k)
    return np.asarray(m / m[2, 2], np.float64)


def _zoom(scale: float, x0: float, y0: float) -> F64:
    """Current -> previous for content growing by ``scale`` about (x0, y0)."""
    return np.array(
        [[1 / scale, 0, x0 * (1 - 1 / scale)], [0, 1 / scale, y0 * (1 - 1 / scale)], [0, 0, 1.0]]
    )


def test_pure_rotation_is_fitted_by_the_homography() -> None:
    """A camera rotating about its axis (with some yaw) is recovered to a hundredth of a pixel."""
    truth = _rotation(1.2, yaw_deg=0.8)
    u, v = _field(truth)
    ego = _fit(u, v, np.full(u.shape, 0.8, np.float32))
    assert ego.valid
    assert ego.model == "homography"
    assert _flow_error(ego.matrix, truth) < 0.01


@pytest.mark.parametrize("model", ["affine", "homography"])
def test_zoom_about_a_point_is_fitted(model: str) -> None:
    """Forward flight's zoom about the focus of expansion is fitted by either model, in noise."""
    truth = _zoom(1.02, 250.0, 300.0)
    u, v = _field(truth, noise_px=0.2, seed=1)
    ego = _fit(
        u, v, np.full(u.shape, 0.8, np.float32), EgoMotionConfig.model_validate({"model": model})
    )
    assert ego.valid
    assert _flow_error(ego.matrix, truth) < 0.1


def test_textureless_field_is_not_valid() -> None:
    """Blocks that all weigh little (open sky) give no motion: valid False and the identity."""
    u, v = _field(_zoom(1.02, 320.0, 240.0))
    ego = _fit(u, v, np.full(u.shape, 0.01, np.float32))
    assert not ego.valid
    assert np.array_equal(ego.matrix, np.eye(3))


def test_a_moving_object_does_not_bias_the_fit() -> None:
    """A compact group of blocks moving their own way is an outlier, however well textured."""
    truth = _rotation(0.5)
    u, v = _field(truth, noise_px=0.1, seed=2)
    weight = np.full(u.shape, 0.3, np.float32)
    u[10:14, 20:24] += 6.0  # a 64 x 64 px object moving right, weighing three times as much
    weight[10:14, 20:24] = 0.9
    ego = _fit(u, v, weight)
    assert ego.valid
    assert _flow_error(ego.matrix, truth) < 0.1


def test_a_followed_target_over_a_strip_of_ground_is_not_background() -> None:
    """Ground only in the bottom rows and a textured target the camera follows: the motion is
    the ground's, not a model bent to fit both."""
    u = np.zeros((H // BLOCK, W // BLOCK), np.float32)
    v = np.zeros_like(u)
    weight = np.zeros_like(u)
    u[-3:, :], weight[-3:, :] = -2.0, 0.5  # ground strip panning left
    u[12:15, 18:22], weight[12:15, 18:22] = 0.0, 0.9  # the target, still in the image
    ego = _fit(u, v, weight)
    assert ego.valid
    xs, ys = _grid()
    pu, _ = predict(ego.matrix, xs[20:21], ys[13:14])
    assert pu[0] == pytest.approx(-2.0, abs=0.3)  # the target moves 2 px/frame against it


def test_the_fit_is_deterministic() -> None:
    """The same field gives the same matrix (the sampled hypotheses are seeded)."""
    u, v = _field(_rotation(0.7), noise_px=0.5, seed=3)
    weight = np.random.default_rng(4).uniform(0.1, 0.9, u.shape).astype(np.float32)
    assert np.array_equal(_fit(u, v, weight).matrix, _fit(u, v, weight).matrix)


def test_block_centres_of_any_float_dtype_give_the_same_fit() -> None:
    """The block centres as float64 (or float16) give the fit they give as float32: the
    remembered grid keys on their values, not on their bytes as one dtype."""
    u, v = _field(_zoom(1.02, 150.0, 100.0), noise_px=0.3, seed=5)
    weight = np.full(u.shape, 0.8, np.float32)
    xs, ys = _grid()
    norm = 0.5 * float(np.hypot(W, H))
    cfg = EgoMotionConfig()
    f32 = fit_egomotion(u, v, weight, xs, ys, cfg, norm_px=norm)
    assert f32.valid
    for dtype in (np.float64, np.float16):  # the centres are multiples of 0.5: exact in both
        other = fit_egomotion(u, v, weight, xs.astype(dtype), ys.astype(dtype), cfg, norm_px=norm)
        assert other.valid
        assert np.array_equal(other.matrix, f32.matrix)


FOCAL = 450.0
CAMERA: Pinhole = (FOCAL, FOCAL, W / 2, H / 2)


def _corner_weights() -> NDArray[np.float32]:
    """Texture only in the bottom-left corner (a few clouds), too compact for a homography."""
    weight = np.zeros((H // BLOCK, W // BLOCK), np.float32)
    weight[-5:, :8] = 0.8
    return weight


def test_the_rotation_homography_is_k_r_k_inverse() -> None:
    """rotation_matrix of a roll about the optical axis (plus yaw) is the K R K^-1 above."""
    truth = _rotation(1.2, focal_px=FOCAL)
    assert np.allclose(rotation_matrix(np.array([0.0, 0.0, np.radians(1.2)]), CAMERA), truth)
    yawed = _rotation(0.0, focal_px=FOCAL, yaw_deg=0.8)
    assert np.allclose(rotation_matrix(np.array([0.0, np.radians(0.8), 0.0]), CAMERA), yawed)


def test_a_fast_pan_seen_in_one_corner_is_fitted_as_a_rotation() -> None:
    """Clouds in one corner of a fast pan: an affine map fitted to them bends away from the
    motion elsewhere (by many pixels at the far corner); with the camera's intrinsics the pure
    rotation holds over the whole frame."""
    truth = _rotation(0.6, focal_px=FOCAL, yaw_deg=-1.0)
    u, v = _field(truth, noise_px=0.1, seed=5)
    weight = _corner_weights()
    plain = _fit(u, v, weight)
    assert plain.valid
    assert plain.model != "homography"
    assert _flow_error(plain.matrix, truth) > 5.0
    ego = _fit(u, v, weight, camera=CAMERA)
    assert ego.valid
    assert ego.model == "rotation"
    assert _flow_error(ego.matrix, truth) < 0.5  # 0.1 px of noise on 40 blocks, extrapolated
    exact = _fit(*_field(truth), weight, camera=CAMERA)
    assert _flow_error(exact.matrix, truth) < 1e-3
    off = _fit(u, v, weight, EgoMotionConfig.model_validate({"rotation": False}), CAMERA)
    assert off.model == plain.model
    assert np.array_equal(off.matrix, plain.matrix)


def test_a_zoom_is_not_taken_for_a_rotation() -> None:
    """Forward flight over a compact patch of ground: no rotation explains the expansion, so
    the model fitted stays the one that does."""
    truth = _zoom(1.03, 320.0, 240.0)
    u, v = _field(truth, noise_px=0.1, seed=6)
    ego = _fit(u, v, _corner_weights(), camera=CAMERA)
    assert ego.valid
    assert ego.model != "rotation"
    xs, ys = _grid()
    gx, gy = np.meshgrid(xs[:8], ys[-5:])
    fu, fv = predict(ego.matrix, gx, gy)
    tu, tv = predict(truth, gx, gy)
    assert float(np.hypot(fu - tu, fv - tv).max()) < 0.2  # right where it was fitted


def test_a_large_followed_target_cannot_outvote_a_sparse_background() -> None:
    """The camera follows a helicopter over a nearly blank sky: the 48 blocks of its blurred
    rotor disc sit still in one corner of the frame, while 32 wisps of cloud spread over the
    frame move 6 px a frame, as they did in the last frame. More blocks agree on the target's
    motion, but the background is the motion spread over the frame."""
    rows, cols = H // BLOCK, W // BLOCK
    u = np.zeros((rows, cols), np.float32)
    v = np.zeros_like(u)
    weight = np.zeros_like(u)
    weight[1:7, 1:9] = 0.3  # the target: 48 blocks, still in the image
    for r in range(4):
        for c in range(4):  # two wisps in each cell of a 4 x 4 grid
            for dr in (1, 5):
                rr, cc = r * rows // 4 + dr, c * cols // 4 + 9
                u[rr, cc], weight[rr, cc] = -6.0, 0.6
    last = np.eye(3)
    last[0, 2] = 6.0  # the last frame's motion: the wisps' (x_prev = x + 6)
    xs, ys = _grid()
    ego = fit_egomotion(
        u, v, weight, xs, ys, EgoMotionConfig(), norm_px=0.5 * float(np.hypot(W, H)), prior=last
    )
    assert ego.valid
    pu, pv = predict(ego.matrix, xs[4:5], ys[4:5])
    assert pu[0] == pytest.approx(-6.0, abs=0.2)  # so the target moves 6 px/frame against it
    assert pv[0] == pytest.approx(0.0, abs=0.2)


def _wall_edges(truth: F64) -> EdgeNormals:
    """A corrugated wall over the lower half of the frame (vertical stripes: known across, in
    x) under a roof line (known in y), each edge block's normal flow exactly ``truth``'s."""
    rows, cols = H // BLOCK, W // BLOCK
    xs, ys = _grid()
    gx, gy = np.meshgrid(xs, ys)
    tu, tv = predict(truth, gx, gy)
    wall = np.flatnonzero((np.arange(rows) >= 15)[:, None] & np.ones((1, cols), bool))
    roof = 14 * cols + np.arange(cols)
    flat = np.concatenate([wall, roof])
    ex = np.concatenate([np.ones(wall.size), np.zeros(roof.size)]).astype(np.float32)
    ey = 1.0 - ex
    normal = (ex * tu.ravel()[flat] + ey * tv.ravel()[flat]).astype(np.float32)
    return EdgeNormals(flat, ex, ey, normal, np.full(flat.size, 0.8, np.float32))


def _rolling_corner(
    side: int, noise_px: float, seed: int
) -> tuple[F64, NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """The camera rolls by 1 degree; only a ``side`` x ``side`` corner of blocks (from the
    second row and column) is trusted: (truth, u, v, weight)."""
    truth = _rotation(1.0)
    u, v = _field(truth, noise_px=noise_px, seed=seed)
    weight = np.zeros(u.shape, np.float32)
    weight[1 : 1 + side, 1 : 1 + side] = 0.8
    return truth, u, v, weight


@pytest.mark.parametrize("use_edges", [True, False])
def test_edges_fix_what_a_corner_of_trusted_blocks_cannot(use_edges: bool) -> None:
    """The camera rolls by 1 degree; the only trusted blocks are 25 in the top left corner (0.2 px
    of noise), the rest is blank sky over a corrugated wall. The corner alone fixes a similarity
    that is 0.8 px off at the far corner; the wall's stripes and roof line, known only across
    themselves, make it exact to a few hundredths. With ``edges`` off they are ignored."""
    truth, u, v, weight = _rolling_corner(5, noise_px=0.2, seed=3)
    xs, ys = _grid()
    norm = 0.5 * float(np.hypot(W, H))
    plain = fit_egomotion(u, v, weight, xs, ys, EgoMotionConfig(), norm_px=norm)
    ego = fit_egomotion(
        u, v, weight, xs, ys, EgoMotionConfig(edges=use_edges), norm_px=norm,
        edges=_wall_edges(truth),
    )  # fmt: skip
    assert plain.valid
    assert ego.valid
    assert plain.model == ego.model == "similarity"
    assert _flow_error(plain.matrix, truth) > 0.5
    if use_edges:
        assert _flow_error(ego.matrix, truth) < 0.1
    else:
        np.testing.assert_array_equal(ego.matrix, plain.matrix)


def test_edges_that_disagree_count_against_the_fit() -> None:
    """The same corner, but the wall moves 3 px a frame against the corner's motion: its edges
    do not join the fit, and their weight (most of the trusted and edge weight) makes the share
    that agrees too small: the fit is not valid rather than the corner's motion for the frame."""
    truth, u, v, weight = _rolling_corner(5, noise_px=0.2, seed=3)
    other = truth.copy()
    other[0, 2] += 3.0
    xs, ys = _grid()
    ego = fit_egomotion(
        u, v, weight, xs, ys, EgoMotionConfig(), norm_px=0.5 * float(np.hypot(W, H)),
        edges=_wall_edges(other),
    )  # fmt: skip
    assert not ego.valid


def test_agreeing_edges_count_half_a_block_towards_the_support() -> None:
    """16 trusted blocks are too few to support a fit over a 1200-block field (2% is 24); with
    the wall's 640 edges agreeing (half a block each) the fit is supported and valid, and exact
    over the frame; with 20 edges (10 blocks' worth: 26 in all) it is too, with 10 (21) not."""
    truth, u, v, weight = _rolling_corner(4, noise_px=0.05, seed=4)
    xs, ys = _grid()
    norm = 0.5 * float(np.hypot(W, H))
    assert not fit_egomotion(u, v, weight, xs, ys, EgoMotionConfig(), norm_px=norm).valid
    wall = _wall_edges(truth)
    ego = fit_egomotion(u, v, weight, xs, ys, EgoMotionConfig(), norm_px=norm, edges=wall)
    assert ego.valid
    assert _flow_error(ego.matrix, truth) < 0.1
    for n, valid in ((20, True), (10, False)):
        few = EdgeNormals(wall.flat[:n], wall.ex[:n], wall.ey[:n], wall.normal[:n], wall.weight[:n])
        got = fit_egomotion(u, v, weight, xs, ys, EgoMotionConfig(), norm_px=norm, edges=few)
        assert got.valid is valid
