"""Block-matching optical flow by the paper's "combined method", vectorised over all blocks.

The frame is cut into non-overlapping n x n blocks that cover it (the last row and column of
blocks are padded by edge replication and weigh by the fraction of real pixels they hold). For
each block the vector minimises the SAD between the block in the current frame and the displaced
block in the previous frame (the paper's eq. 3). The search is hierarchical: an exhaustive search
of a small radius on the coarsest pyramid level, then on every finer level a reduced candidate
set (the parent's vector, the zero vector, the neighbours' vectors, this block's vector in the
last frame, the global-motion prediction) and a local refinement; on the finest level the SAD
minimum is refined to sub-pixel precision. Each block carries a weight from its texture and how
distinct its SAD minimum is, so that flat blocks (open sky) weigh little.

Vectors say how content moved from the previous frame to the current one: a block at ``x`` in
the current frame was at ``x - (u, v)`` in the previous one. Every step is a whole-frame OpenCV
or numpy operation; the only Python loops run over candidates and offsets, never over blocks.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import FlowConfig

F32 = NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class BlockFlow:
    """The flow of one frame pair in working-image pixels (per block)."""

    u: F32  # (rows, cols)
    v: F32
    weight: F32  # [0, 1]
    sad: F32  # mean absolute difference at the chosen vector, grey levels
    block_px: int
    shape: tuple[int, int]  # working image (H, W)

    @property
    def vectors(self) -> F32:
        """(rows, cols, 2) as (u, v)."""
        return np.stack([self.u, self.v], axis=-1)


def grid_shape(height: int, width: int, block_px: int) -> tuple[int, int]:
    """Rows and columns of blocks that cover a height x width image."""
    return -(-height // block_px), -(-width // block_px)


def block_centers(height: int, width: int, block_px: int) -> tuple[F32, F32]:
    """Centres (x of each column, y of each row) of the covering blocks, clipped blocks included."""
    rows, cols = grid_shape(height, width, block_px)
    xs = np.minimum(np.arange(cols) * block_px + block_px / 2.0, (np.arange(cols) * block_px
                    + width) / 2.0)
    ys = np.minimum(np.arange(rows) * block_px + block_px / 2.0, (np.arange(rows) * block_px
                    + height) / 2.0)
    return xs.astype(np.float32) - 0.5, ys.astype(np.float32) - 0.5


class _Level:
    """One pyramid level: padded current and previous images and the grids the search needs."""

    def __init__(self, cur: F32, prev: F32, n: int, margin: int) -> None:
        h, w = cur.shape
        self.n = n
        self.rows, self.cols = grid_shape(h, w, n)
        hp, wp = self.rows * n, self.cols * n
        self.margin = margin
        self.cur = cv2.copyMakeBorder(cur, 0, hp - h, 0, wp - w, cv2.BORDER_REPLICATE)
        self.prev = cv2.copyMakeBorder(
            prev, margin, margin + hp - h, margin, margin + wp - w, cv2.BORDER_REPLICATE
        )
        self.grid = _grid(hp, wp, margin)
        self._grad: tuple[F32, F32] | None = None

    def gradients(self) -> tuple[F32, F32]:
        """Sobel gradients of the current image (grey levels per pixel), computed once."""
        if self._grad is None:
            gx = cv2.Sobel(self.cur, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
            gy = cv2.Sobel(self.cur, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
            self._grad = (gx, gy)
        return self._grad

    def block_mean(self, image: F32) -> F32:
        return np.asarray(
            cv2.resize(image, (self.cols, self.rows), interpolation=cv2.INTER_AREA),
            dtype=np.float32,
        )

    def sad_shift(self, dx: int, dy: int) -> F32:
        """Mean absolute difference of every block for one global integer shift."""
        m = self.margin
        hp, wp = self.cur.shape
        prev = self.prev[m - dy : m - dy + hp, m - dx : m - dx + wp]
        return self.block_mean(cv2.absdiff(self.cur, prev))

    def source_map(self, vec: NDArray[np.int32]) -> F32:
        """Per-pixel (x, y) in the padded previous image where each block's vector points."""
        hp, wp = self.cur.shape
        per_pixel = cv2.resize(vec.astype(np.float32), (wp, hp), interpolation=cv2.INTER_NEAREST)
        return np.asarray(cv2.subtract(self.grid, per_pixel), dtype=np.float32)

    def warp(self, source: F32) -> F32:
        return np.asarray(cv2.remap(self.prev, source, None, cv2.INTER_NEAREST), np.float32)

    def sad_fields(self, fields: list[NDArray[np.int32]]) -> list[F32]:
        """SAD of every block at its vector, for each of several (rows, cols, 2) vector fields.

        Two ways to the same numbers, whichever is cheaper: one whole-frame shift per distinct
        vector in all the fields (a pan has few), or one per-block gather (remap) per field
        (a zoom has many distinct vectors).
        """
        stacked = np.stack(fields)  # (m, rows, cols, 2)
        span = 2 * self.margin + 1
        codes = (stacked[..., 1] + self.margin) * span + (stacked[..., 0] + self.margin)
        present = np.flatnonzero(np.bincount(codes.ravel(), minlength=span * span))
        if len(present) * _SHIFT_COST <= len(fields) * _GATHER_COST:
            index = np.zeros(span * span, np.intp)
            index[present] = np.arange(len(present))
            sads = np.empty((len(present), self.rows * self.cols), np.float32)
            for k, code in enumerate(present.tolist()):
                dy, dx = divmod(code, span)
                sads[k] = self.sad_shift(dx - self.margin, dy - self.margin).ravel()
            cells = np.arange(self.rows * self.cols)
            picked = sads[index[codes.reshape(len(fields), -1)], cells[None, :]]
            return list(picked.reshape(len(fields), self.rows, self.cols))
        return [self.sad_map(self.source_map(f)) for f in fields]

    def sad_map(self, source: F32, dx: int = 0, dy: int = 0) -> F32:
        """Mean absolute difference of every block at its vector plus (dx, dy)."""
        if dx or dy:
            source = cv2.subtract(source, (float(dx), float(dy), 0.0, 0.0))
        return self.block_mean(cv2.absdiff(self.cur, self.warp(source)))


