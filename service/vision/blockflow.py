"""Block-matching optical flow by the paper's "combined method", vectorised over all blocks.

The frame is cut into non-overlapping n x n blocks that cover it (the last row and column of
blocks may be partial: they are padded by edge replication, their SADs count only their real
pixels and they weigh by the fraction of real pixels they hold). For each block the vector
minimises the SAD between the block in the current frame and the displaced block in the
previous frame (the paper's eq. 3). The search is hierarchical:

- the coarsest pyramid level: an exhaustive search of a small radius (whole-frame shifts);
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
within a pixel of the finest level's start) cost nothing, and a candidate field that differs
from the current one in few blocks is evaluated on just those blocks.

Each block carries a weight: the smaller eigenvalue of its gradient structure tensor (texture
in two directions; an edge alone does not fix a vector), how distinct its SAD minimum is (the
rise of the SAD one pixel away in the least-rising direction) and how much of its match lies
inside the previous frame (content that entered the view weighs nothing). Blocks that weigh
little (open sky) take their vector partly from their trusted neighbourhood (a push-pull
interpolation): their best estimate, for the next frame's prior too; their weight stays low.

Vectors say how content moved from the previous frame to the current one: a block at ``x`` in
the current frame was at ``x - (u, v)`` in the previous one. Every step is a whole-frame OpenCV
or numpy operation; the only Python loops run over candidates, offsets and levels, never over
blocks or pixels.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import FlowConfig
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

    For n a power of two, a cascade of exact halvings: a bilinear sample halfway between two
    pixels is their mean, and OpenCV's bilinear halving costs far less than INTER_AREA (an
    n-fold INTER_AREA resize is not special-cased either).
    """
    out = image
    if n & (n - 1) == 0:
        size = n
        while size > 1:
            size //= 2
            out = _f32(cv2.resize(out, (cols * size, rows * size), interpolation=cv2.INTER_LINEAR))
    else:
        out = _f32(cv2.resize(out, (cols, rows), interpolation=cv2.INTER_AREA))
    return out


@functools.lru_cache(maxsize=16)
def _tiles(rows: int, cols: int, n: int, r: int, *, height: int, width: int) -> tuple[F32, F32]:
    """Tiles of n + 2r pixels side by side, one per block: the pixel coordinates (x, y) each
    tile pixel has at the zero vector (the block grown by r on every side), and a mask of the
    tiles' n x n interiors that lie inside the height x width image (a memo: the shapes
    repeat every frame)."""
    t = n + 2 * r
    xs = (np.arange(cols)[:, None] * n + np.arange(t)[None, :] - r).ravel().astype(np.float32)
    ys = (np.arange(rows)[:, None] * n + np.arange(t)[None, :] - r).ravel().astype(np.float32)
    grid = np.dstack(np.meshgrid(xs, ys))
    inner = np.zeros(t, np.float32)
    inner[r : r + n] = 1.0
    in_x = np.tile(inner, cols) * (xs < width)
    in_y = np.tile(inner, rows) * (ys < height)
    mask = np.outer(in_y, in_x).astype(np.float32)
    grid.flags.writeable = False
    mask.flags.writeable = False
    return grid, mask


@functools.lru_cache(maxsize=16)
def _real_mask(height: int, width: int, n: int) -> F32:
    """For an image padded to whole n x n blocks: 1 on its real pixels, 0 on the padding (a
    memo: the shapes repeat every frame)."""
    rows, cols = grid_shape(height, width, n)
    mask = np.zeros((rows * n, cols * n), np.float32)
    mask[:height, :width] = 1.0
    mask.flags.writeable = False
    return mask


@functools.lru_cache(maxsize=16)
def _inverse_real_fraction(height: int, width: int, n: int) -> F32:
    inv = (1.0 / _real_fraction((height, width), n)).astype(np.float32)
    inv.flags.writeable = False
    return inv


def _per_pixel(field: F32, n: int) -> F32:
    """A per-block array repeated over each block's n x n pixels."""
    return np.repeat(np.repeat(field, n, axis=1), n, axis=0)  # columns first: rows then copy whole


