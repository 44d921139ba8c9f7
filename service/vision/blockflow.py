"""Block-matching optical flow by the paper's "combined method", vectorised over all blocks.

The frame is cut into non-overlapping n x n blocks that cover it (the last row and column of
blocks are padded by edge replication and weigh by the fraction of real pixels they hold). For
each block the vector minimises the SAD between the block in the current frame and the displaced
block in the previous frame (the paper's eq. 3). The search is hierarchical: an exhaustive search
of a small radius on the coarsest pyramid level, then on every finer level a reduced candidate
set (the parent's vector, the odd one out of the neighbours' vectors, the zero vector, this
block's vector in the last frame, the global-motion prediction) and a local refinement; each
level passes its vectors down with sub-pixel precision (a parabola through the SAD minimum), so
that the next level starts within a pixel. On the finest level the vector is refined to
sub-pixel precision by Lucas-Kanade steps on the block (or by a fit of the SAD minimum) and
checked against the SAD criterion: a step that raises the block's SAD is not taken.

Each block carries a weight: the smaller eigenvalue of its gradient structure tensor (texture
in two directions; an edge alone does not fix a vector), how distinct its SAD minimum is, and
how much of its match lies inside the previous frame (content that entered the view weighs
nothing). Blocks that weigh little (open sky) take their vector partly from their trusted
neighbours (a push-pull interpolation), their best estimate; their weight stays low.

Vectors say how content moved from the previous frame to the current one: a block at ``x`` in
the current frame was at ``x - (u, v)`` in the previous one. Every step is a whole-frame OpenCV
or numpy operation; the only Python loops run over candidates, offsets and levels, never over
blocks or pixels.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import FlowConfig

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]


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
    xs = np.minimum(
        np.arange(cols) * block_px + block_px / 2.0, (np.arange(cols) * block_px + width) / 2.0
    )
    ys = np.minimum(
        np.arange(rows) * block_px + block_px / 2.0, (np.arange(rows) * block_px + height) / 2.0
    )
    return xs.astype(np.float32) - 0.5, ys.astype(np.float32) - 0.5


# --- per-level machinery ------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _grid(height: int, width: int) -> F32:
    """(H, W, 2) pixel coordinates (x, y), a memo: the shapes repeat every frame."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    grid = np.dstack([xs, ys])
    grid.flags.writeable = False
    return grid


def _block_mean(image: F32, n: int, rows: int, cols: int) -> F32:
    """Mean of every n x n block of a (rows * n, cols * n) image.

    For n a power of two, a cascade of exact 2x area reductions: about half the cost of one
    n-fold INTER_AREA resize, which OpenCV does not special-case.
    """
    out = image
    if n & (n - 1) == 0:
        size = n
        while size > 1:
            size //= 2
            out = cv2.resize(out, (cols * size, rows * size), interpolation=cv2.INTER_AREA)
    else:
        out = cv2.resize(out, (cols, rows), interpolation=cv2.INTER_AREA)
    return np.asarray(out, dtype=np.float32)


def _per_pixel(field: F32, n: int) -> F32:
    """A per-block array repeated over each block's n x n pixels."""
    return np.repeat(np.repeat(field, n, axis=0), n, axis=1)


