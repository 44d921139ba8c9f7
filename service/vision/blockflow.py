"""Block-matching optical flow by the paper's "combined method", one compiled pass per level.

The frame is cut into non-overlapping n x n blocks that cover it (the last row and column of
blocks may be partial: they are padded by edge replication, their SADs count only their real
pixels and they weigh by the fraction of real pixels they hold). For each block the vector
minimises the SAD between the block in the current frame and the displaced block in the
previous frame (the paper's eq. 3). The search is hierarchical:

- the coarsest pyramid level: an exhaustive search of a small radius;
- every finer level: a reduced candidate set (the parent's vector; the odd one out of the
  neighbours' vectors on intermediate levels, the zero vector on the finest; this block's
  vector in the last frame and the global-motion prediction on the coarsest and the finest),
  compared by SAD, and a local refinement (diamond steps to the lowest SAD);
- sub-pixel refinement: each level hands its vectors down with sub-pixel precision (a parabola
  through the SAD minimum), so that the next level starts within a pixel; on the finest level
  one fetch of the previous frame at the integer vectors serves the candidates' SAD and a first
  Lucas-Kanade step, and each further step (``refine_iterations``) starts from a bilinear
  fetch and is checked by the SAD criterion: a step that raises the block's SAD is not taken.
  The "parabola", "equiangular" and "none" settings instead fit the finest SAD minimum.

Candidates that the search around a vector covers anyway (within the coarsest level's window,
within a pixel of the finest level's start), or that repeat a block's own vector, cost nothing.

Each block carries a weight: the smaller eigenvalue of its gradient structure tensor (texture
in two directions; an edge alone does not fix a vector), how distinct its SAD minimum is (the
rise of the SAD one pixel away in the least-rising direction) and how much of its match lies
inside the previous frame (content that entered the view weighs nothing). Blocks that weigh
little (open sky) take their vector partly from their trusted neighbourhood (a push-pull
interpolation): their best estimate, for the next frame's prior too; their weight stays low.

Vectors say how content moved from the previous frame to the current one: a block at ``x`` in
the current frame was at ``x - (u, v)`` in the previous one. Each level's search runs block by
block in a compiled kernel (``service.vision.kernels``: the per-block work is a few hundred
operations, which as whole-frame numpy/OpenCV passes cost more in per-call overhead than in
arithmetic); the pyramids, gradients, weights and fill are whole-frame OpenCV or numpy
operations. No Python loop runs over blocks or pixels.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import FlowConfig
from service.vision import kernels
from service.vision.kernels import block_tensor, diamond_blocks, refine_blocks, search_blocks
from service.vision.numeric import median

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]


def _f32(array: object) -> F32:
    """The float32 array OpenCV returned (its stubs say any Mat)."""
    return np.asarray(array, dtype=np.float32)


@dataclass(frozen=True, slots=True)
class BlockFlow:
    """The flow of one frame pair in working-image pixels (per block)."""

    u: F32  # (rows, cols)
    v: F32
    weight: F32  # [0, 1]
    sad: F32  # mean absolute difference at the chosen vector, grey levels
    block_px: int
    shape: tuple[int, int]  # working image (H, W)
    # (rows, cols, 3): per-block mean of gx*gx, gx*gy, gy*gy of the current image (Sobel,
    # grey levels per pixel): the directions its texture fixes the flow in (an edge only across
    # itself); None where not computed
    tensor: F32 | None = None
    # (rows, cols, 2): each block's own vector before the fill from its neighbours (a weak
    # block's measure across its edge is its own; the fill has the neighbours'); None: as u, v
    raw: F32 | None = None
    # the current image's pyramid, finest first (``block_flow``'s levels): the next frame's
    # previous pyramid, so that each image is reduced once; None where not computed
    pyramid: tuple[F32, ...] | None = None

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


class _Level:
    """One pyramid level: the current image padded to whole n x n blocks (the kernels read
    each block's real pixels only) and the previous image."""

    def __init__(self, cur: F32, prev: F32, n: int) -> None:
        h, w = cur.shape
        self.n = n
        self.rows, self.cols = grid_shape(h, w, n)
        hp, wp = self.rows * n, self.cols * n
        self.cur = (
            np.ascontiguousarray(cur)
            if (h, w) == (hp, wp)
            else _f32(cv2.copyMakeBorder(cur, 0, hp - h, 0, wp - w, cv2.BORDER_REPLICATE))
        )
        self.prev = np.ascontiguousarray(prev)

    def stacked(self, fields: list[I32]) -> I32:
        """(k, rows, cols, 2) of k candidate fields, for the kernels."""
        if not fields:
            return np.zeros((0, self.rows, self.cols, 2), np.int32)
        return np.ascontiguousarray(np.stack(fields), np.int32)


def _grid_vectors(field: F32, rows: int, cols: int, factor: float, limit: int) -> I32:
    """A per-block field on a rows x cols grid (the nearest block: the parent of block r on
    the next coarser level is block r // 2), times ``factor``, rounded and clamped to
    +-``limit``: the integer vectors a level starts from."""
    return kernels.grid_vectors(np.ascontiguousarray(field, np.float32), rows, cols, factor, limit)


def _beyond(field: I32, centre: I32, reach: int, otherwise: I32) -> I32:
    """``field`` where it lies more than ``reach`` pixels (Chebyshev) from ``centre``, else
    ``otherwise``: candidates that a search around ``centre`` covers cost nothing then."""
    return kernels.beyond(field, centre, reach, otherwise)


def _median_vector(vec: I32) -> I32:
    """The field's median vector (rounded) at the blocks more than a pixel (Chebyshev) from it,
    elsewhere the block's own: a global-motion candidate when no prediction is at hand."""
    mu = round(median(vec[..., 0].ravel().astype(np.float32)))
    mv = round(median(vec[..., 1].ravel().astype(np.float32)))
    far = np.maximum(np.abs(vec[..., 0] - mu), np.abs(vec[..., 1] - mv)) > 1
    out = vec.copy()
    out[far] = (mu, mv)
    return out


def _odd_neighbour(vec: I32) -> I32:
    """Per block, the 4-neighbour vector most different from its own, where it differs by more
    than the local refinement's pixel (elsewhere the block's own vector).

    One candidate field instead of four: inside a smooth field the neighbours repeat the
    block's own vector, or differ by a pixel that the refinement looks at anyway, and cost
    nothing to skip; at a motion boundary the odd one out is the one worth trying.
    """
    return kernels.odd_neighbour(vec)


def _equiangular_offset(minus: F32, centre: F32, plus: F32) -> F32:
    """Offset of the true minimum from the centre sample, in [-0.5, 0.5], of a V-shaped SAD
    (a sharp minimum): the equiangular fit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        den = 2.0 * np.maximum(minus - centre, plus - centre)
        off = np.where(den > 1e-6, (minus - plus) / den, 0.0)
    return np.clip(off, -0.5, 0.5).astype(np.float32)


def _distinct(vec: I32, fields: list[I32]) -> list[I32]:
    """The fields that differ from ``vec`` and from each other somewhere (the rest cost only)."""
    out: list[I32] = []
    for f in fields:
        if not np.array_equal(f, vec) and not any(np.array_equal(f, g) for g in out):
            out.append(f)
    return out


def _subpixel_from_diamond(
    vec: I32, sad: F32, side: F32, settled: NDArray[np.bool_], method: str
) -> F32:
    """Integer vectors plus the fitted offset of the SAD minimum where the diamond surrounds it
    (``side``: the SADs around, (4, rows, cols) as +u, -u, +v, -v), by ``method``: "parabola"
    or "equiangular"."""
    if method == "parabola":
        return kernels.parabola_subpixel(vec, sad, side, settled)
    sub = vec.astype(np.float32)
    plus_u, minus_u, plus_v, minus_v = side
    sub[..., 0] += np.where(settled, _equiangular_offset(minus_u, sad, plus_u), 0.0)
    sub[..., 1] += np.where(settled, _equiangular_offset(minus_v, sad, plus_v), 0.0)
    return sub


# --- the finest level: sub-pixel refinement and weights ----------------------------------------


_EDGE_ANISOTROPY = 0.25  # lambda_min / lambda_max below which a block's texture is an edge
_EDGE_MIN_WEIGHT = 0.5  # texture weight on lambda_max an edge needs to join the ego-motion fit


def principal_axes(tensor: F32) -> tuple[F32, F32, F32, F32]:
    """(lambda_max, lambda_min, ex, ey) of each block's [[sxx, sxy], [sxy, syy]] (``tensor``:
    rows, cols, 3): (ex, ey) is the unit eigenvector of lambda_max (across an edge), (1, 0)
    where the tensor is isotropic."""
    axes = kernels.principal_axes(np.ascontiguousarray(tensor, np.float32))
    return axes[0], axes[1], axes[2], axes[3]


@dataclass(frozen=True, slots=True)
class EdgeNormals:
    """Blocks whose texture is an edge: their flow is known only across it (the aperture
    problem), as the flow of a weak block, yet that part is measured (a corrugated wall, a
    roof line). Flat grid indices, the unit normal, the flow along it and a weight."""

    flat: NDArray[np.intp]
    ex: F32
    ey: F32
    normal: F32  # the block's own flow along (ex, ey), working px
    weight: F32  # [0, 1]: the edge's strength


def edge_normals(flow: BlockFlow, cfg: FlowConfig, below: float) -> EdgeNormals:
    """The inner blocks (not the outermost ring) weighing less than ``below`` whose texture is
    one-directional (lambda_min under ``_EDGE_ANISOTROPY`` of lambda_max) and strong (their
    texture weight on lambda_max at least ``_EDGE_MIN_WEIGHT``), with their own vector's
    component across the edge."""
    empty = np.zeros(0, np.float32)
    if flow.tensor is None:
        return EdgeNormals(np.zeros(0, np.intp), empty, empty, empty, empty)
    vec = flow.raw if flow.raw is not None else flow.vectors
    c = np.ascontiguousarray
    u, v = c(vec[..., 0], np.float32), c(vec[..., 1], np.float32)
    n = flow.block_px
    # The outermost blocks are left out: content entering the view, and the pyramid's
    # replicated border, make edges there that did not move with the scene.
    flat, ex, ey, normal, weight = kernels.edge_blocks(
        c(flow.tensor, np.float32), u, v, c(flow.weight, np.float32),
        _real_fraction(flow.shape, n), _inside_weight(flow.shape, n, u, v),
        (below, _EDGE_ANISOTROPY, cfg.texture_floor**2, _EDGE_MIN_WEIGHT),
    )  # fmt: skip
    return EdgeNormals(flat, ex, ey, normal, weight)


def _texture_weight(lam: F32, cfg: FlowConfig) -> F32:
    """A block's weight for its texture: lambda_min against the configured floor."""
    return _f32(lam / (lam + cfg.texture_floor**2))