class _Level:
    """One pyramid level: the current image padded to whole blocks, the previous image, and
    the two ways to evaluate the SAD of many blocks at once."""

    def __init__(self, cur: F32, prev: F32, n: int, margin: int) -> None:
        h, w = cur.shape
        self.n = n
        self.rows, self.cols = grid_shape(h, w, n)
        self.hp, self.wp = self.rows * n, self.cols * n
        self.margin = margin
        # Only read from here on, so an image of whole blocks needs no copy.
        self.cur = (
            cur
            if (h, w) == (self.hp, self.wp)
            else _f32(cv2.copyMakeBorder(cur, 0, self.hp - h, 0, self.wp - w, cv2.BORDER_REPLICATE))
        )
        self.prev = prev
        self.shape = (h, w)
        # Partial blocks average over their real pixels only: the padding is no evidence.
        self._inv_real = _inverse_real_fraction(h, w, n) if (h, w) != (self.hp, self.wp) else None
        self._prev_padded: F32 | None = None
        self._still: F32 | None = None
        self._cur_tiles: dict[int, F32] = {}

    def block_mean(self, image: F32) -> F32:
        """Per-block means over the real pixels of one (hp, wp) image or of k of them stacked,
        (k * hp, wp): (rows, cols) or (k, rows, cols). Overwrites the padding of ``image``."""
        k = image.shape[0] // self.hp
        if self._inv_real is not None:
            h, w = self.shape
            slabs = image.reshape(k, self.hp, self.wp)
            slabs[:, h:, :] = 0.0
            slabs[:, :, w:] = 0.0
        out = _block_mean(image, self.n, k * self.rows, self.cols)
        out = out if k == 1 else out.reshape(k, self.rows, self.cols)
        return out if self._inv_real is None else np.asarray(out * self._inv_real, np.float32)

    def prev_padded(self) -> F32:
        """The previous image grown by the search margin (edge replication, as the gathers'
        BORDER_REPLICATE: shifts and gathers give the same numbers)."""
        if self._prev_padded is None:
            m = self.margin
            h, w = self.prev.shape
            self._prev_padded = _f32(
                cv2.copyMakeBorder(
                    self.prev, m, m + self.hp - h, m, m + self.wp - w, cv2.BORDER_REPLICATE
                )
            )
        return self._prev_padded

    def still(self) -> F32:
        """The previous image at the zero vector, padded to whole blocks like ``cur``."""
        if self._still is None:
            h, w = self.prev.shape
            self._still = (
                self.prev
                if (h, w) == (self.hp, self.wp)
                else _f32(
                    cv2.copyMakeBorder(
                        self.prev, 0, self.hp - h, 0, self.wp - w, cv2.BORDER_REPLICATE
                    )
                )
            )
        return self._still

    def sad_shifts(self, offsets: list[tuple[int, int]], source: F32 | None = None) -> F32:
        """(k, rows, cols) mean absolute difference of every block for k global integer shifts
        of ``source`` (default the previous image) grown by the margin.

        The k difference images go into one stacked buffer and are averaged in one pass.
        """
        src = self.prev_padded() if source is None else source
        m = (src.shape[0] - self.hp) // 2 if source is not None else self.margin
        hp, wp = self.hp, self.wp
        buf = np.empty((len(offsets) * hp, wp), np.float32)
        for k, (dx, dy) in enumerate(offsets):
            cv2.absdiff(
                self.cur,
                src[m - dy : m - dy + hp, m - dx : m - dx + wp],
                dst=buf[k * hp : (k + 1) * hp],
            )
        return np.asarray(self.block_mean(buf), np.float32).reshape(
            len(offsets), self.rows, self.cols
        )

    def sads_around(self, vec: I32, offsets: list[tuple[int, int]], r: int = 1) -> F32:
        """(k, rows, cols) SAD of every block at its vector plus each offset (|dx|, |dy| <= r).

        Exact, with one gather: each block's match grown by r pixels is fetched into a tile of
        its own (tiles of n + 2r side by side), so an offset is a shift inside every tile; the
        current blocks sit in the tiles' interiors and a mask keeps only those pixels. Cheaper
        than a gather per offset once there are more than two.
        """
        n, t = self.n, self.n + 2 * r
        grid, mask = _tiles(self.rows, self.cols, n, r, height=self.shape[0], width=self.shape[1])
        source = cv2.subtract(grid, _per_pixel(vec.astype(np.float32), t))
        fetched = cv2.remap(
            self.prev, source, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
        )
        padded = cv2.copyMakeBorder(fetched, r, r, r, r, cv2.BORDER_REPLICATE)
        cur = self._cur_tiles.get(r)
        if cur is None:
            cur = np.zeros(mask.shape, np.float32)
            cur.reshape(self.rows, t, self.cols, t)[:, r : r + n, :, r : r + n] = self.cur.reshape(
                self.rows, n, self.cols, n
            )
            self._cur_tiles[r] = cur
        ht, wt = mask.shape
        buf = np.empty((len(offsets) * ht, wt), np.float32)
        for k, (dx, dy) in enumerate(offsets):
            out = buf[k * ht : (k + 1) * ht]
            cv2.absdiff(cur, padded[r - dy : r - dy + ht, r - dx : r - dx + wt], dst=out)
            cv2.multiply(out, mask, dst=out)
        sums = cv2.resize(
            buf, (self.cols, len(offsets) * self.rows), interpolation=cv2.INTER_AREA
        ).reshape(len(offsets), self.rows, self.cols)
        scale = np.float32(t * t / (n * n))
        if self._inv_real is not None:
            return np.asarray(sums * (scale * self._inv_real), np.float32)
        return np.asarray(sums * scale, np.float32)

    def warp(self, field: F32, interpolation: int = cv2.INTER_NEAREST) -> F32:
        """The previous image fetched at each block's vector (integer or, linearly, sub-pixel)."""
        source = _per_pixel(field.astype(np.float32), self.n)
        cv2.subtract(_grid(self.hp, self.wp), source, dst=source)
        return np.asarray(
            cv2.remap(self.prev, source, None, interpolation, borderMode=cv2.BORDER_REPLICATE),
            np.float32,
        )

    def sad_of(self, warped: F32) -> F32:
        return self.block_mean(_f32(cv2.absdiff(self.cur, warped)))

    def fetch_blocks(self, vecs: I32, cells: NDArray[np.intp]) -> F32:
        """(k, n, n) the previous image at a few blocks' (flat indices ``cells``) own integer
        (k, 2) vectors: one small gather of just those blocks, side by side in a strip."""
        n, k = self.n, len(cells)
        r, c = np.divmod(cells, self.cols)
        steps = np.arange(n, dtype=np.float32)
        xs = (c * n - vecs[:, 0]).astype(np.float32)[:, None, None] + steps[None, None, :]
        ys = (r * n - vecs[:, 1]).astype(np.float32)[:, None, None] + steps[None, :, None]
        map_x = np.broadcast_to(xs, (k, n, n)).transpose(1, 0, 2).reshape(n, k * n)
        map_y = np.broadcast_to(ys, (k, n, n)).transpose(1, 0, 2).reshape(n, k * n)
        fetched = cv2.remap(
            self.prev, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
        )
        return _f32(fetched).reshape(n, k, n).transpose(1, 0, 2)

    def blocks_of(self, image: F32, cells: NDArray[np.intp]) -> F32:
        """(k, n, n) view-copy of a few blocks of a (hp, wp) image."""
        r, c = np.divmod(cells, self.cols)
        return _f32(image.reshape(self.rows, self.n, self.cols, self.n)[r, :, c, :])

    def sad_blocks(self, vecs: I32, cells: NDArray[np.intp]) -> F32:
        """SAD of a few blocks at their own vectors (see ``fetch_blocks``)."""
        diff = np.abs(self.blocks_of(self.cur, cells) - self.fetch_blocks(vecs, cells))
        if self._inv_real is None:
            return _f32(diff.mean(axis=(1, 2)))
        real = self.blocks_of(_real_mask(*self.shape, self.n), cells)
        return _f32((diff * real).mean(axis=(1, 2)) * self._inv_real.ravel()[cells])

    def sad_fields(self, fields: list[I32], reference: tuple[I32, F32] | None = None) -> list[F32]:
        """SAD of every block at its vector, for each of several (rows, cols, 2) vector fields.

        Two ways to the same numbers, whichever is cheaper: a whole-frame shift per distinct
        vector (a pan, or the zero field, has few; one shift serves every field that holds the
        vector), or one per-block gather (remap) per field (a zoom has many distinct vectors).
        With a ``reference`` field and its SADs, blocks where a field repeats the reference
        cost nothing (a neighbour's vector inside a smooth field).
        """
        if not fields:
            return []
        cells = np.arange(self.rows * self.cols)
        if reference is not None:
            lives = [np.flatnonzero(_differs(f, reference[0])) for f in fields]
            if sum(len(live) for live in lives) <= _SPARSE * len(cells):
                # Few blocks differ from the reference: fetch just those.
                sparse = []
                for f, live in zip(fields, lives, strict=True):
                    sad = reference[1].ravel().copy()
                    sad[live] = self.sad_blocks(f.reshape(-1, 2)[live], live)
                    sparse.append(sad.reshape(self.rows, self.cols))
                return sparse
        span = 2 * self.margin + 1
        codes, where, present = [], [], []
        for f in fields:
            code = ((f[..., 1] + self.margin) * span + (f[..., 0] + self.margin)).ravel()
            live = cells if reference is None else np.flatnonzero(_differs(f, reference[0]))
            codes.append(code)
            where.append(live)
            present.append(np.bincount(code[live], minlength=span * span).astype(bool))
        # Per field, the cheaper way given the shifts already chosen; or shifts for all.
        covered = np.zeros(span * span, bool)
        by_shift: list[int] = []
        for i in sorted(range(len(fields)), key=lambda i: int(present[i].sum())):
            new = present[i] & ~covered
            if int(new.sum()) * _SHIFT_COST <= _GATHER_COST:
                covered |= new
                by_shift.append(i)
        union = np.logical_or.reduce(present)
        greedy = int(covered.sum()) * _SHIFT_COST + (len(fields) - len(by_shift)) * _GATHER_COST
        if int(union.sum()) * _SHIFT_COST < greedy:
            covered, by_shift = union, list(range(len(fields)))
        out: list[F32] = [np.empty(0, np.float32)] * len(fields)
        chosen = np.flatnonzero(covered)
        if len(chosen):
            index = np.zeros(span * span, np.intp)
            index[chosen] = np.arange(len(chosen))
            dy, dx = np.divmod(chosen, span)
            offsets = list(
                zip((dx - self.margin).tolist(), (dy - self.margin).tolist(), strict=True)
            )
            sads = self.sad_shifts(offsets).reshape(len(chosen), -1)
        for i, f in enumerate(fields):
            if i not in by_shift:
                out[i] = self.sad_of(self.warp(f.astype(np.float32)))
                continue
            if reference is None:
                out[i] = sads[index[codes[i]], cells].reshape(self.rows, self.cols)
                continue
            base = reference[1].ravel().copy()
            live = where[i]
            base[live] = sads[index[codes[i][live]], live]
            out[i] = base.reshape(self.rows, self.cols)
        return out