class _Level:
    """One pyramid level: the current image padded to whole blocks, the previous image, and
    the two ways to evaluate the SAD of many blocks at once."""

    def __init__(self, cur: F32, prev: F32, n: int, margin: int) -> None:
        h, w = cur.shape
        self.n = n
        self.rows, self.cols = grid_shape(h, w, n)
        hp, wp = self.rows * n, self.cols * n
        self.margin = margin
        self.cur = cv2.copyMakeBorder(cur, 0, hp - h, 0, wp - w, cv2.BORDER_REPLICATE)
        self.prev = prev
        self._prev_padded: F32 | None = None

    def block_mean(self, image: F32) -> F32:
        return _block_mean(image, self.n, self.rows, self.cols)

    def sad_shift(self, dx: int, dy: int) -> F32:
        """Mean absolute difference of every block for one global integer shift."""
        if self._prev_padded is None:
            # Edge replication, as the gathers' BORDER_REPLICATE: both give the same numbers.
            m = self.margin
            h, w = self.prev.shape
            hp, wp = self.cur.shape
            self._prev_padded = cv2.copyMakeBorder(
                self.prev, m, m + hp - h, m, m + wp - w, cv2.BORDER_REPLICATE
            )
        m = self.margin
        hp, wp = self.cur.shape
        prev = self._prev_padded[m - dy : m - dy + hp, m - dx : m - dx + wp]
        return self.block_mean(cv2.absdiff(self.cur, prev))

    def warp(self, field: F32, interpolation: int = cv2.INTER_NEAREST) -> F32:
        """The previous image fetched at each block's vector (integer or, linearly, sub-pixel)."""
        hp, wp = self.cur.shape
        source = cv2.subtract(_grid(hp, wp), _per_pixel(field.astype(np.float32), self.n))
        return np.asarray(
            cv2.remap(self.prev, source, None, interpolation, borderMode=cv2.BORDER_REPLICATE),
            np.float32,
        )

    def sad_of(self, warped: F32) -> F32:
        return self.block_mean(cv2.absdiff(self.cur, warped))

    def sad_fields(self, fields: list[I32]) -> list[F32]:
        """SAD of every block at its vector, for each of several (rows, cols, 2) vector fields.

        Two ways to the same numbers, whichever is cheaper: one whole-frame shift per distinct
        vector in all the fields (a pan has few), or one per-block gather (remap) per field
        (a zoom has many distinct vectors).
        """
        if not fields:
            return []
        stacked = np.stack(fields)  # (m, rows, cols, 2)
        span = 2 * self.margin + 1
        codes = (stacked[..., 1] + self.margin) * span + (stacked[..., 0] + self.margin)
        present = np.flatnonzero(np.bincount(codes.ravel(), minlength=span * span))
        if len(present) * _SHIFT_COST > len(fields) * _GATHER_COST:
            return [self.sad_of(self.warp(f.astype(np.float32))) for f in fields]
        index = np.zeros(span * span, np.intp)
        index[present] = np.arange(len(present))
        sads = np.empty((len(present), self.rows * self.cols), np.float32)
        for k, code in enumerate(present.tolist()):
            dy, dx = divmod(code, span)
            sads[k] = self.sad_shift(dx - self.margin, dy - self.margin).ravel()
        cells = np.arange(self.rows * self.cols)
        picked = sads[index[codes.reshape(len(fields), -1)], cells[None, :]]
        return list(picked.reshape(len(fields), self.rows, self.cols))


# Relative cost of one whole-frame shift (absdiff + block mean) against one per-block gather
# (map + remap + absdiff + block mean), measured with OpenCV on one core.
_SHIFT_COST = 1.0
_GATHER_COST = 5.0
_DIAMOND = ((1, 0), (-1, 0), (0, 1), (0, -1))  # +u, -u, +v, -v


def _clamp(vec: NDArray[np.integer], limit: int) -> I32:
    return np.clip(vec, -limit, limit).astype(np.int32)