@functools.lru_cache(maxsize=16)
def _block_bounds(height: int, width: int, n: int) -> tuple[F32, F32, F32, F32]:
    """Each block's real extent: x0, x1 of every column (1, cols) and y0, y1 of every row
    (rows, 1), in pixels (a memo: the shapes repeat)."""
    rows, cols = grid_shape(height, width, n)
    x0 = (np.arange(cols, dtype=np.float32) * n)[None, :]
    y0 = (np.arange(rows, dtype=np.float32) * n)[:, None]
    bounds = (x0, np.minimum(x0 + n, width), y0, np.minimum(y0 + n, height))
    for b in bounds:
        b.flags.writeable = False
    return bounds


@functools.lru_cache(maxsize=16)
def _real_fraction(shape: tuple[int, int], n: int) -> F32:
    """(rows, cols) fraction of each block's pixels inside the image (the last row and column
    of blocks are padded by edge replication when the size is not a multiple of n)."""
    x0, x1, y0, y1 = _block_bounds(*shape, n)
    frac = _f32((y1 - y0) * (x1 - x0) / float(n * n))
    frac.flags.writeable = False
    return frac


def _inside_weight(shape: tuple[int, int], n: int, u: F32, v: F32) -> F32:
    """Each block's weight by the fraction f of its real pixels whose match in the previous
    frame is inside it: 2 f - 1 within [0, 1], full for a match wholly inside, none once half
    of it is not.

    Whatever a vector fetches from outside the previous frame is edge replication, no evidence
    of motion: a block whose content entered the view has no match.
    """
    h, w = shape
    c = np.ascontiguousarray
    return kernels.inside_weight(c(u, np.float32), c(v, np.float32), n, h, w)