# Relative cost of one whole-frame shift (absdiff + block mean) against one per-block gather
# (map + remap + absdiff + block mean), measured with OpenCV on one core.
_SHIFT_COST = 1.0
_GATHER_COST = 5.0
_SPARSE = 0.3  # fraction of the blocks below which a few-block gather beats whole frames
_DIAMOND = ((1, 0), (-1, 0), (0, 1), (0, -1))  # +u, -u, +v, -v


def _clamp(vec: NDArray[np.generic], limit: int) -> I32:
    return np.asarray(np.minimum(np.maximum(vec, -limit), limit), dtype=np.int32)


def _differs(a: NDArray[np.generic], b: NDArray[np.generic]) -> NDArray[np.bool_]:
    """Per block, whether two (rows, cols, 2) fields differ (numpy's reductions over a last
    axis of two cost ten times this on block grids)."""
    return np.asarray((a[..., 0] != b[..., 0]) | (a[..., 1] != b[..., 1]))


def _chebyshev(a: I32, b: I32) -> I32:
    """Per block, max(|du|, |dv|) between two (rows, cols, 2) fields."""
    return np.asarray(
        np.maximum(np.abs(a[..., 0] - b[..., 0]), np.abs(a[..., 1] - b[..., 1])), np.int32
    )


def _resample_grid(field: F32, rows: int, cols: int) -> F32:
    """Nearest-block resampling of a (r, c, 2) per-block field onto a rows x cols grid (the
    parent of block r on the next coarser level is block r // 2)."""
    if field.shape[:2] == (rows, cols):
        return field
    r_idx = np.minimum((np.arange(rows) * field.shape[0]) // rows, field.shape[0] - 1)
    c_idx = np.minimum((np.arange(cols) * field.shape[1]) // cols, field.shape[1] - 1)
    return _f32(field[r_idx[:, None], c_idx[None, :]])


def _beyond(field: I32, centre: I32, reach: int, otherwise: I32) -> I32:
    """``field`` where it lies more than ``reach`` pixels (Chebyshev) from ``centre``, else
    ``otherwise``: candidates that a search around ``centre`` covers cost nothing then."""
    far = _chebyshev(field, centre) > reach
    return np.asarray(np.where(far[..., None], field, otherwise), np.int32)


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
    rows, cols = vec.shape[:2]
    padded = np.asarray(cv2.copyMakeBorder(vec, 1, 1, 1, 1, cv2.BORDER_REPLICATE), np.int32)
    best = vec.copy()
    best_d = np.ones((rows, cols), np.int32)
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = padded[1 + dy : 1 + dy + rows, 1 + dx : 1 + dx + cols]
        d = _chebyshev(nb, vec)
        more = d > best_d
        np.copyto(best_d, d, where=more)
        np.copyto(best, nb, where=more[..., None])
    return best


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
        np.copyto(best_sad, sad, where=better)
        np.copyto(best_vec, cand, where=better[..., None])


def _exhaustive(lv: _Level, radius: int) -> tuple[I32, F32, F32]:
    """Best integer vector of every block within ``radius`` (whole-frame shifts), its SAD and
    the sub-pixel vector from parabolas through the SAD surface around it."""
    side = 2 * radius + 1
    offsets = [(k % side - radius, k // side - radius) for k in range(side * side)]
    sads = lv.sad_shifts(offsets)
    arg = sads.argmin(axis=0)
    best = sads.min(axis=0)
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
    lv: _Level,
    vec: I32,
    steps: int,
    limit: int,
    alternatives: list[I32] | None = None,
) -> tuple[I32, F32, list[F32], NDArray[np.bool_]]:
    """Local refinement: up to ``steps`` moves to the lowest SAD of the 4-neighbour diamond.

    The first look also gives the SAD at ``vec`` itself, against which the ``alternatives``
    compete; a block that an alternative wins takes it unrefined. Returns the vectors, their
    SAD, the diamond's SADs of the last look and which blocks that look left in place (for
    those the diamond surrounds the final vector).
    """
    offsets = [(0, 0), *_DIAMOND]
    around = lv.sads_around(vec, offsets)
    sad = around[0]
    vec = vec.copy()
    frozen = np.zeros(sad.shape, bool)
    if alternatives:
        before = vec.copy()
        _select(vec, sad, alternatives, lv.sad_fields(alternatives, (before, around[0].copy())))
        frozen = _differs(vec, before)
    settled = np.ones(sad.shape, bool)
    side = list(around[1:])
    for step in range(steps):
        if step > 0:
            around = lv.sads_around(vec, offsets)
            side = list(around[1:])
        stack = np.stack([sad, *side])
        stack[1:, frozen] = np.inf
        arg = stack.argmin(axis=0)
        settled = (arg == 0) & ~frozen
        if not arg.any():
            break
        vec = _clamp(vec + np.array([(0, 0), *_DIAMOND], np.int32)[arg], limit)
        sad = stack.min(axis=0)
        frozen = np.zeros(sad.shape, bool)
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
    gxc: F32  # mean of gx * cur
    gyc: F32

    @property
    def lambda_min(self) -> F32:
        """Smaller eigenvalue: large only where the block has texture in two directions.

        An edge or a corrugated wall has a large gradient but a small lambda_min: its motion
        along itself is undetermined (the aperture problem), so it must not weigh much.
        """
        return _lambda_min(self.sxx, self.sxy, self.syy)


def _lambda_min(sxx: F32, sxy: F32, syy: F32) -> F32:
    """The smaller eigenvalue of [[sxx, sxy], [sxy, syy]], elementwise."""
    half_tr = 0.5 * (sxx + syy)
    disc = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy**2, 0.0))
    return _f32(np.maximum(half_tr - disc, 0.0))


def _texture_weight(lam: F32, cfg: FlowConfig) -> F32:
    """A block's weight for its texture: lambda_min against the configured floor."""
    return _f32(lam / (lam + cfg.texture_floor**2))


def _gradients(image: F32) -> tuple[F32, F32]:
    """Sobel gradients in grey levels per pixel."""
    gx = _f32(cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3, scale=0.125))
    gy = _f32(cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3, scale=0.125))
    return gx, gy


