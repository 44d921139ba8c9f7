"""The camera's own motion: a robust weighted least-squares fit to the block flow field.

The model maps a point of the current frame to where it was in the previous one: an affine map
(6 parameters) or a homography (8), fitted by iteratively reweighted least squares with a Huber
weight on each block's residual and the block's own weight. A pure rotation, a zoom about the
focus of expansion, a pan and the flow of a planar ground under forward flight are all exactly a
homography. On feature-poor frames (open sky) the blocks weigh little almost everywhere: then
the fit says so (``valid`` False) instead of inventing motion.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from service.config import EgoMotionConfig
from service.messages import EgoMotion

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

IDENTITY = np.eye(3)
_MIN_BLOCKS = 6  # below this many trustworthy blocks no model is determined with any margin
_MAX_FIT_BLOCKS = 400


def no_motion(model: str = "none") -> EgoMotion:
    return EgoMotion(model=model, matrix=IDENTITY.copy(), valid=False, support=0.0,
                     rms_residual_px=0.0)


def predict(matrix: F64, xs: F32, ys: F32) -> tuple[F64, F64]:
    """Flow (u, v) the model predicts at current-frame points: x - model(x)."""
    den = matrix[2, 0] * xs + matrix[2, 1] * ys + matrix[2, 2]
    px = (matrix[0, 0] * xs + matrix[0, 1] * ys + matrix[0, 2]) / den
    py = (matrix[1, 0] * xs + matrix[1, 1] * ys + matrix[1, 2]) / den
    return xs - px, ys - py


def _design(xs: F64, ys: F64, px: F64, py: F64, model: str) -> tuple[F64, F64]:
    """The linear system current -> previous; the homography is linearised as
    px (h7 x + h8 y + 1) = h1 x + h2 y + h3 (and likewise for py)."""
    n = len(xs)
    one, zero = np.ones(n), np.zeros(n)
    if model == "affine":
        rows_x = np.stack([xs, ys, one, zero, zero, zero], axis=1)
        rows_y = np.stack([zero, zero, zero, xs, ys, one], axis=1)
    else:
        rows_x = np.stack([xs, ys, one, zero, zero, zero, -xs * px, -ys * px], axis=1)
        rows_y = np.stack([zero, zero, zero, xs, ys, one, -xs * py, -ys * py], axis=1)
    return np.concatenate([rows_x, rows_y]), np.concatenate([px, py])


def _solve(a: F64, b: F64, w: F64, model: str) -> F64 | None:
    """Weighted least squares by the normal equations (a few hundred rows, 6-8 unknowns);
    None when degenerate."""
    ww = np.concatenate([w, w])[:, None]
    ata = a.T @ (a * ww)
    atb = (a * ww).T @ b
    try:
        params = np.linalg.solve(ata, atb)
    except np.linalg.LinAlgError:
        return None
    if not np.isfinite(params).all():
        return None
    h = np.append(params, 1.0) if model != "affine" else np.append(params, [0.0, 0.0, 1.0])
    return np.asarray(h.reshape(3, 3), dtype=np.float64)


def fit_egomotion(
    u: F32,
    v: F32,
    weight: F32,
    xs: F32,
    ys: F32,
    cfg: EgoMotionConfig,
    *,
    norm_px: float,
) -> EgoMotion:
    """Fit the configured model to per-block flow (input-frame px) at block centres ``xs, ys``.

    ``norm_px`` (e.g. half the frame diagonal) scales coordinates to about [-1, 1] so the normal
    equations stay well conditioned. The result's matrix is in input-frame pixels.
    """
    gx, gy = np.meshgrid(xs.astype(np.float64), ys.astype(np.float64))
    gx, gy = gx.ravel(), gy.ravel()
    fu, fv, fw = u.ravel().astype(np.float64), v.ravel().astype(np.float64), weight.ravel()
    good = (fw >= cfg.min_weight) & np.isfinite(fu) & np.isfinite(fv)
    support = float(good.mean()) if good.size else 0.0
    if good.sum() < _MIN_BLOCKS or support < cfg.min_support:
        return EgoMotion(cfg.model, IDENTITY.copy(), False, support, 0.0)
    idx = np.flatnonzero(good)
    if len(idx) > _MAX_FIT_BLOCKS:
        # A regular subsample keeps the spatial spread; 8 parameters need no more.
        idx = idx[:: -(-len(idx) // _MAX_FIT_BLOCKS)]
    good = np.zeros_like(good)
    good[idx] = True
    cx, cy = gx.mean(), gy.mean()
    t = np.array([[1 / norm_px, 0, -cx / norm_px], [0, 1 / norm_px, -cy / norm_px], [0, 0, 1]])
    nx, ny = (gx[good] - cx) / norm_px, (gy[good] - cy) / norm_px
    npx, npy = nx - fu[good] / norm_px, ny - fv[good] / norm_px
    w0 = fw[good].astype(np.float64)
    w = w0.copy()
    h_norm: F64 | None = None
    huber = cfg.huber_px / norm_px
    resid = np.zeros_like(nx)
    a, b = _design(nx, ny, npx, npy, cfg.model)
    for _ in range(cfg.iterations):
        h_norm = _solve(a, b, w, cfg.model)
        if h_norm is None:
            return EgoMotion(cfg.model, IDENTITY.copy(), False, support, 0.0)
        den = h_norm[2, 0] * nx + h_norm[2, 1] * ny + 1.0
        ex = (h_norm[0, 0] * nx + h_norm[0, 1] * ny + h_norm[0, 2]) / den - npx
        ey = (h_norm[1, 0] * nx + h_norm[1, 1] * ny + h_norm[1, 2]) / den - npy
        resid = np.hypot(ex, ey)
        # Huber: full weight inside the threshold, falling as 1/r outside; outliers (the
        # objects we are looking for, parallax) lose their pull on the fit.
        w = w0 * np.where(resid <= huber, 1.0, huber / np.maximum(resid, 1e-12))
    assert h_norm is not None
    matrix = np.linalg.inv(t) @ h_norm @ t
    matrix /= matrix[2, 2]
    inlier = resid <= 3.0 * huber
    kept = float((w0 * inlier).sum() / max(w0.sum(), 1e-12))
    rms = float(np.sqrt(np.average(resid**2, weights=w0 * inlier + 1e-12))) * norm_px
    valid = kept * support >= cfg.min_support * 0.5 and inlier.sum() >= _MIN_BLOCKS
    return EgoMotion(cfg.model, matrix, bool(valid), support * kept, rms)