def _push_pull(u: F32, v: F32, conf: F32) -> tuple[F32, F32, F32]:
    """Each block's vector as its trusted neighbourhood sees it: confidence-weighted means
    over a pyramid of ever larger neighbourhoods, the finest one with enough trust winning.

    Also returns the support of that estimate in [0, 1]: near 0 where no neighbourhood, up
    to the whole frame, holds a trusted block.
    """
    planes = np.ascontiguousarray(np.stack([conf * u, conf * v, conf], axis=-1), np.float32)
    est, support = kernels.push_pull(planes, _FILL_TRUST, _SUPPORT_TRUST)
    return est[..., 0], est[..., 1], support


_FILL_TRUST = 0.05  # mean weight over a neighbourhood at which its own mean counts half
_SUPPORT_TRUST = 0.002  # mean weight over a neighbourhood that supports a fill half
_RIDGE = 0.05  # grey^2/px^2 on the tensor's diagonal in the Lucas-Kanade steps
_FIRST_STEP_CLIP = 1.5  # px: the integer start is within a pixel; more is a failed step
_LATER_STEP_CLIP = 0.5


def _finest(
    lv: _Level,
    vec: I32,
    alternatives: list[I32],
    cfg: FlowConfig,
    *,
    shape: tuple[int, int],
    limit: int,
) -> BlockFlow:
    """The candidates, sub-pixel vectors and weights on the finest level."""
    h, w = shape
    if cfg.subpixel == "gradient":
        sub, centre, around, means = refine_blocks(
            lv.cur,
            lv.prev,
            vec,
            lv.stacked(alternatives),
            lv.n,
            cfg.refine_iterations,
            _RIDGE,
            _FIRST_STEP_CLIP,
            _LATER_STEP_CLIP,
        )
    else:
        means = block_tensor(lv.cur, lv.n, h, w)
        vec, centre, around, _ = diamond_blocks(
            lv.cur, lv.prev, vec, lv.stacked(alternatives), lv.n, cfg.refine_iterations, limit
        )
        if cfg.subpixel == "none":
            sub = vec.astype(np.float32)
        else:  # the diamond is around the final vector: fit it wherever it is a minimum
            sub = _subpixel_from_diamond(
                vec, centre, around, np.ones(centre.shape, bool), cfg.subpixel
            )
    return _weigh(sub, centre, around, means, cfg, shape=shape, n=lv.n)