def _tensor(lv: _Level, gx: F32, gy: F32) -> _Tensor:
    """The structure tensor, and the means of gradient x current image that the Lucas-Kanade
    steps subtract their fetch's from (one pass fewer per step than the difference image)."""
    hp = lv.hp
    buf = np.empty((5 * hp, lv.wp), np.float32)
    for k, (a, b) in enumerate(((gx, gx), (gx, gy), (gy, gy), (gx, lv.cur), (gy, lv.cur))):
        cv2.multiply(a, b, dst=buf[k * hp : (k + 1) * hp])
    sxx, sxy, syy, gxc, gyc = lv.block_mean(buf)
    return _Tensor(sxx, sxy, syy, gxc, gyc)


def _lk_step(
    lv: _Level, gx: F32, gy: F32, t: _Tensor, warped: F32, *, ridge: float, clip: float
) -> tuple[F32, F32]:
    """One Lucas-Kanade step per block: the offset that explains what is left of the
    difference between the block and its match through the block's gradients.

    ``ridge`` (grey^2/px^2) is added to the tensor's diagonal: along an edge, or on a flat
    block, the step stays put instead of amplifying noise.
    """
    buf = np.empty((2 * lv.hp, lv.wp), np.float32)
    cv2.multiply(gx, warped, dst=buf[: lv.hp])
    cv2.multiply(gy, warped, dst=buf[lv.hp :])
    gxw, gyw = lv.block_mean(buf)
    bx = t.gxc - gxw  # mean of gx * (cur - warped)
    by = t.gyc - gyw
    a = t.sxx + ridge
    c = t.syy + ridge
    # Positive for any ridge > 0; in float32 an edge's rank-1 tensor can round it to zero.
    det = np.maximum(a * c - t.sxy * t.sxy, np.float32(1e-12))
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
    padded = _f32(cv2.copyMakeBorder(warped, 1, 1, 1, 1, cv2.BORDER_REPLICATE))
    return list(lv.sad_shifts(list(_DIAMOND), padded))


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