def _resample_grid(field: NDArray[np.generic], rows: int, cols: int) -> NDArray[np.generic]:
    """Nearest-block resampling of a (r, c, 2) per-block field onto a rows x cols grid."""
    r_idx = np.minimum((np.arange(rows) * field.shape[0]) // rows, field.shape[0] - 1)
    c_idx = np.minimum((np.arange(cols) * field.shape[1]) // cols, field.shape[1] - 1)
    return field[r_idx[:, None], c_idx[None, :]]


def _odd_neighbour(vec: I32) -> I32:
    """Per block, the 4-neighbour vector most different from its own (itself in a smooth field).

    One candidate field instead of four: inside a smooth field the neighbours repeat the
    block's own vector and cost nothing to skip; at a motion boundary the odd one out is the
    one worth trying.
    """
    padded = np.pad(vec, ((1, 1), (1, 1), (0, 0)), mode="edge")
    neighbours = np.stack(
        [padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]]
    )
    dist = np.abs(neighbours - vec[None]).sum(axis=-1)
    pick = dist.argmax(axis=0)
    return np.take_along_axis(neighbours, pick[None, ..., None], axis=0)[0]


def _fit_offset(minus: F32, centre: F32, plus: F32, method: str) -> F32:
    """Offset of the true minimum from the centre sample, in [-0.5, 0.5]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if method == "equiangular":  # SAD is V-shaped around a sharp minimum
            den = 2.0 * np.maximum(minus - centre, plus - centre)
            off = np.where(den > 1e-6, (minus - plus) / den, 0.0)
        else:  # parabola
            den = minus - 2.0 * centre + plus
            off = np.where(den > 1e-6, 0.5 * (minus - plus) / den, 0.0)
    return np.clip(off, -0.5, 0.5).astype(np.float32)


def _distinct(vec: I32, fields: list[I32]) -> list[I32]:
    """The fields that differ from ``vec`` and from each other somewhere (the rest cost only)."""
    out: list[I32] = []
    for f in fields:
        if not np.array_equal(f, vec) and not any(np.array_equal(f, g) for g in out):
            out.append(f)
    return out


def _select(best_vec: I32, best_sad: F32, fields: list[I32], sads: list[F32]) -> None:
    """Keep, per block, the field vector with the lowest SAD (in place)."""
    for cand, sad in zip(fields, sads, strict=True):
        better = sad < best_sad
        best_sad[better] = sad[better]
        best_vec[better] = cand[better]


def _exhaustive(lv: _Level, radius: int) -> tuple[I32, F32, F32]:
    """Best integer vector of every block within ``radius`` (whole-frame shifts), its SAD and
    the sub-pixel vector from parabolas through the SAD surface around it."""
    side = 2 * radius + 1
    sads = np.empty((side * side, lv.rows, lv.cols), np.float32)
    for k in range(side * side):
        dy, dx = divmod(k, side)
        sads[k] = lv.sad_shift(dx - radius, dy - radius)
    arg = sads.argmin(axis=0)
    best = np.take_along_axis(sads, arg[None], axis=0)[0]
    ay, ax = np.divmod(arg, side)
    vec = np.stack([ax - radius, ay - radius], axis=-1).astype(np.int32)
    flat = sads.reshape(side * side, -1)
    cells = np.arange(flat.shape[1]).reshape(arg.shape)

    def at(index: NDArray[np.intp]) -> F32:
        return np.asarray(flat[np.clip(index, 0, side * side - 1), cells], np.float32)

    sub = vec.astype(np.float32)
    inner_x = (ax > 0) & (ax < side - 1)
    inner_y = (ay > 0) & (ay < side - 1)
    sub[..., 0] += np.where(inner_x, _fit_offset(at(arg - 1), best, at(arg + 1), "parabola"), 0)
    sub[..., 1] += np.where(
        inner_y, _fit_offset(at(arg - side), best, at(arg + side), "parabola"), 0
    )
    return vec, best, sub


def _diamond(
    lv: _Level, vec: I32, sad: F32, steps: int, limit: int
) -> tuple[I32, F32, list[F32], NDArray[np.bool_]]:
    """Local refinement: up to ``steps`` moves to the lowest SAD of the 4-neighbour diamond.

    Returns the vectors, their SAD, the diamond's SADs of the last look and which blocks that
    look left in place (for those the diamond surrounds the final vector).
    """
    side: list[F32] = []
    settled = np.zeros(vec.shape[:2], bool)
    for _ in range(steps):
        side = lv.sad_fields([_clamp(vec + np.int32(d), limit) for d in _DIAMOND])
        stack = np.stack([sad, *side])
        arg = stack.argmin(axis=0)
        settled = arg == 0
        if settled.all():
            break
        vec = _clamp(vec + np.array([(0, 0), *_DIAMOND], np.int32)[arg], limit)
        sad = stack.min(axis=0)
    return vec, sad, side, settled


def _subpixel_from_diamond(
    vec: I32, sad: F32, side: list[F32], settled: NDArray[np.bool_], method: str
) -> F32:
    """Integer vectors plus the fitted offset of the SAD minimum where the diamond surrounds it."""
    sub = vec.astype(np.float32)
    plus_u, minus_u, plus_v, minus_v = side
    sub[..., 0] += np.where(settled, _fit_offset(minus_u, sad, plus_u, method), 0.0)
    sub[..., 1] += np.where(settled, _fit_offset(minus_v, sad, plus_v, method), 0.0)
    return sub


# --- the finest level: sub-pixel refinement and weights ----------------------------------------


@dataclass(frozen=True, slots=True)
class _Tensor:
    """Per-block structure tensor (mean of grad grad^T), grey levels^2 per px^2."""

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


def _gradients(image: F32) -> tuple[F32, F32]:
    """Sobel gradients in grey levels per pixel."""
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return gx, gy


def _tensor(lv: _Level, gx: F32, gy: F32) -> _Tensor:
    return _Tensor(
        lv.block_mean(cv2.multiply(gx, gx)),
        lv.block_mean(cv2.multiply(gx, gy)),
        lv.block_mean(cv2.multiply(gy, gy)),
    )


def _lk_step(
    lv: _Level, gx: F32, gy: F32, t: _Tensor, warped: F32, ridge: float, clip: float
) -> tuple[F32, F32]:
    """One Lucas-Kanade step per block: the offset that explains what is left of the
    difference between the block and its match through the block's gradients.

    ``ridge`` (grey^2/px^2) is added to the tensor's diagonal: along an edge, or on a flat
    block, the step stays put instead of amplifying noise.
    """
    dt = cv2.subtract(lv.cur, warped)
    bx = lv.block_mean(cv2.multiply(gx, dt))
    by = lv.block_mean(cv2.multiply(gy, dt))
    a = t.sxx + ridge
    c = t.syy + ridge
    det = a * c - t.sxy * t.sxy
    # cur - warped = -grad . delta  =>  delta = -A^-1 b
    du = -(c * bx - t.sxy * by) / det
    dv = -(a * by - t.sxy * bx) / det
    return np.clip(du, -clip, clip), np.clip(dv, -clip, clip)


def _shifted_sads(lv: _Level, warped: F32) -> list[F32]:
    """SAD of every block one pixel away from its (sub-pixel) match, in the diamond's order.

    Shifts of the warped image: exact inside each block, and within its one-pixel rim it
    borrows the neighbour's vector (the same in a smooth field). Four whole-frame passes
    instead of four per-block gathers; it serves the distinctness weight and the SAD check.
    """
    padded = cv2.copyMakeBorder(warped, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    hp, wp = warped.shape
    out = []
    for dx, dy in _DIAMOND:
        moved = padded[1 - dy : 1 - dy + hp, 1 - dx : 1 - dx + wp]
        out.append(lv.sad_of(moved))
    return out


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


def _coverage_weight(coverage: F32) -> F32:
    """Full weight for a whole block, none once half of it is replicated or new content."""
    return np.clip(2.0 * coverage - 1.0, 0.0, 1.0).astype(np.float32)


def _push_pull(u: F32, v: F32, conf: F32) -> tuple[F32, F32]:
    """Each block's vector as its trusted neighbourhood sees it: confidence-weighted means
    over a pyramid of ever larger neighbourhoods, the finest one with enough trust winning.
    """
    planes = cv2.merge([conf * u, conf * v, conf])
    pyramid = [planes]
    while min(pyramid[-1].shape[:2]) > 1:
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    est = np.zeros((*pyramid[-1].shape[:2], 2), np.float32)
    for level in reversed(pyramid):
        if est.shape[:2] != level.shape[:2]:
            est = cv2.resize(est, level.shape[1::-1], interpolation=cv2.INTER_LINEAR)
        wsum = level[..., 2:3]
        local = level[..., :2] / np.maximum(wsum, 1e-6)
        trust = wsum / (wsum + _FILL_TRUST)
        est = (trust * local + (1.0 - trust) * est).astype(np.float32)
    return est[..., 0], est[..., 1]


_FILL_TRUST = 0.05  # mean weight over a neighbourhood at which its own mean counts half
_RIDGE = 0.05  # grey^2/px^2 on the tensor's diagonal in the Lucas-Kanade steps
_FIRST_STEP_CLIP = 1.5  # px: an integer match is within a pixel; more is a failed step
_LATER_STEP_CLIP = 0.5


def _refine_gradient(
    lv: _Level, vec: I32, sad: F32, steps: int
) -> tuple[F32, F32, list[F32], _Tensor]:
    """Lucas-Kanade refinement from the integer SAD match, checked by the SAD criterion.

    The first step starts from the integer match; each further one from a bilinear warp at
    the last estimate, and where that warp's SAD is not below the integer match's the block
    goes back to its integer vector. Returns the sub-pixel vectors, the SAD of the last warp,
    the SADs one pixel around it and the block's structure tensor.
    """
    gx, gy = _gradients(lv.cur)
    tensor = _tensor(lv, gx, gy)
    warped = lv.warp(vec.astype(np.float32))
    centre = sad
    sub = vec.astype(np.float32)
    for step in range(steps):
        if step > 0:
            warped = lv.warp(sub, cv2.INTER_LINEAR)
            centre = lv.sad_of(warped)
            worse = centre > sad
            sub[worse] = vec[worse]
            centre = np.minimum(centre, sad)
        du, dv = _lk_step(
            lv, gx, gy, tensor, warped, _RIDGE, _FIRST_STEP_CLIP if step == 0 else _LATER_STEP_CLIP
        )
        if step > 0:
            du[worse] = 0.0
            dv[worse] = 0.0
        sub[..., 0] += du
        sub[..., 1] += dv
    return sub, centre, _shifted_sads(lv, warped), tensor


def _finest(
    lv: _Level, vec: I32, sad: F32, cfg: FlowConfig, shape: tuple[int, int], limit: int
) -> BlockFlow:
    """Sub-pixel vectors and weights on the finest level."""
    if cfg.subpixel == "gradient":
        sub, centre, side, tensor = _refine_gradient(lv, vec, sad, cfg.refine_iterations)
    else:
        vec, centre, side, settled = _diamond(lv, vec, sad, cfg.refine_iterations, limit)
        if not settled.all():  # the last step moved: the fit needs the diamond around it
            side = lv.sad_fields([_clamp(vec + np.int32(d), limit) for d in _DIAMOND])
        if cfg.subpixel == "none":
            sub = vec.astype(np.float32)
        else:
            sub = _subpixel_from_diamond(vec, centre, side, np.ones_like(settled), cfg.subpixel)
        tensor = _tensor(lv, *_gradients(lv.cur))
    lowest_side = np.minimum(np.minimum(side[0], side[1]), np.minimum(side[2], side[3]))
    # Distinctness: how much the SAD rises around the minimum in the least-rising direction
    # (an edge only rises across itself: the aperture problem shows up as a small rise).
    # A block whose minimum lies off its vector (a neighbour one pixel away is lower) is a
    # poor match: it weighs by how much higher it is.
    rise = lowest_side - centre
    w_dist = np.where(
        rise >= 0.0,
        rise / (rise + cfg.distinct_floor),
        0.0,
    )
    lam = tensor.lambda_min
    w_tex = lam / (lam + cfg.texture_floor**2)
    n = lv.n
    u, v = sub[..., 0], sub[..., 1]
    conf = w_tex * w_dist
    cov = _coverage_weight(_coverage(shape, n, u, v))
    fu, fv = _push_pull(u, v, conf * cov)
    keep = np.clip(conf * cov / cfg.fill_below, 0.0, 1.0) if cfg.fill_below > 0 else 1.0
    u = keep * u + (1.0 - keep) * fu
    v = keep * v + (1.0 - keep) * fv
    # Coverage from the neighbourhood's vector too: a block of new content can match anything.
    cov = np.minimum(_coverage_weight(_coverage(shape, n, u, v)), _coverage_weight(
        _coverage(shape, n, fu, fv)))
    return BlockFlow(
        u=np.asarray(u, np.float32),
        v=np.asarray(v, np.float32),
        weight=np.asarray(conf * cov, np.float32),
        sad=np.asarray(centre, np.float32),
        block_px=n,
        shape=shape,
    )


# --- the search ---------------------------------------------------------------------------------


def _check_image(name: str, image: object) -> F32:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"block_flow: {name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.float32:
        raise ValueError(f"block_flow: {name} must be float32, got {image.dtype}")
    if image.ndim != 2:
        raise ValueError(f"block_flow: {name} must be a 2-D grey image, got shape {image.shape}")
    return image


def _check_field(name: str, field: F32 | None, rows: int, cols: int) -> F32 | None:
    if field is None:
        return None
    if not isinstance(field, np.ndarray) or field.ndim != 3 or field.shape[2] != 2:
        shape = getattr(field, "shape", None)
        raise ValueError(f"block_flow: {name} must be a (rows, cols, 2) array, got {shape}")
    if field.shape[:2] != (rows, cols):
        raise ValueError(
            f"block_flow: {name} has {field.shape[0]}x{field.shape[1]} blocks, "
            f"the frame has {rows}x{cols}"
        )
    return np.nan_to_num(field.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)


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
    no valid ego-motion). Raises ValueError, naming the input, for a wrong type, dtype or
    shape, mismatched or too-small images.
    """
    prev = _check_image("prev", prev)
    cur = _check_image("cur", cur)
    if prev.shape != cur.shape:
        raise ValueError(f"block_flow: previous frame {prev.shape} and current {cur.shape} differ")
    n = cfg.block_px
    h, w = cur.shape
    if h < n or w < n:
        raise ValueError(f"block_flow: image {w}x{h} is smaller than one {n}x{n} block")
    rows, cols = grid_shape(h, w, n)
    prior = _check_field("prior", prior, rows, cols)
    predicted = _check_field("predicted", predicted, rows, cols)

    levels = max(1, min(cfg.levels, int(np.log2(min(h, w) / (2 * n))) + 1))
    pyr_cur, pyr_prev = [cur], [prev]
    for _ in range(levels - 1):
        pyr_cur.append(cv2.pyrDown(pyr_cur[-1]))
        pyr_prev.append(cv2.pyrDown(pyr_prev[-1]))

    sub = np.zeros((1, 1, 2), np.float32)
    for level in range(levels - 1, -1, -1):
        scale = 2**level
        limit = max(2, cfg.max_flow_px // scale)
        lv = _Level(pyr_cur[level], pyr_prev[level], n, limit + 2)
        alternatives = [
            _clamp(np.rint(_resample_grid(f, lv.rows, lv.cols) / scale), limit)
            for f in (prior, predicted)
            if f is not None and level in (0, levels - 1)
        ]
        if level == levels - 1:
            vec, sad, sub = _exhaustive(lv, min(cfg.coarse_radius_px, limit))
        else:
            vec = _clamp(np.rint(2.0 * _resample_grid(sub, lv.rows, lv.cols)), limit)
            # Boundaries are found on the coarser levels, where they cost a quarter; the zero
            # vector matters most on the finest level (a target the camera follows).
            alternatives.insert(0, _odd_neighbour(vec) if level > 0 else np.zeros_like(vec))
        alternatives = _distinct(vec, alternatives)
        sads = lv.sad_fields(alternatives if level == levels - 1 else [vec, *alternatives])
        if level < levels - 1:
            sad, sads = sads[0], sads[1:]
        before = vec.copy()
        _select(vec, sad, alternatives, sads)
        if level == 0:
            return _finest(lv, vec, sad, cfg, (h, w), limit)
        if level == levels - 1:
            # A candidate that won a block brings no sub-pixel part of its own.
            sub = np.where((vec != before).any(axis=-1, keepdims=True), vec, sub)
        else:
            vec, sad, side, settled = _diamond(lv, vec, sad, cfg.refine_radius_px, limit)
            sub = _subpixel_from_diamond(vec, sad, side, settled, "parabola")
    raise AssertionError("unreachable: the loop returns on the finest level")