def _weigh(
    sub: F32,
    centre: F32,
    side: F32,
    means: F32,
    cfg: FlowConfig,
    *,
    shape: tuple[int, int],
    n: int,
) -> BlockFlow:
    """Weights of the finest level's vectors, and the fill of the blocks that weigh little.

    Texture: the smaller eigenvalue of the structure tensor, large only where the block has
    texture in two directions (an edge or a corrugated wall has one large one: its motion
    along itself is undetermined, the aperture problem, so it must not weigh much).
    Distinctness: how much the SAD rises around the minimum in the least-rising direction (an
    edge only rises across itself); a block with a neighbour one pixel away lower than its own
    vector is no minimum: it weighs nothing."""
    conf = kernels.block_confidence(
        means, centre, side, _real_fraction(shape, n), cfg.texture_floor**2, cfg.distinct_floor
    )
    u, v = np.ascontiguousarray(sub[..., 0]), np.ascontiguousarray(sub[..., 1])
    own = conf * _inside_weight(shape, n, u, v)
    if cfg.fill_below > 0:
        fu, fv, support = _push_pull(u, v, _f32(own))
        # Where no neighbourhood is trusted either (a frame of sky), the block keeps its own.
        c = np.ascontiguousarray
        u, v = kernels.fill_in(u, v, c(fu), c(fv), own, c(support), 1.0 / cfg.fill_below)
        # New content can match anything: judge it by the neighbourhood's vector as well.
        inside = np.minimum(_inside_weight(shape, n, u, v), _inside_weight(shape, n, fu, fv))
    else:
        inside = _inside_weight(shape, n, u, v)
    return BlockFlow(
        u=np.asarray(u, np.float32),
        v=np.asarray(v, np.float32),
        weight=np.asarray(conf * inside, np.float32),
        sad=np.asarray(centre, np.float32),
        block_px=n,
        shape=shape,
        tensor=np.stack([means[0], means[1], means[2]], axis=-1),
        raw=np.asarray(sub, np.float32) if cfg.fill_below > 0 else None,
    )