def _match_inside(shape: tuple[int, int], n: int, u: F32, v: F32) -> F32:
    """Fraction of each block's real pixels whose match in the previous frame is inside it.

    Whatever a vector fetches from outside the previous frame is edge replication, no evidence
    of motion: a block whose content entered the view has no match. ``u`` and ``v`` may carry
    leading axes (several fields at once).
    """
    h, w = shape
    x0, x1, y0, y1 = _block_bounds(h, w, n)
    # Overlap of [x0, x1) - u with [0, w), and the same in y, over the block's real area.
    wide = np.minimum(x1 - u, w) - np.maximum(x0 - u, 0.0)
    tall = np.minimum(y1 - v, h) - np.maximum(y0 - v, 0.0)
    return _f32(np.maximum(wide, 0.0) * np.maximum(tall, 0.0) / ((x1 - x0) * (y1 - y0)))


def _inside_weight(inside: F32) -> F32:
    """Full weight for a match wholly inside the previous frame, none once half of it is not."""
    return _f32(np.clip(2.0 * inside - 1.0, 0.0, 1.0))


def _push_pull(u: F32, v: F32, conf: F32) -> tuple[F32, F32, F32]:
    """Each block's vector as its trusted neighbourhood sees it: confidence-weighted means
    over a pyramid of ever larger neighbourhoods, the finest one with enough trust winning.

    Also returns the support of that estimate in [0, 1]: near 0 where no neighbourhood, up
    to the whole frame, holds a trusted block.
    """
    planes = cv2.merge([conf * u, conf * v, conf])
    pyramid = [planes]
    while min(pyramid[-1].shape[:2]) > 2:
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    est: F32 | None = None
    support: F32 | None = None
    for level in reversed(pyramid):
        wsum = level[..., 2:3]
        seen = wsum / (wsum + _SUPPORT_TRUST)
        if est is None or support is None:  # the coarsest: the weighted means
            est = _f32(level[..., :2] / np.maximum(wsum, 1e-6))
            support = seen
            continue
        size = level.shape[1::-1]
        up = cv2.resize(est, size, interpolation=cv2.INTER_LINEAR)
        up_support = cv2.resize(support, size, interpolation=cv2.INTER_LINEAR)[..., None]
        # trust * local mean + (1 - trust) * coarser estimate, trust = wsum / (wsum + T)
        est = _f32((level[..., :2] + _FILL_TRUST * up) / (wsum + _FILL_TRUST))
        support = _f32(seen + (1.0 - seen) * up_support)
    assert est is not None
    assert support is not None
    return est[..., 0], est[..., 1], support[..., 0]


