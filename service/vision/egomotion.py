"""The camera's own motion: a robust weighted fit of a parametric model to the block flow field.

The model maps a point of the current frame to where it was in the previous one. The fit starts
from the best of a few hypotheses (last frame's motion, the median translation and a handful of
three-block affine samples, scored by how many blocks agree: the count, not the weight, so that
one heavily textured object cannot outvote a faint background; and at most an even share of
them in each cell of a 4 x 4 grid over the frame, so that a compact group, a large target the
camera follows, cannot outvote a background spread over it), then refines by iteratively
reweighted least squares with a Huber weight on each block's residual, a cut-off for outliers
(the objects we look for, parallax, mismatches) and the block's own weight; blocks whose
texture is an edge (too weak to trust in two directions) add what their flow fixes, the part
across the edge. A pure rotation, a zoom about the focus of expansion, a pan and the flow of a
planar ground under forward flight are all exactly a homography; where the agreeing blocks
cover too little of the frame to fix a homography (a strip of ground under open sky) the fit
falls back to an affine map, a similarity or a translation rather than extrapolate a
perspective it cannot see. On feature-poor frames the fit says so (``valid`` False) instead of
inventing motion.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import EgoMotionConfig
from service.messages import EgoMotion
from service.vision import kernels
from service.vision.blockflow import EdgeNormals
from service.vision.numeric import inverse, median

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
# A pinhole camera's (fx, fy, cx, cy), input-frame pixels.
Pinhole = tuple[float, float, float, float]

IDENTITY = np.eye(3)
_MIN_BLOCKS = 8  # agreeing blocks below which no model is determined with any margin
_MAX_FIT_BLOCKS = 400  # a regular subsample keeps the spatial spread; 8 parameters need no more
_MAX_SCORE_BLOCKS = 128  # the hypotheses are scored on a coarser subsample
_HYPOTHESES = 24  # three-block affine samples tried
_SCORE_CELLS = 4  # the hypotheses' score counts blocks in each of 4 x 4 cells up to a share
_CONVERGED = 5e-5  # normalised units (~0.02 px): IRLS stops once a step moves no residual more
_SEED = 20240611  # fixed: the fit is a pure function of its input
# Spread (std of the agreeing blocks' positions along their narrower principal axis, in units
# of half the frame diagonal) below which a model's extra parameters are not determined.
_SPREAD_HOMOGRAPHY = 0.1
_SPREAD_AFFINE = 0.08
_SPREAD_SIMILARITY = 0.02
_GROUP_GAP = 2  # blocks: agreeing blocks this close belong to one spatial group
_GROUP_FRACTION = 0.3  # of the agreeing blocks: a group this small may be an object
# A rotation is taken with a residual (rms, where both models agree) up to this much larger
# than the model it replaces, plus a little (the block flow's own noise).
_ROTATION_RMS_RATIO = 1.2
_ROTATION_RMS_SLACK_PX = 0.05
_EDGE_SUPPORT = 0.5  # of a block: what an edge counts towards the support (one component of two)
_PARAMS = {"translation": 2, "similarity": 4, "affine": 6, "homography": 8}


def no_motion(model: str = "none") -> EgoMotion:
    """Identity, not valid: what the perceiver reports when it has no flow to fit."""
    return EgoMotion(
        model=model, matrix=IDENTITY.copy(), valid=False, support=0.0, rms_residual_px=0.0
    )


def predict(matrix: F64, xs: NDArray[np.floating], ys: NDArray[np.floating]) -> tuple[F64, F64]:
    """Flow (u, v) the model predicts at current-frame points: x - model(x). ``xs`` and
    ``ys`` broadcast against each other (a row of x and a column of y: the grid)."""
    x = np.asarray(xs, np.float64)
    y = np.asarray(ys, np.float64)
    m = np.ascontiguousarray(matrix, np.float64)
    if x.ndim == 2 and y.ndim == 2 and x.shape[0] == 1 and y.shape[1] == 1:  # the grid
        return kernels.model_flow_grid(m, np.ravel(x), np.ravel(y))
    if x.shape != y.shape:
        x, y = np.broadcast_arrays(x, y)
    u, v = kernels.model_flow(m, np.ravel(x), np.ravel(y))
    return u.reshape(x.shape), v.reshape(x.shape)


def _hypotheses(nx: F64, ny: F64, npx: F64, npy: F64, prior: F64 | None) -> F64:
    """(k, 3, 3) candidate models: the prior, the median translation, three-block affines
    (those of the fixed samples that are not near-collinear)."""
    out = [IDENTITY.copy()]
    if prior is not None:
        out.append(prior)
    shift = IDENTITY.copy()
    shift[0, 2], shift[1, 2] = median(npx - nx), median(npy - ny)  # the median translation
    out.append(shift)
    c = np.ascontiguousarray
    affines = kernels.three_point_affines(c(nx), c(ny), c(npx), c(npy), _picks(len(nx)), 1e-4)
    return np.concatenate([np.stack(out), affines])


def _spread_score(agree: NDArray[np.bool_], flat: NDArray[np.intp], grid: tuple[int, int]) -> F64:
    """Per hypothesis, the blocks that agree with it (``agree``: hypotheses x blocks, at flat
    grid indices ``flat``), counting at most an even share of them in each cell of a coarse
    grid over the frame: a compact group (a large target the camera follows, over a sky with a
    few faint wisps) cannot outvote a background spread over the frame. Ties go to the plain
    count."""
    rows, cols = grid
    return kernels.spread_score(
        np.ascontiguousarray(agree), np.ascontiguousarray(flat, np.intp), rows, cols, _SCORE_CELLS
    )


@functools.lru_cache(maxsize=_MAX_SCORE_BLOCKS + 1)
def _picks(n: int) -> NDArray[np.intp]:
    """(``_HYPOTHESES``, 3) indices of the three-block samples among ``n`` blocks: the same for
    the same ``n`` (fixed seed), drawn once (read-only)."""
    picks = np.random.default_rng(_SEED).integers(0, n, size=(_HYPOTHESES, 3))
    picks.flags.writeable = False
    return picks


def _residuals(hs: F64, nx: F64, ny: F64, npx: F64, npy: F64) -> F64:
    """(k, n) residual distance of every block under each of k models."""
    c = np.ascontiguousarray
    return kernels.model_residuals(c(hs), c(nx), c(ny), c(npx), c(npy))


def _edge_rows(
    edges: EdgeNormals | None, gx: F64, gy: F64, centre: tuple[float, float], norm_px: float
) -> F64:
    """(m, 6) rows x, y, ex, ey, e . x_prev, weight of the edges in normalised coordinates
    (at most ``_MAX_FIT_BLOCKS``, evenly thinned)."""
    if edges is None or edges.flat.size == 0:
        return np.zeros((0, 6), np.float64)
    c = np.ascontiguousarray
    return kernels.edge_rows(
        c(edges.flat, np.intp), c(edges.ex, np.float32), c(edges.ey, np.float32),
        c(edges.normal, np.float32), c(edges.weight, np.float32), gx, gy, centre, norm_px,
        _MAX_FIT_BLOCKS,
    )  # fmt: skip


@functools.lru_cache(maxsize=8)
def _grid(xs: bytes, ys: bytes) -> tuple[F64, F64, float, float]:
    """The block centres row by row (x, y: float64) of the grid of columns at ``xs`` and rows
    at ``ys`` (float64 bytes), and their mean (a memo: the grid repeats; read-only)."""
    x, y = np.frombuffer(xs, np.float64), np.frombuffer(ys, np.float64)
    gx = np.tile(x, len(y))
    gy = np.repeat(y, len(x))
    gx.flags.writeable = gy.flags.writeable = False
    return gx, gy, float(gx.mean()), float(gy.mean())


class _Fit:
    """IRLS of the richest model the agreeing blocks determine (normalised coordinates)."""

    def __init__(
        self,
        nx: F64,
        ny: F64,
        npx: F64,
        npy: F64,
        w0: F64,
        *,
        cfg: EgoMotionConfig,
        norm_px: float,
        edges: F64,
    ) -> None:
        self.nx, self.ny, self.npx, self.npy, self.w0 = nx, ny, npx, npy, w0
        self.edges = edges
        self.cfg = cfg
        self.huber = cfg.huber_px / norm_px
        self.cut = 2.0 * cfg.inlier_px / norm_px
        self.inlier_n = cfg.inlier_px / norm_px

    def refine(self, start: F64, inlier: NDArray[np.bool_]) -> tuple[F64, F64, str]:
        """(matrix, residual of every block, model) from ``start`` fitted to ``inlier``."""
        nx, ny, npx, npy = self.nx, self.ny, self.npx, self.npy
        n_in = int(inlier.sum())
        model = _model_for(kernels.narrow_spread(nx, ny, inlier), n_in, self.cfg.model)
        start = np.ascontiguousarray(start, np.float64)
        edge_in = np.abs(kernels.edge_residuals(start, self.edges)) <= self.inlier_n
        h_norm, resid, _ = kernels.fit_model(
            nx, ny, npx, npy, self.w0, inlier, start,
            _PARAMS[model], self.cfg.iterations, self.huber, self.cut, _CONVERGED,
            self.edges, edge_in,
        )  # fmt: skip
        return h_norm, resid, model


def rotation_matrix(omega: F64, camera: Pinhole) -> F64:
    """The homography ``K R K^-1`` of a pure camera rotation ``omega`` (rad, Rodrigues vector
    in camera axes: x right, y down, z along the optical axis) that maps a current-frame pixel
    to where the same distant point was in the previous frame."""
    fx, fy, cx, cy = camera
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    rot, _ = cv2.Rodrigues(np.asarray(omega, np.float64).reshape(3, 1))
    h = k @ rot @ inverse(k)
    return np.asarray(h / h[2, 2], np.float64)


def _fit_rotation(  # noqa: PLR0917 - the blocks' arrays, as _Fit has them
    gx: F64,
    gy: F64,
    fu: F64,
    fv: F64,
    w0: F64,
    inlier: NDArray[np.bool_],
    camera: Pinhole,
    cfg: EgoMotionConfig,
) -> tuple[F64, F64]:
    """(matrix, residual of every block in px) of the pure rotation that best explains the
    flow of the ``inlier`` blocks: Gauss-Newton with the small-angle Jacobian, Huber weights."""
    fx, fy, cx, cy = camera
    xn, yn = (gx - cx) / fx, (gy - cy) / fy
    # The small-angle flow (x - x_prev, px) of a rotation (wx, wy, wz): linear in it.
    ju = fx * np.stack([xn * yn, -(1.0 + xn * xn), yn], axis=1)
    jv = fy * np.stack([1.0 + yn * yn, -xn * yn, -xn], axis=1)
    omega = np.zeros(3)
    w = w0 * inlier
    matrix = IDENTITY.copy()
    pu, pv = np.zeros_like(fu), np.zeros_like(fv)  # what the identity predicts
    resid = np.hypot(fu, fv)
    for _ in range(cfg.iterations):
        ru, rv = fu - pu, fv - pv
        a = (ju * w[:, None]).T @ ju + (jv * w[:, None]).T @ jv
        if abs(np.linalg.det(a)) < 1e-12:
            break
        omega = omega + np.linalg.solve(a, (ju * w[:, None]).T @ ru + (jv * w[:, None]).T @ rv)
        matrix = rotation_matrix(omega, camera)
        pu, pv = predict(matrix, gx, gy)
        resid = np.hypot(fu - pu, fv - pv)
        huber = np.minimum(1.0, cfg.huber_px / np.maximum(resid, 1e-12))
        w = w0 * huber * ((resid <= 2.0 * cfg.inlier_px) & inlier)
    return matrix, resid


def _rms(values: F64) -> float:
    return float(np.sqrt(np.mean(values * values))) if values.size else 0.0


def _small_groups(
    r: NDArray[np.intp], c: NDArray[np.intp], inlier: NDArray[np.bool_], grid: tuple[int, int]
) -> NDArray[np.intp] | None:
    """Per block, the number (1, 2, ...) of the small spatial group of agreeing blocks it
    belongs to, 0 for the main group and the rest; None when the agreeing blocks form one."""
    mask = np.zeros(grid, np.uint8)
    mask[r[inlier], c[inlier]] = 1
    joined = cv2.dilate(mask, np.ones((2 * _GROUP_GAP + 1, 2 * _GROUP_GAP + 1), np.uint8))
    count, labels = cv2.connectedComponents(joined, connectivity=8)
    if count <= 2:
        return None
    lab = np.where(inlier, labels[r, c], 0)
    sizes = np.bincount(lab[inlier], minlength=count)
    small = (sizes > 0) & (sizes <= _GROUP_FRACTION * int(inlier.sum()))
    small[np.argmax(sizes)] = False
    small[0] = False
    if not small.any():
        return None
    renumber = np.zeros(count, np.intp)
    renumber[small] = np.arange(1, int(small.sum()) + 1)
    return np.asarray(renumber[lab], np.intp)


def _model_for(spread: float, n: int, wanted: str) -> str:
    """The richest model the agreeing blocks determine, up to the configured one."""
    if wanted == "homography" and spread >= _SPREAD_HOMOGRAPHY and n >= 3 * _MIN_BLOCKS:
        return "homography"
    if spread >= _SPREAD_AFFINE and n >= 2 * _MIN_BLOCKS:
        return "affine"
    if spread >= _SPREAD_SIMILARITY:
        return "similarity"
    return "translation"


def fit_egomotion(  # noqa: PLR0917 - a flow field's arrays and grid, in FlowField's order
    u: F32,
    v: F32,
    weight: F32,
    xs: F32,
    ys: F32,
    cfg: EgoMotionConfig,
    *,
    norm_px: float,
    prior: F64 | None = None,
    camera: Pinhole | None = None,
    edges: EdgeNormals | None = None,
) -> EgoMotion:
    """Fit the configured model to per-block flow (input-frame px) at block centres ``xs, ys``.

    ``norm_px`` (e.g. half the frame diagonal) scales coordinates to about [-1, 1] so the normal
    equations stay well conditioned. ``prior`` (last frame's matrix, input-frame pixels) is one
    more starting hypothesis: the camera's motion changes little from frame to frame. With
    the ``camera``'s intrinsics, where the agreeing blocks are too compact to fix a homography
    (a few clouds in one corner of the sky), a pure rotation of the camera (three parameters:
    a homography that stays right far from the blocks it was fitted to, where an affine map
    bends away) is taken when at least as many blocks agree with it, about as closely. The
    result's matrix is in input-frame pixels; ``valid`` is False (and the matrix the identity)
    when too few blocks agree on one motion or they cover too small a part of the frame.

    ``edges`` (their normal flow in input-frame px): blocks too weak to trust whose texture is
    an edge join the fit (with ``cfg.edges``) by their flow across the edge, those that agree
    with the start and then as the IRLS weighs them, and their weight counts in the fraction
    that agrees. A camera that follows a helicopter past a corrugated wall under blank sky has
    few trusted blocks but the helicopter's and a few at the wall's corners; the wall's
    stripes say how the camera moves across them.
    """
    gx, gy, cx, cy = _grid(
        np.asarray(xs, np.float64).tobytes(), np.asarray(ys, np.float64).tobytes()
    )
    c = np.ascontiguousarray
    n_blocks = max(u.size, 1)
    # The trusted blocks (weight, finite flow), thinned evenly to _MAX_FIT_BLOCKS.
    idx, nx, ny, npx, npy, w0, n_good = kernels.fit_blocks(
        c(u, np.float32), c(v, np.float32), c(weight, np.float32), gx, gy, (cx, cy),
        norm_px, cfg.min_weight, _MAX_FIT_BLOCKS,
    )  # fmt: skip
    # An edge fixes one component of the motion where a block fixes two: it counts half
    # towards the support (the blocks of the field that agree).
    n_edges = edges.flat.size if edges is not None and cfg.edges else 0
    if n_good < _MIN_BLOCKS or n_good + _EDGE_SUPPORT * n_edges < cfg.min_support * n_blocks:
        return EgoMotion(cfg.model, IDENTITY.copy(), False, 0.0, 0.0)
    fw = weight.ravel().astype(np.float64)
    total_w = float(fw[np.isfinite(fw)].sum())
    t = np.array([[1 / norm_px, 0, -cx / norm_px], [0, 1 / norm_px, -cy / norm_px], [0, 0, 1]])
    t_inv = inverse(t)
    inlier_n = cfg.inlier_px / norm_px
    prior_n = t @ prior @ t_inv if prior is not None else None
    erows = _edge_rows(edges if cfg.edges else None, gx, gy, (cx, cy), norm_px)

    # Start: the hypothesis most blocks agree with (count, not weight; see the docstring),
    # spread over the frame.
    sub = slice(None, None, -(-len(nx) // _MAX_SCORE_BLOCKS))
    hyps = _hypotheses(nx[sub], ny[sub], npx[sub], npy[sub], prior_n)
    agree = _residuals(hyps, nx[sub], ny[sub], npx[sub], npy[sub]) <= inlier_n
    best = int(np.argmax(_spread_score(agree, idx[sub], u.shape)))
    inlier = _residuals(hyps[best][None], nx, ny, npx, npy)[0] <= inlier_n
    if inlier.sum() < _MIN_BLOCKS:
        return EgoMotion(cfg.model, IDENTITY.copy(), False, 0.0, 0.0)

    fit = _Fit(nx, ny, npx, npy, w0, cfg=cfg, norm_px=norm_px, edges=erows)
    h_norm, resid, model = fit.refine(hyps[best], inlier)
    # A richer model may now be determined (the start was an affine through three blocks).
    if (resid <= inlier_n).sum() > 1.1 * inlier.sum():
        h_norm, resid, model = fit.refine(h_norm, resid <= inlier_n)
    inlier = resid <= inlier_n
    # A compact group of agreeing blocks far from the rest may agree only because a flexible
    # model bends to it (a target the camera follows, over a strip of ground): if the motion
    # of the rest does not predict it, it is an object, not background.
    rows, cols = u.shape
    groups = _small_groups(idx // cols, idx % cols, inlier, (rows, cols))
    if groups is not None:
        rest = inlier & (groups == 0)
        if rest.sum() >= _MIN_BLOCKS:
            h_rest, resid_rest, _ = fit.refine(h_norm, rest)
            out = np.zeros_like(inlier)
            for k in range(1, int(groups.max()) + 1):
                member = groups == k
                if member.any() and median(resid_rest[member]) > 0.5 * inlier_n:
                    out |= member
            if out.any():
                h_norm, resid, model = fit.refine(h_rest, inlier & ~out)
                resid = np.where(out, np.maximum(resid, 2.0 * inlier_n), resid)
    inlier = resid <= inlier_n
    n_in = int(inlier.sum())
    matrix = t_inv @ h_norm @ t
    matrix /= matrix[2, 2]
    if camera is not None and cfg.rotation and model != "homography" and n_in >= _MIN_BLOCKS:
        rot, resid_px = _fit_rotation(
            gx[idx], gy[idx], u.ravel()[idx].astype(np.float64), v.ravel()[idx].astype(np.float64),
            w0, inlier, camera, cfg,
        )  # fmt: skip
        agree_rot = resid_px <= cfg.inlier_px
        both = inlier & agree_rot
        agrees = int(agree_rot.sum()) >= n_in and both.any()
        # As many blocks agree and the fit is about as close where both agree: with half the
        # parameters, the rotation is the better bet away from the blocks (a zoom it cannot
        # explain, over a patch of ground, shows in the residual well before the count).
        if (
            agrees
            and _rms(resid_px[both])
            <= _ROTATION_RMS_RATIO * _rms(resid[both] * norm_px) + _ROTATION_RMS_SLACK_PX
            and np.isfinite(rot).all()
        ):
            matrix, resid, model = rot, resid_px / norm_px, "rotation"
            inlier = resid <= inlier_n
            n_in = int(inlier.sum())
    in_w = float((w0 * inlier).sum())
    fraction = in_w / max(float(w0.sum()), 1e-12)
    agreeing = n_in * (n_good / len(idx))  # subsampling thins evenly: the whole field's
    if erows.shape[0]:
        h_final = t @ matrix @ t_inv
        e_in = np.abs(kernels.edge_residuals(h_final / h_final[2, 2], erows)) <= inlier_n
        we = erows[:, 5]
        fraction = (in_w + float((we * e_in).sum())) / max(float(w0.sum() + we.sum()), 1e-12)
        agreeing += _EDGE_SUPPORT * int(e_in.sum()) * n_edges / erows.shape[0]
    wts = w0 * inlier + 1e-12  # np.average's arithmetic, without its checks
    rms = float(np.sqrt((resid**2 * wts).sum() / wts.sum())) * norm_px
    # Subsampling thins the blocks evenly: scale the kept weight back to the whole field.
    support = min(in_w * (n_good / len(idx)) / max(total_w, 1e-12), 1.0)
    valid = (
        n_in >= _MIN_BLOCKS
        and agreeing >= cfg.min_support * n_blocks
        and fraction >= cfg.min_inlier_fraction
        and np.isfinite(matrix).all()
    )
    if not valid:
        return EgoMotion(cfg.model, IDENTITY.copy(), False, support, rms)
    return EgoMotion(model, np.asarray(matrix, np.float64), True, support, rms)