# --- a second look at the blocks the ego-motion does not explain -------------------------------

_RESCAN_GAIN = 0.5  # the new match's squared difference, at most this of the ego-motion's
_RESCAN_DISTINCT = 0.5  # ... and of the best one more than _RESCAN_APART px from it
_RESCAN_APART = 2
_RESCAN_FLOOR = 1.0  # grey levels^2 per pixel: the squared difference that is no difference
_RESCAN_NEAR = 1  # px: a match this close to the ego-motion's vector is no new motion


def rescan(
    prev: F32,
    cur: F32,
    flow: BlockFlow,
    predicted: F32,
    blocks: NDArray[np.intp],
    *,
    radius: int,
    cfg: FlowConfig,
) -> BlockFlow:
    """The flow with ``blocks`` (flat indices) searched again, exhaustively within ``radius``
    working px of ``predicted`` (rows, cols, 2: the ego-motion's vectors).

    For the blocks whose content the ego-motion does not explain but whose vector is the
    background's: an object moving faster than the candidate vectors reach, or one the
    coarse levels averaged away (its block there is mostly background). The whole window is
    compared (squared differences, in one compiled pass: ``kernels.rescan_blocks``); the
    match replaces the block's vector only where it is clearly better than the ego-motion's
    and a distinct minimum (an edge, or the horizon, matches all along itself: those keep
    their vector). A replaced block weighs what its texture says. Blocks within ``radius``
    of no full window (at the frame's edge) are skipped.
    """
    if radius <= 0 or blocks.size == 0:
        return flow
    n = flow.block_px
    u, v, weight = flow.u.copy(), flow.v.copy(), flow.weight.copy()
    replaced = kernels.rescan_blocks(
        prev, cur, u, v, np.ascontiguousarray(predicted, np.float32),
        np.ascontiguousarray(blocks, np.intp), n, radius,
        # Added to the best match: a perfect one (a flat edge matches perfectly all along
        # itself, up to rounding) must still beat the others by the ratios.
        _RESCAN_FLOOR * n * n,
        # Within a pixel of the ego-motion's vector the finest level's refinement has looked
        # (and its rounding is no new motion): only a match beyond that is news.
        _RESCAN_NEAR,
        _RESCAN_GAIN, _RESCAN_APART, _RESCAN_DISTINCT,
    )  # fmt: skip
    if flow.tensor is not None and replaced.any():  # a replaced block weighs its texture
        texture = _texture_weight(principal_axes(flow.tensor)[1], cfg)
        weight = np.where(replaced, np.maximum(weight, texture), weight).astype(np.float32)
    return replace(flow, u=u, v=v, weight=weight)


# --- the search ---------------------------------------------------------------------------------