_FILL_TRUST = 0.05  # mean weight over a neighbourhood at which its own mean counts half
_SUPPORT_TRUST = 0.002  # mean weight over a neighbourhood that supports a fill half
_RIDGE = 0.05  # grey^2/px^2 on the tensor's diagonal in the Lucas-Kanade steps
_FIRST_STEP_CLIP = 1.5  # px: the integer start is within a pixel; more is a failed step
_LATER_STEP_CLIP = 0.5


def _refine_gradient(
    lv: _Level, start: F32, sad: F32, warped: F32, steps: int
) -> tuple[F32, F32, list[F32], _Tensor]:
    """Lucas-Kanade refinement from the SAD match, checked by the SAD criterion.

    ``warped`` is the previous image fetched at ``start`` and ``sad`` its SAD. Each further
    step starts from a bilinear warp at the last estimate, and where that warp's SAD is not
    below the start's the block goes back to its start. Returns the sub-pixel vectors, the
    SAD of the last warp, the SADs one pixel around it and the block's structure tensor.
    """
    gx, gy = _gradients(lv.cur)
    tensor = _tensor(lv, gx, gy)
    centre = sad
    sub = start.copy()
    worse = np.zeros(sad.shape, bool)
    for step in range(steps):
        if step > 0:
            warped = lv.warp(sub, cv2.INTER_LINEAR)
            centre = lv.sad_of(warped)
            worse = centre > sad
            sub[worse] = start[worse]
            centre = np.minimum(centre, sad)
        clip = _FIRST_STEP_CLIP if step == 0 else _LATER_STEP_CLIP
        du, dv = _lk_step(lv, gx, gy, tensor, warped, ridge=_RIDGE, clip=clip)
        du[worse] = 0.0
        dv[worse] = 0.0
        sub[..., 0] += du
        sub[..., 1] += dv
    return sub, centre, _shifted_sads(lv, warped), tensor