@functools.lru_cache(maxsize=16)
def _grid(height: int, width: int, margin: int) -> F32:
    """(H, W, 2) pixel coordinates in the padded previous image (a memo: shapes repeat)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    grid = np.dstack([xs + margin, ys + margin])
    grid.flags.writeable = False
    return grid


def _clamp(vec: NDArray[np.int32], limit: int) -> NDArray[np.int32]:
    return np.clip(vec, -limit, limit).astype(np.int32)


def _resample_grid(field: F32, rows: int, cols: int) -> F32:
    """Nearest-block resampling of a (r, c, 2) per-block field onto a rows x cols grid."""
    r_idx = np.minimum((np.arange(rows) * field.shape[0]) // rows, field.shape[0] - 1)
    c_idx = np.minimum((np.arange(cols) * field.shape[1]) // cols, field.shape[1] - 1)
    return field[r_idx[:, None], c_idx[None, :]]


def _odd_neighbour(vec: NDArray[np.int32]) -> NDArray[np.int32]:
    """Per block, the 4-neighbour vector most different from its own (itself in a smooth field).

    One candidate field instead of four: inside a smooth field the neighbours repeat the
    block's own vector and cost nothing to skip; at a motion boundary the odd one out is the
    one worth trying.
    """
    best = vec.copy()
    best_d = np.zeros(vec.shape[:2], np.int32)
    for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
        nb = np.roll(vec, shift, axis=axis)
        edge = 0 if shift == 1 else -1
        if axis == 0:
            nb[edge] = vec[edge]
        else:
            nb[:, edge] = vec[:, edge]
        d = np.abs(nb - vec).sum(axis=-1)
        more = d > best_d
        best_d[more] = d[more]
        best[more] = nb[more]
    return best


_DIAMOND = ((1, 0), (-1, 0), (0, 1), (0, -1))
# Relative cost of one whole-frame shift (absdiff + block mean) against one per-block gather
# (map + remap + absdiff + block mean), measured with OpenCV on one core.
_SHIFT_COST = 1.0
_GATHER_COST = 4.0


def _subpixel(minus: F32, centre: F32, plus: F32, method: str) -> F32:
    """Offset of the true minimum from the centre sample, in [-0.5, 0.5]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if method == "parabola":
            den = minus - 2.0 * centre + plus
            off = np.where(den > 1e-6, 0.5 * (minus - plus) / den, 0.0)
        else:  # equiangular: SAD is V-shaped around a sharp minimum
            den = 2.0 * np.maximum(minus - centre, plus - centre)
            off = np.where(den > 1e-6, (minus - plus) / den, 0.0)
    return np.clip(off, -0.5, 0.5).astype(np.float32)


def _exhaustive(lv: _Level, radius: int) -> tuple[NDArray[np.int32], F32]:
    """Best integer vector of every block within ``radius``, one whole-frame shift at a time."""
    best_vec = np.zeros((lv.rows, lv.cols, 2), np.int32)
    best_sad = np.full((lv.rows, lv.cols), np.inf, np.float32)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            sad = lv.sad_shift(dx, dy)
            better = sad < best_sad
            best_sad[better] = sad[better]
            best_vec[better] = (dx, dy)
    return best_vec, best_sad