def _check_image(name: str, image: object) -> F32:
    # ValueError, not TypeError, for every bad input: one exception for callers to catch.
    if not isinstance(image, np.ndarray):
        raise ValueError(  # noqa: TRY004
            f"block_flow: {name} must be a numpy array, got {type(image).__name__}"
        )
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
    out = _f32(field)
    finite = np.isfinite(out)
    return out if finite.all() else _f32(np.where(finite, out, 0.0))


def pyramid(image: F32, levels: int) -> tuple[F32, ...]:
    """``image`` and its ``levels`` - 1 reductions by cv2.pyrDown, finest first."""
    out = [image]
    for _ in range(levels - 1):
        out.append(_f32(cv2.pyrDown(out[-1])))
    return tuple(out)


def block_flow(
    prev: F32,
    cur: F32,
    cfg: FlowConfig,
    *,
    prior: F32 | None = None,
    predicted: F32 | None = None,
    prev_pyramid: tuple[F32, ...] | None = None,
) -> BlockFlow:
    """Flow of ``cur`` against ``prev`` (same-shape float32 working images).

    ``prior`` is last frame's (rows, cols, 2) result and ``predicted`` the global-motion
    prediction for this frame, both in working pixels; either may be None (first frame,
    no valid ego-motion). ``prev_pyramid`` is last frame's result's ``pyramid``: where it is
    ``prev``'s (its first level that very array, as many levels), it is used as it is, not
    computed again. Raises ValueError, naming the input, for a wrong type, dtype or shape,
    mismatched or too-small images.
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
    pyr_cur = pyramid(cur, levels)
    if prev_pyramid is None or len(prev_pyramid) != levels or prev_pyramid[0] is not prev:
        prev_pyramid = pyramid(prev, levels)
    pyr_prev = prev_pyramid

    sub = np.zeros((1, 1, 2), np.float32)
    for level in range(levels - 1, -1, -1):
        scale = 2**level
        limit = max(2, cfg.max_flow_px // scale)
        lv = _Level(pyr_cur[level], pyr_prev[level], n)
        alternatives = [
            _grid_vectors(f, lv.rows, lv.cols, 1.0 / scale, limit)
            for f in (prior, predicted)
            if f is not None and level in (0, levels - 1)
        ]
        if level == levels - 1:
            radius = min(cfg.coarse_radius_px, limit)
            # The candidates compete with the window's minimum (those inside it cannot beat
            # it); a single level leaves them to the finest level's refinement below.
            vec, _, sub = search_blocks(
                lv.cur, lv.prev, n, radius, lv.stacked(alternatives if level > 0 else [])
            )
            if level > 0:
                continue
            zero = np.zeros_like(vec)
            alternatives = [_beyond(a, zero, radius, vec) for a in alternatives]
        else:
            vec = _grid_vectors(sub, lv.rows, lv.cols, 2.0, limit)
            if level == 0:
                # Within a pixel of the parent's vector the Lucas-Kanade step looks anyway.
                alternatives = [_beyond(a, vec, 1, vec) for a in alternatives]
            # Boundaries are found on the coarser levels, where they cost a quarter; the zero
            # vector matters most on the finest level (a target the camera follows).
            alternatives.insert(0, _odd_neighbour(vec) if level > 0 else np.zeros_like(vec))
            if level == 0 and prior is None and predicted is None:
                # Neither last frame's field nor a global-motion prediction (the first pair):
                # the parent field's median vector stands in for the prediction, so that blocks
                # the coarse levels sent astray (at their frame's edge) come back.
                alternatives.append(_median_vector(vec))
        alternatives = _distinct(vec, alternatives)
        if level == 0:
            flow = _finest(lv, vec, alternatives, cfg, shape=(h, w), limit=limit)
            return replace(flow, pyramid=pyr_cur)
        vec, sad, around, settled = diamond_blocks(
            lv.cur, lv.prev, vec, lv.stacked(alternatives), n, cfg.refine_radius_px, limit
        )
        sub = _subpixel_from_diamond(vec, sad, around, settled, "parabola")
    raise AssertionError("unreachable: the loop returns on the finest level")