def _alternative_sads(lv: _Level, vec: I32, sad: F32, alternatives: list[I32]) -> list[F32]:
    """SADs of the finest level's alternative fields; the zero field straight from ``still``."""
    out = []
    for f in alternatives:
        if not f.any():
            out.append(lv.sad_of(lv.still()))
        else:
            out.append(lv.sad_fields([f], (vec, sad))[0])
    return out


def _rewarp(lv: _Level, warped: F32, field: F32, won: NDArray[np.bool_]) -> F32:
    """The previous image fetched at ``field``, from the fetch that the blocks ``won`` by an
    (integer) alternative differ from: those blocks take their pixels from the previous image
    itself if they all took the zero vector, else from a fetch of just those blocks."""
    if not won.any():
        return warped
    if _differs(field, np.zeros_like(field))[won].any():
        cells = np.flatnonzero(won)
        r, c = np.divmod(cells, lv.cols)
        tiles = lv.fetch_blocks(field.reshape(-1, 2)[cells].astype(np.int32), cells)
        out = warped.copy()
        out.reshape(lv.rows, lv.n, lv.cols, lv.n)[r, :, c, :] = tiles
        return out
    mask = _per_pixel(won.astype(np.uint8), lv.n)
    return _f32(cv2.copyTo(lv.still(), mask, warped))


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
    if cfg.subpixel == "gradient":
        # The fetch at the parent's (integer) vectors serves its SAD and the first LK step.
        warped = lv.warp(vec.astype(np.float32))
        sad = lv.sad_of(warped)
        best = vec.copy()
        _select(best, sad, alternatives, _alternative_sads(lv, vec, sad, alternatives))
        warped = _rewarp(lv, warped, best.astype(np.float32), _differs(best, vec))
        sub, centre, side, tensor = _refine_gradient(
            lv, best.astype(np.float32), sad, warped, cfg.refine_iterations
        )
    else:
        vec, centre, side, settled = _diamond(lv, vec, cfg.refine_iterations, limit, alternatives)
        if not settled.all():  # the last step moved: the fit needs the diamond around it
            side = list(lv.sads_around(vec, list(_DIAMOND)))
        if cfg.subpixel == "none":
            sub = vec.astype(np.float32)
        else:
            sub = _subpixel_from_diamond(vec, centre, side, np.ones_like(settled), cfg.subpixel)
        tensor = _tensor(lv, *_gradients(lv.cur))
    return _weigh(sub, centre, side, tensor, cfg, shape=shape, n=lv.n)