@dataclass(frozen=True, slots=True)
class _Tensor:
    """Per-block structure tensor of the current image (mean of grad grad^T)."""

    sxx: F32
    sxy: F32
    syy: F32

    @property
    def lambda_min(self) -> F32:
        """Smaller eigenvalue: large only where the block has texture in two directions.

        An edge or a corrugated wall has a large gradient but a small lambda_min: its motion
        along itself is undetermined (the aperture problem), so it must not weigh much.
        """
        half_tr = 0.5 * (self.sxx + self.syy)
        disc = np.sqrt(np.maximum(0.25 * (self.sxx - self.syy) ** 2 + self.sxy**2, 0.0))
        return np.maximum(half_tr - disc, 0.0).astype(np.float32)


def _tensor(lv: _Level) -> _Tensor:
    gx, gy = lv.gradients()
    return _Tensor(
        lv.block_mean(cv2.multiply(gx, gx)),
        lv.block_mean(cv2.multiply(gx, gy)),
        lv.block_mean(cv2.multiply(gy, gy)),
    )


def _gradient_step(
    lv: _Level, vec: NDArray[np.int32], warped: F32, t: _Tensor
) -> tuple[F32, F32]:
    """Sub-pixel offset of every block from its integer SAD minimum: one Lucas-Kanade step.

    The remaining difference between the block and its integer match, explained through the
    block's structure tensor; more precise than a parabola through three SAD samples, which
    assumes a shape the SAD surface of a real block rarely has.
    """
    gx, gy = lv.gradients()
    dt = cv2.subtract(lv.cur, warped)
    sxt = lv.block_mean(cv2.multiply(gx, dt))
    syt = lv.block_mean(cv2.multiply(gy, dt))
    det = t.sxx * t.syy - t.sxy * t.sxy
    ok = det > 1e-6
    safe = np.where(ok, det, 1.0)
    # cur - warped = -grad . delta  =>  delta = -A^-1 b
    du = np.clip(np.where(ok, -(t.syy * sxt - t.sxy * syt) / safe, 0.0), -1.0, 1.0)
    dv = np.clip(np.where(ok, -(t.sxx * syt - t.sxy * sxt) / safe, 0.0), -1.0, 1.0)
    return (vec[..., 0] + du).astype(np.float32), (vec[..., 1] + dv).astype(np.float32)