def _weigh(
    sub: F32,
    centre: F32,
    side: list[F32],
    tensor: _Tensor,
    cfg: FlowConfig,
    *,
    shape: tuple[int, int],
    n: int,
) -> BlockFlow:
    """Weights of the finest level's vectors, and the fill of the blocks that weigh little."""
    # Texture: the smaller eigenvalue of the structure tensor (an edge has one large one).
    w_tex = _texture_weight(tensor.lambda_min, cfg)
    # Distinctness: how much the SAD rises around the minimum in the least-rising direction
    # (an edge only rises across itself). A block with a neighbour one pixel away lower than
    # its own vector is no minimum: it weighs nothing.
    lowest = np.minimum(np.minimum(side[0], side[1]), np.minimum(side[2], side[3]))
    rise = np.maximum(lowest - centre, 0.0)
    w_dist = rise / (rise + cfg.distinct_floor)
    conf = w_tex * w_dist * _real_fraction(shape, n)
    u, v = sub[..., 0], sub[..., 1]
    own = conf * _inside_weight(_match_inside(shape, n, u, v))
    if cfg.fill_below > 0:
        fu, fv, support = _push_pull(u, v, _f32(own))
        # Where no neighbourhood is trusted either (a frame of sky), the block keeps its own.
        keep = np.maximum(np.minimum(own * (1.0 / cfg.fill_below), 1.0), 1.0 - support)
        u = fu + keep * (u - fu)
        v = fv + keep * (v - fv)
        # New content can match anything: judge it by the neighbourhood's vector as well.
        inside = _match_inside(shape, n, np.stack([u, fu]), np.stack([v, fv])).min(axis=0)
    else:
        inside = _match_inside(shape, n, u, v)
    return BlockFlow(
        u=np.asarray(u, np.float32),
        v=np.asarray(v, np.float32),
        weight=np.asarray(conf * _inside_weight(inside), np.float32),
        sad=np.asarray(centre, np.float32),
        block_px=n,
        shape=shape,
        tensor=np.stack([tensor.sxx, tensor.sxy, tensor.syy], axis=-1),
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
    compared (squared differences, ``cv2.matchTemplate``); the match replaces the block's
    vector only where it is clearly better than the ego-motion's and a distinct minimum (an
    edge, or the horizon, matches all along itself: those keep their vector). A replaced
    block weighs what its texture says. Blocks within ``radius`` of no full window (at the
    frame's edge) are skipped.
    """
    if radius <= 0 or blocks.size == 0:
        return flow
    n = flow.block_px
    h, w = cur.shape
    cols = flow.u.shape[1]
    reach = radius + n
    padded = cv2.copyMakeBorder(prev, reach, reach, reach, reach, cv2.BORDER_REPLICATE)
    # Added to the best match: a perfect one (a flat edge matches perfectly all along itself,
    # up to the rounding of matchTemplate) must still beat the others by the ratios.
    floor = _RESCAN_FLOOR * n * n
    u, v, weight = flow.u.copy(), flow.v.copy(), flow.weight.copy()
    texture = None
    if flow.tensor is not None:
        t = flow.tensor
        texture = _texture_weight(_lambda_min(t[..., 0], t[..., 1], t[..., 2]), cfg)
    for k in blocks.tolist():
        r, c = divmod(int(k), cols)
        y0, x0 = r * n, c * n
        if y0 + n > h or x0 + n > w:
            continue  # a clipped edge block
        # Where the ego-motion says the block was, in the padded previous image.
        sx = round(x0 - float(predicted[r, c, 0])) + reach - radius
        sy = round(y0 - float(predicted[r, c, 1])) + reach - radius
        if sx < 0 or sy < 0 or sx + n + 2 * radius > w + 2 * reach:
            continue
        if sy + n + 2 * radius > h + 2 * reach:
            continue
        window = padded[sy : sy + n + 2 * radius, sx : sx + n + 2 * radius]
        ssd = cv2.matchTemplate(window, cur[y0 : y0 + n, x0 : x0 + n], cv2.TM_SQDIFF)
        _, _, (mx, my), _ = cv2.minMaxLoc(ssd)
        best = float(ssd[my, mx]) + floor
        # Within a pixel of the ego-motion's vector the finest level's refinement has looked
        # (and its rounding is no new motion): only a match beyond that is news.
        if max(abs(mx - radius), abs(my - radius)) <= _RESCAN_NEAR:
            continue
        ego = float(ssd[radius - 1 : radius + 2, radius - 1 : radius + 2].min())
        if not best < _RESCAN_GAIN * ego:
            continue
        if not (0 < mx < 2 * radius and 0 < my < 2 * radius):
            continue  # at the window's edge: the true minimum may lie beyond
        apart = ssd.copy()
        a = _RESCAN_APART
        apart[max(my - a, 0) : my + a + 1, max(mx - a, 0) : mx + a + 1] = np.inf
        if not best < _RESCAN_DISTINCT * float(apart.min()):
            continue
        at = float(ssd[my, mx])
        dx = _parabola(float(ssd[my, mx - 1]), at, float(ssd[my, mx + 1]))
        dy = _parabola(float(ssd[my - 1, mx]), at, float(ssd[my + 1, mx]))
        # The block at x0 was at sx + mx + dx - reach in the previous image.
        u[r, c] = x0 - (sx + mx + dx - reach)
        v[r, c] = y0 - (sy + my + dy - reach)
        if texture is not None:
            weight[r, c] = max(float(weight[r, c]), float(texture[r, c]))
    return replace(flow, u=u, v=v, weight=weight)


def _parabola(left: float, centre: float, right: float) -> float:
    """Offset of the minimum of the parabola through three equally spaced values, in [-0.5, 0.5]."""
    den = left - 2.0 * centre + right
    return float(np.clip(0.5 * (left - right) / den, -0.5, 0.5)) if den > 0 else 0.0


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
        pyr_cur.append(_f32(cv2.pyrDown(pyr_cur[-1])))
        pyr_prev.append(_f32(cv2.pyrDown(pyr_prev[-1])))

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
            radius = min(cfg.coarse_radius_px, limit)
            vec, sad, sub = _exhaustive(lv, radius)
            # What lies within the exhaustive window has been looked at already.
            zero = np.zeros_like(vec)
            alternatives = [_beyond(a, zero, radius, vec) for a in alternatives]
        else:
            vec = _clamp(np.rint(2.0 * _resample_grid(sub, lv.rows, lv.cols)), limit)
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
            return _finest(lv, vec, alternatives, cfg, shape=(h, w), limit=limit)
        if level == levels - 1:
            before = vec.copy()
            _select(vec, sad, alternatives, lv.sad_fields(alternatives, (before, sad.copy())))
            # A candidate that won a block brings no sub-pixel part of its own.
            sub = np.where(_differs(vec, before)[..., None], vec, sub)
        else:
            vec, sad, side, settled = _diamond(lv, vec, cfg.refine_radius_px, limit, alternatives)
            sub = _subpixel_from_diamond(vec, sad, side, settled, "parabola")
    raise AssertionError("unreachable: the loop returns on the finest level")