def block_flow(
    prev: F32,
    cur: F32,
    cfg: FlowConfig,
    *,
    prior: F32 | None = None,
    predicted: F32 | None = None,
) -> BlockFlow:
    """Flow of ``cur`` against ``prev`` (same-shape float32 working images).

    ``prior`` is last frame's (rows, cols, 2) result and ``predicted`` the global-motion
    prediction for this frame, both in working pixels; either may be None (first frame,
    no valid ego-motion). Raises ValueError for mismatched or too-small images.
    """
    if prev.shape != cur.shape:
        raise ValueError(f"block_flow: previous frame {prev.shape} and current {cur.shape} differ")
    n = cfg.block_px
    h, w = cur.shape
    if h < n or w < n:
        raise ValueError(f"block_flow: image {w}x{h} is smaller than one {n}x{n} block")
    levels = max(1, min(cfg.levels, int(np.log2(min(h, w) / (2 * n))) + 1))
    pyr_cur, pyr_prev = [cur], [prev]
    for _ in range(levels - 1):
        pyr_cur.append(cv2.pyrDown(pyr_cur[-1]))
        pyr_prev.append(cv2.pyrDown(pyr_prev[-1]))

    vec = np.zeros((0, 0, 2), np.int32)
    for level in range(levels - 1, -1, -1):
        scale = 2**level
        limit = max(2, cfg.max_flow_px // scale)
        lv = _Level(pyr_cur[level], pyr_prev[level], n, limit + 2)
        candidates = [
            _clamp(np.rint(_resample_grid(f, lv.rows, lv.cols) / scale).astype(np.int32), limit)
            for f in (prior, predicted)
            if f is not None and level in (0, levels - 1)
        ]
        if level == levels - 1:
            best_vec, best_sad = _exhaustive(lv, min(cfg.coarse_radius_px, limit))
            fields = [best_vec]
        else:
            parent = _resample_grid(vec.astype(np.float32), lv.rows, lv.cols)
            best_vec = _clamp(2 * parent.astype(np.int32), limit)
            # Boundaries are found on the coarser levels, where they cost a quarter; the zero
            # vector matters most on the finest level (a target the camera follows).
            candidates.append(_odd_neighbour(best_vec) if level > 0 else np.zeros_like(best_vec))
            fields = []
        for cand in [best_vec, *candidates]:
            if not any(np.array_equal(cand, t) for t in fields):
                fields.append(cand)
        if len(fields) > (1 if level == levels - 1 else 0):
            first = 1 if level == levels - 1 else 0
            sads = lv.sad_fields(fields[first:])
            if first == 0:
                best_vec, best_sad = fields[0].copy(), sads[0]
            for cand, sad in zip(fields[first:], sads, strict=True):
                better = sad < best_sad
                best_sad[better] = sad[better]
                best_vec[better] = cand[better]
        # Local refinement: a small diamond around the best vector, stepping to the lowest SAD.
        side: list[F32] = []
        for _ in range(cfg.refine_iterations if level == 0 else 1):
            side = lv.sad_fields([best_vec + np.int32(d) for d in _DIAMOND])
            stack = np.stack([best_sad, *side])
            arg = stack.argmin(axis=0)
            if not arg.any():
                break
            steps = np.array([(0, 0), *_DIAMOND], np.int32)[arg]
            best_vec = _clamp(best_vec + steps, limit)
            best_sad = stack.min(axis=0)
            side = []
        vec = best_vec
    return _finish(lv, vec, best_sad, side, cfg, (h, w))


def _coverage(shape: tuple[int, int], n: int, u: F32, v: F32) -> F32:
    """Fraction of each block whose pixels, and whose match in the previous frame, are real.

    Edge replication pads the last blocks and whatever a vector fetches from outside the
    previous frame; neither is evidence of motion (content entering the view is not an object).
    """
    h, w = shape
    rows, cols = u.shape
    x0 = (np.arange(cols) * n)[None, :].astype(np.float32)
    y0 = (np.arange(rows) * n)[:, None].astype(np.float32)
    x1 = np.minimum(x0 + n, w)
    y1 = np.minimum(y0 + n, h)
    sx0, sx1 = np.maximum(x0 - u, 0.0), np.minimum(x1 - u, w)
    sy0, sy1 = np.maximum(y0 - v, 0.0), np.minimum(y1 - v, h)
    inside = np.clip(sx1 - sx0, 0.0, None) * np.clip(sy1 - sy0, 0.0, None)
    return (inside / float(n * n)).astype(np.float32)


def _finish(
    lv: _Level,
    vec: NDArray[np.int32],
    centre: F32,
    side: list[F32],
    cfg: FlowConfig,
    shape: tuple[int, int],
) -> BlockFlow:
    """Sub-pixel vectors and weights on the finest level."""
    if not side and cfg.subpixel in ("parabola", "equiangular"):
        # The last refinement step moved: the fit needs the diamond around the final vector.
        side = lv.sad_fields([vec + np.int32(d) for d in _DIAMOND])
    elif not side:
        # The gradient step needs no diamond; a block that was still moving weighs half.
        side = [centre + cfg.distinct_floor] * 4
    plus_u, minus_u, plus_v, minus_v = side
    lowest_side = np.minimum(np.minimum(plus_u, minus_u), np.minimum(plus_v, minus_v))
    centred = centre <= lowest_side
    u = vec[..., 0].astype(np.float32)
    v = vec[..., 1].astype(np.float32)
    tensor = _tensor(lv)
    if cfg.subpixel == "gradient":
        u, v = _gradient_step(lv, vec, lv.warp(lv.source_map(vec)), tensor)
    elif cfg.subpixel != "none":
        u = u + np.where(centred, _subpixel(minus_u, centre, plus_u, cfg.subpixel), 0.0)
        v = v + np.where(centred, _subpixel(minus_v, centre, plus_v, cfg.subpixel), 0.0)

    # Distinctness: how much the SAD rises around the minimum in the least-rising direction
    # (an edge only rises across itself: the aperture problem shows up as a small rise).
    rise = np.maximum(lowest_side - centre, 0.0)
    lam = tensor.lambda_min
    w_tex = lam / (lam + cfg.texture_floor**2)
    w_dist = rise / (rise + cfg.distinct_floor)
    h, w = shape
    n = lv.n
    weight = w_tex * w_dist * _coverage(shape, n, u, v) * np.where(centred, 1.0, 0.5)
    return BlockFlow(
        u=np.asarray(u, np.float32),
        v=np.asarray(v, np.float32),
        weight=np.asarray(weight, np.float32),
        sad=np.asarray(centre, np.float32),
        block_px=n,
        shape=shape,
    )
