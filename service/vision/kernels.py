"""Compiled kernels (numba): the block flow's search on each pyramid level, the growth of one
appearance seed into its spot, and the ego-motion's reweighted least squares.

Every block needs a handful of SADs at its own vectors and, on the finest level, two or three
Lucas-Kanade steps and the SADs one pixel around its final match: a few hundred arithmetic
operations on an 8 x 8 block. As whole-frame numpy/OpenCV passes that is ~40 calls whose
fixed cost, not their arithmetic, dominates at 320 x 240; one compiled pass over the blocks
does the same arithmetic with none of it, and releases the GIL while it runs (the event loop
and the HTTP endpoint stay responsive beside it). A spot's window is a few hundred pixels too,
and most seeds fail one of its tests early. The ego-motion fit solves the normal equations of a
few hundred blocks, 2-8 unknowns, a few times a frame: numpy's per-call cost again.

Each kernel's per-block work is one inlined function, called with the block's sizes as
constants for the whole 8 x 8 blocks of the default (``FULL``: the compiler unrolls and
vectorises their loops, half the time of the same loops over variable sizes) and as variables
for the partial blocks along the edges and for other block sizes.

The kernels compute what their docstrings say, per block: pixel sums in float32 (as the
whole-frame passes did, in another order), the per-block algebra in float64. They are not
Python loops. Compiled code is cached beside this module (or in ``NUMBA_CACHE_DIR``),
so only the first start after an install pays the compilation (a few seconds).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
I32 = NDArray[np.int32]

# The block side that the kernels compile with constant sizes (the loops unrolled and
# vectorised): the default. Other sizes take the same code with the sizes as variables.
FULL = 8


@numba.njit(cache=True, nogil=True, fastmath=True)
def _fetch(tile: F32, prev: F32, x: float, y: float, th: int, tw: int) -> None:
    """``prev`` sampled on the unit grid whose first pixel is at (x, y) into the first th x tw
    of ``tile``: bilinear, its edge replicated beyond its border (as OpenCV 5's cv2.remap with
    INTER_LINEAR and BORDER_REPLICATE and float maps). One sub-pixel offset serves the whole
    tile. A whole block's tile (``FULL`` a side) runs code compiled with that size (unrolled
    and vectorised)."""
    if th == FULL and tw == FULL:
        _fetch_body(tile, prev, x, y, FULL, FULL)
    else:
        _fetch_body(tile, prev, x, y, th, tw)


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _fetch_body(tile: F32, prev: F32, x: float, y: float, th: int, tw: int) -> None:
    """``_fetch``'s work, inlined with the sizes constant where they are."""
    h, w = prev.shape
    fx = np.floor(x)
    fy = np.floor(y)
    ax = x - fx
    ay = y - fy
    ix = int(fx)
    iy = int(fy)
    w00 = np.float32((1.0 - ax) * (1.0 - ay))
    w01 = np.float32(ax * (1.0 - ay))
    w10 = np.float32((1.0 - ax) * ay)
    w11 = np.float32(ax * ay)
    if ix >= 0 and iy >= 0 and ix + tw < w and iy + th < h:
        for i in range(th):
            for j in range(tw):
                tile[i, j] = (
                    w00 * prev[iy + i, ix + j]
                    + w01 * prev[iy + i, ix + j + 1]
                    + w10 * prev[iy + i + 1, ix + j]
                    + w11 * prev[iy + i + 1, ix + j + 1]
                )
        return
    for i in range(th):
        y0 = min(max(iy + i, 0), h - 1)
        y1 = min(max(iy + i + 1, 0), h - 1)
        for j in range(tw):
            x0 = min(max(ix + j, 0), w - 1)
            x1 = min(max(ix + j + 1, 0), w - 1)
            tile[i, j] = (
                w00 * prev[y0, x0] + w01 * prev[y0, x1] + w10 * prev[y1, x0] + w11 * prev[y1, x1]
            )


@numba.njit(cache=True, nogil=True, fastmath=True)
def _sad_at(cur: F32, prev: F32, x0: int, y0: int, ny: int, nx: int, u: int, v: int) -> float:
    """Mean |cur - prev displaced by the integer (u, v)| over a block's ny x nx real pixels.
    A whole ``FULL`` x ``FULL`` block runs code compiled with that size (unrolled and
    vectorised)."""
    if ny == FULL and nx == FULL:
        return _sad_body(cur, prev, x0, y0, FULL, FULL, u, v)
    return _sad_body(cur, prev, x0, y0, ny, nx, u, v)


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _sad_body(cur: F32, prev: F32, x0: int, y0: int, ny: int, nx: int, u: int, v: int) -> float:
    """``_sad_at``'s work, inlined with the sizes constant where they are."""
    h, w = prev.shape
    total = np.float32(0.0)
    if x0 - u >= 0 and y0 - v >= 0 and x0 - u + nx <= w and y0 - v + ny <= h:
        for i in range(ny):
            for j in range(nx):
                total += abs(cur[y0 + i, x0 + j] - prev[y0 - v + i, x0 - u + j])
        return np.float64(total) / (ny * nx)
    for i in range(ny):
        py = min(max(y0 + i - v, 0), h - 1)
        for j in range(nx):
            px = min(max(x0 + j - u, 0), w - 1)
            total += abs(cur[y0 + i, x0 + j] - prev[py, px])
    return np.float64(total) / (ny * nx)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _best_candidate(
    cur: F32,
    prev: F32,
    block: tuple[int, int, int, int],
    start: tuple[int, int, float],
    alternatives: I32,
    r: int,
    c: int,
) -> tuple[int, int, float, bool]:
    """The block's (x0, y0, nx, ny) vector of lowest SAD: ``start`` (u, v, its SAD) or an
    alternative (k, rows, cols, 2) below the best so far, in order; and whether one won."""
    x0, y0, nx, ny = block
    bu, bv, sad = start
    won = False
    for k in range(alternatives.shape[0]):
        au = int(alternatives[k, r, c, 0])
        av = int(alternatives[k, r, c, 1])
        if au == bu and av == bv:
            continue
        s = _sad_at(cur, prev, x0, y0, ny, nx, au, av)
        if s < sad:
            sad = s
            bu, bv = au, av
            won = True
    return bu, bv, sad, won


@numba.njit(cache=True, nogil=True, fastmath=True)
def refine_blocks(
    cur: F32,
    prev: F32,
    vec: I32,
    alternatives: I32,
    n: int,
    steps: int,
    ridge: float,
    first_clip: float,
    later_clip: float,
) -> tuple[F32, F32, F32, F32]:
    """The finest level of the block flow, block by block.

    ``cur`` is the current image padded to whole n x n blocks (its real part is ``prev``'s
    shape), ``prev`` the previous image, ``vec`` (rows, cols, 2) the parent level's integer
    vectors, ``alternatives`` (k, rows, cols, 2) integer candidate fields. Per block, over its
    real pixels, with its gradients and their means as ``block_tensor`` has them:

    1. the SAD at ``vec`` and at each alternative; the lowest wins (the first on a tie);
    2. ``steps`` Lucas-Kanade steps from the winner, the first clipped to ``first_clip`` px
       per axis, the later ones to ``later_clip``, with ``ridge`` on the tensor's diagonal;
       each later step starts from a bilinear fetch at the last estimate, and where that
       fetch's SAD is above the winner's the block goes back to the winner, the step not
       taken;
    3. the SAD of the last fetch (the one the last step started from; the winner's where it
       went back) and the SADs of the frame of last fetches shifted by a pixel, in the order
       +u, -u, +v, -v: exact inside each block, its one-pixel rim borrowing the neighbour's
       fetch (the same in a smooth field; the distinctness weights were tuned on this).

    Returns the sub-pixel vectors (rows, cols, 2), the SAD at the last fetch (no more than
    the winner's), the four SADs around it (4, rows, cols) and the blocks' means of the
    gradients' products (``block_tensor``'s).
    """
    h, w = prev.shape
    rows, cols = vec.shape[0], vec.shape[1]
    sub = np.empty((rows, cols, 2), np.float32)
    centre_out = np.empty((rows, cols), np.float32)
    side = np.empty((4, rows, cols), np.float32)
    means = np.empty((5, rows, cols), np.float32)
    tile = np.empty((n, n), np.float32)
    grad = np.empty((2, n, n), np.float32)
    warped = np.empty(cur.shape, np.float32)
    lk = (steps, ridge, first_clip, later_clip)
    for r in range(rows):
        for c in range(cols):
            x0, y0, nx, ny = _extent(r, c, n, h, w)
            if n == FULL and nx == FULL and ny == FULL:  # constant sizes: unrolled, vectorised
                _block_means(cur, grad, means, (r, c, x0, y0), FULL, FULL)
                su, sv, centre = _refine_block(
                    cur, prev, vec, alternatives, grad, means, tile, warped, lk,
                    (r, c, x0, y0), FULL, FULL, FULL,
                )  # fmt: skip
            else:
                _block_means(cur, grad, means, (r, c, x0, y0), nx, ny)
                su, sv, centre = _refine_block(
                    cur, prev, vec, alternatives, grad, means, tile, warped, lk,
                    (r, c, x0, y0), n, nx, ny,
                )  # fmt: skip
            sub[r, c, 0] = su
            sub[r, c, 1] = sv
            centre_out[r, c] = centre
    # The SADs one pixel around each block's last fetch: the fetch shifted by a pixel, so that
    # a block's rim borrows its neighbour's fetch (the same in a smooth field).
    for r in range(rows):
        for c in range(cols):
            x0, y0, nx, ny = _extent(r, c, n, h, w)
            if nx == FULL and ny == FULL:
                around = _rim_sads(cur, warped, x0, y0, FULL, FULL)
            else:
                around = _rim_sads(cur, warped, x0, y0, nx, ny)
            for k in range(4):
                side[k, r, c] = around[k]
    return sub, centre_out, side, means


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _refine_block(
    cur: F32,
    prev: F32,
    vec: I32,
    alternatives: I32,
    grad: F32,
    means: F32,
    tile: F32,
    warped: F32,
    lk: tuple[int, float, float, float],
    at: tuple[int, int, int, int],
    n: int,
    nx: int,
    ny: int,
) -> tuple[float, float, float]:
    """``refine_blocks``'s steps 1 and 2 for the block at (row, col, x0, y0) of ``at``, of
    ``nx`` x ``ny`` real pixels: its sub-pixel vector and the SAD of its last fetch, which
    goes into ``warped`` (n x n). Inlined, with the sizes constant where they are."""
    r, c, x0, y0 = at
    steps, ridge, first_clip, later_clip = lk
    count = ny * nx
    zero = np.float32(0.0)
    sxx = np.float64(means[0, r, c])
    sxy = np.float64(means[1, r, c])
    syy = np.float64(means[2, r, c])
    gxc = np.float64(means[3, r, c])
    gyc = np.float64(means[4, r, c])
    bu = int(vec[r, c, 0])
    bv = int(vec[r, c, 1])
    own = _sad_at(cur, prev, x0, y0, ny, nx, bu, bv)
    bu, bv, sad, _ = _best_candidate(cur, prev, (x0, y0, nx, ny), (bu, bv, own), alternatives, r, c)
    start_u = float(bu)
    start_v = float(bv)
    su = start_u
    sv = start_v
    centre = sad
    a11 = sxx + ridge
    a22 = syy + ridge
    det = max(a11 * a22 - sxy * sxy, 1e-12)
    worse = False
    for step in range(steps):
        _fetch(tile, prev, x0 - su, y0 - sv, n, n)
        worse = False
        if step > 0:
            total = zero
            for i in range(ny):
                for j in range(nx):
                    total += abs(cur[y0 + i, x0 + j] - tile[i, j])
            fetched = float(total) / count
            worse = fetched > sad
            if worse:  # back to the start, the step not taken
                su = start_u
                sv = start_v
                centre = sad
                continue
            centre = fetched
        bx = by = zero
        for i in range(ny):
            for j in range(nx):
                q = tile[i, j]
                bx += grad[0, i, j] * q
                by += grad[1, i, j] * q
        ex = gxc - np.float64(bx) / count  # mean of gx * (cur - fetched)
        ey = gyc - np.float64(by) / count
        clip = first_clip if step == 0 else later_clip
        du = -(a22 * ex - sxy * ey) / det
        dv = -(a11 * ey - sxy * ex) / det
        su += min(max(du, -clip), clip)
        sv += min(max(dv, -clip), clip)
    if steps == 0 or worse:
        _fetch(tile, prev, x0 - su, y0 - sv, n, n)
    for i in range(n):
        for j in range(n):
            warped[y0 + i, x0 + j] = tile[i, j]
    return su, sv, centre


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _rim_sads(
    cur: F32, warped: F32, x0: int, y0: int, nx: int, ny: int
) -> tuple[float, float, float, float]:
    """Mean |cur - warped shifted a pixel| over the block's real pixels: +u, -u, +v, -v."""
    hp, wp = cur.shape
    zero = np.float32(0.0)
    plus_u = minus_u = plus_v = minus_v = zero
    for i in range(ny):
        y = y0 + i
        up = max(y - 1, 0)
        down = min(y + 1, hp - 1)
        for j in range(nx):
            x = x0 + j
            p = cur[y, x]
            plus_u += abs(p - warped[y, max(x - 1, 0)])
            minus_u += abs(p - warped[y, min(x + 1, wp - 1)])
            plus_v += abs(p - warped[up, x])
            minus_v += abs(p - warped[down, x])
    count = nx * ny
    return (
        np.float64(plus_u) / count,
        np.float64(minus_u) / count,
        np.float64(plus_v) / count,
        np.float64(minus_v) / count,
    )


@numba.njit(cache=True, nogil=True)
def _parabola(minus: float, centre: float, plus: float) -> float:
    """Offset of the minimum of the parabola through three equally spaced values from the
    middle one, in [-0.5, 0.5]; 0 where they do not curve upwards."""
    den = minus - 2.0 * centre + plus
    if not den > 1e-6:
        return 0.0
    return min(max(0.5 * (minus - plus) / den, -0.5), 0.5)


@numba.njit(cache=True, nogil=True)
def _extent(r: int, c: int, n: int, h: int, w: int) -> tuple[int, int, int, int]:
    """A block's first pixel (x0, y0) and its real columns and rows (nx, ny)."""
    return c * n, r * n, min(n, w - c * n), min(n, h - r * n)


@numba.njit(cache=True, nogil=True, fastmath=True)
def search_blocks(
    cur: F32, prev: F32, n: int, radius: int, alternatives: I32
) -> tuple[I32, F32, F32]:
    """The coarsest level: per block, the integer vector of lowest SAD within ``radius``
    (the first in row-major order on a tie), then each alternative (k, rows, cols, 2) that is
    lower still.

    Returns the vectors (rows, cols, 2), their SADs and the sub-pixel vectors: where the
    window's own minimum won, plus the parabolas through the SADs around it (inside the
    window); where an alternative won, its integer vector.
    """
    h, w = prev.shape
    rows, cols = -(-h // n), -(-w // n)
    side = 2 * radius + 1
    vec = np.empty((rows, cols, 2), np.int32)
    sad_out = np.empty((rows, cols), np.float32)
    sub = np.empty((rows, cols, 2), np.float32)
    window = np.empty((side, side), np.float64)
    for r in range(rows):
        for c in range(cols):
            x0, y0, nx, ny = _extent(r, c, n, h, w)
            # Variable sizes (the coarsest level's few blocks: constant ones compile twice).
            bu, bv, best, su, sv = _search_block(
                cur, prev, window, radius, alternatives, (r, c, x0, y0), nx, ny
            )
            vec[r, c, 0] = bu
            vec[r, c, 1] = bv
            sad_out[r, c] = best
            sub[r, c, 0] = su
            sub[r, c, 1] = sv
    return vec, sad_out, sub


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _search_block(
    cur: F32,
    prev: F32,
    window: NDArray[np.float64],
    radius: int,
    alternatives: I32,
    at: tuple[int, int, int, int],
    nx: int,
    ny: int,
) -> tuple[int, int, float, float, float]:
    """``search_blocks`` for the block at (row, col, x0, y0) of ``at``, of ``nx`` x ``ny``
    real pixels: its vector, SAD and sub-pixel vector. Inlined, with the sizes constant where
    they are."""
    r, c, x0, y0 = at
    side = 2 * radius + 1
    best = -1.0  # no SAD yet (a SAD is never negative; fastmath assumes no inf)
    bi = bj = 0
    for i in range(side):
        for j in range(side):
            s = _sad_at(cur, prev, x0, y0, ny, nx, j - radius, i - radius)
            window[i, j] = s
            if best < 0.0 or s < best:
                best = s
                bi, bj = i, j
    bu, bv = bj - radius, bi - radius
    su, sv = float(bu), float(bv)
    if 0 < bj < side - 1:
        su += _parabola(window[bi, bj - 1], best, window[bi, bj + 1])
    if 0 < bi < side - 1:
        sv += _parabola(window[bi - 1, bj], best, window[bi + 1, bj])
    bu, bv, best, won = _best_candidate(
        cur, prev, (x0, y0, nx, ny), (bu, bv, best), alternatives, r, c
    )
    if won:  # a candidate brings no sub-pixel part of its own
        su, sv = float(bu), float(bv)
    return bu, bv, best, su, sv


@numba.njit(cache=True, nogil=True, fastmath=True)
def _around(
    cur: F32, prev: F32, block: tuple[int, int, int, int], u: int, v: int
) -> tuple[float, float, float, float]:
    """The block's (x0, y0, nx, ny) SADs one pixel from (u, v): +u, -u, +v, -v."""
    x0, y0, nx, ny = block
    return (
        _sad_at(cur, prev, x0, y0, ny, nx, u + 1, v),
        _sad_at(cur, prev, x0, y0, ny, nx, u - 1, v),
        _sad_at(cur, prev, x0, y0, ny, nx, u, v + 1),
        _sad_at(cur, prev, x0, y0, ny, nx, u, v - 1),
    )


@numba.njit(cache=True, nogil=True, fastmath=True)
def diamond_blocks(
    cur: F32, prev: F32, vec: I32, alternatives: I32, n: int, steps: int, limit: int
) -> tuple[I32, F32, F32, NDArray[np.bool_]]:
    """Local refinement, per block: the SAD at ``vec`` against each alternative
    (k, rows, cols, 2; the lowest wins, the first on a tie), then up to ``steps`` moves to
    the lowest SAD of the 4-neighbour diamond (vectors clamped to ``limit``; the centre
    wins a tie, then +u, -u, +v, -v). A block that an alternative won takes no first move.

    Returns the vectors (rows, cols, 2), their SADs, the SADs one pixel around them
    (4, rows, cols: +u, -u, +v, -v) and which blocks the last look left in place (for
    those the diamond surrounds a minimum).
    """
    h, w = prev.shape
    rows, cols = vec.shape[0], vec.shape[1]
    out = np.empty((rows, cols, 2), np.int32)
    sad_out = np.empty((rows, cols), np.float32)
    side = np.empty((4, rows, cols), np.float32)
    settled_out = np.empty((rows, cols), np.bool_)
    for r in range(rows):
        for c in range(cols):
            x0, y0, nx, ny = _extent(r, c, n, h, w)
            # Variable sizes: the intermediate levels (a quarter of the blocks, or fewer), and the
            # finest level's under a sub-pixel method other than "gradient" (not the default).
            bu, bv, sad, around, settled = _diamond_block(
                cur, prev, vec, alternatives, (steps, limit), (r, c, x0, y0), nx, ny
            )
            out[r, c, 0] = bu
            out[r, c, 1] = bv
            sad_out[r, c] = sad
            for k in range(4):
                side[k, r, c] = around[k]
            settled_out[r, c] = settled
    return out, sad_out, side, settled_out


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _diamond_block(
    cur: F32,
    prev: F32,
    vec: I32,
    alternatives: I32,
    moves: tuple[int, int],
    at: tuple[int, int, int, int],
    nx: int,
    ny: int,
) -> tuple[int, int, float, tuple[float, float, float, float], bool]:
    """``diamond_blocks`` for the block at (row, col, x0, y0) of ``at``, of ``nx`` x ``ny``
    real pixels, ``moves`` (steps, limit): its vector, SAD, the SADs around it and whether it
    settled. Inlined, with the sizes constant where they are."""
    r, c, x0, y0 = at
    steps, limit = moves
    bu = int(vec[r, c, 0])
    bv = int(vec[r, c, 1])
    own = _sad_at(cur, prev, x0, y0, ny, nx, bu, bv)
    bu, bv, sad, frozen = _best_candidate(
        cur, prev, (x0, y0, nx, ny), (bu, bv, own), alternatives, r, c
    )
    settled = not frozen  # with no look at all, whether it kept its own vector
    looked = False
    pu = mu = pv = mv = 0.0
    for step in range(steps):
        if frozen and step == 0:
            settled = False
            continue
        looked = True
        pu, mu, pv, mv = _around(cur, prev, (x0, y0, nx, ny), bu, bv)
        low = min(pu, mu, pv, mv)
        settled = not low < sad
        if settled:
            break
        if pu == low:
            bu += 1
        elif mu == low:
            bu -= 1
        elif pv == low:
            bv += 1
        else:
            bv -= 1
        bu = min(max(bu, -limit), limit)
        bv = min(max(bv, -limit), limit)
        sad = low
    if not (looked and settled):  # the last look moved it, or none was taken
        pu, mu, pv, mv = _around(cur, prev, (x0, y0, nx, ny), bu, bv)
    return bu, bv, sad, (pu, mu, pv, mv), settled


@numba.njit(cache=True, nogil=True, fastmath=True)
def block_tensor(cur: F32, n: int, h: int, w: int) -> F32:
    """Per block of the h x w image's real pixels (``cur`` may be padded beyond them), the
    means of gx*gx, gx*gy, gy*gy, gx*cur and gy*cur: (5, rows, cols), gx and gy the Sobel
    gradients of ``cur`` (3 x 3, grey levels per pixel, its edge reflected as cv2.Sobel's
    BORDER_REFLECT_101), computed block by block (no gradient image is stored)."""
    rows, cols = -(-h // n), -(-w // n)
    out = np.empty((5, rows, cols), np.float32)
    grad = np.empty((2, n, n), np.float32)
    for r in range(rows):
        for c in range(cols):
            x0, y0, nx, ny = _extent(r, c, n, h, w)
            if nx == FULL and ny == FULL:  # constant sizes: unrolled, vectorised
                _block_means(cur, grad, out, (r, c, x0, y0), FULL, FULL)
            else:
                _block_means(cur, grad, out, (r, c, x0, y0), nx, ny)
    return out


@numba.njit(cache=True, nogil=True)
def _reflect101(i: int, size: int) -> int:
    """Any index reflected into [0, size) about the edge pixels (BORDER_REFLECT_101)."""
    if size == 1:
        return 0
    while i < 0 or i >= size:
        i = -i if i < 0 else 2 * size - 2 - i
    return i


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _block_means(
    cur: F32, grad: F32, means: F32, at: tuple[int, int, int, int], nx: int, ny: int
) -> None:
    """The block at (row, col, x0, y0) of ``at``: its Sobel gradients into ``grad`` (2, n, n)
    and the means of gx*gx, gx*gy, gy*gy, gx*cur and gy*cur over its ``nx`` x ``ny`` real
    pixels into ``means`` (5, rows, cols)."""
    r, c, x0, y0 = at
    hp, wp = cur.shape
    eighth = np.float32(0.125)
    two = np.float32(2.0)
    sxx = sxy = syy = gxc = gyc = np.float32(0.0)
    for i in range(ny):
        y = y0 + i
        up = _reflect101(y - 1, hp)
        down = _reflect101(y + 1, hp)
        for j in range(nx):
            x = x0 + j
            left = _reflect101(x - 1, wp)
            right = _reflect101(x + 1, wp)
            a = eighth * (
                (cur[up, right] - cur[up, left])
                + two * (cur[y, right] - cur[y, left])
                + (cur[down, right] - cur[down, left])
            )
            b = eighth * (
                (cur[down, left] - cur[up, left])
                + two * (cur[down, x] - cur[up, x])
                + (cur[down, right] - cur[up, right])
            )
            grad[0, i, j] = a
            grad[1, i, j] = b
            p = cur[y, x]
            sxx += a * a
            sxy += a * b
            syy += b * b
            gxc += a * p
            gyc += b * p
    count = nx * ny
    means[0, r, c] = np.float64(sxx) / count
    means[1, r, c] = np.float64(sxy) / count
    means[2, r, c] = np.float64(syy) / count
    means[3, r, c] = np.float64(gxc) / count
    means[4, r, c] = np.float64(gyc) / count


# --- the block flow between its levels: candidate fields and weights ---------------------------
# Elementwise passes over the grid of blocks (1200 at 320 x 240): numpy's per-call cost is most
# of theirs. The same arithmetic, in the same precision and order, to the bit.


@numba.njit(cache=True, nogil=True)
def grid_vectors(field: F32, rows: int, cols: int, factor: float, limit: int) -> I32:
    """A per-block (r, c, 2) field resampled onto a rows x cols grid (the nearest block: the
    parent of block r on the next coarser level is block r // 2 there), times ``factor``
    (float32), rounded half to even and clamped to +-``limit``: integer vectors."""
    fr, fc = field.shape[0], field.shape[1]
    out = np.empty((rows, cols, 2), np.int32)
    f = np.float32(factor)
    for r in range(rows):
        sr = min((r * fr) // rows, fr - 1)
        for c in range(cols):
            sc = min((c * fc) // cols, fc - 1)
            for k in range(2):
                value = np.rint(field[sr, sc, k] * f)
                out[r, c, k] = int(min(max(value, -limit), limit))
    return out


@numba.njit(cache=True, nogil=True)
def beyond(field: I32, centre: I32, reach: int, otherwise: I32) -> I32:
    """``field`` where it lies more than ``reach`` (Chebyshev) from ``centre``, else
    ``otherwise`` (all (rows, cols, 2))."""
    rows, cols = field.shape[0], field.shape[1]
    out = np.empty((rows, cols, 2), np.int32)
    for r in range(rows):
        for c in range(cols):
            d = max(abs(field[r, c, 0] - centre[r, c, 0]), abs(field[r, c, 1] - centre[r, c, 1]))
            src = field if d > reach else otherwise
            out[r, c, 0] = src[r, c, 0]
            out[r, c, 1] = src[r, c, 1]
    return out


@numba.njit(cache=True, nogil=True)
def odd_neighbour(vec: I32) -> I32:
    """Per block, the 4-neighbour vector (up, down, left, right; the edge replicated) most
    different (Chebyshev) from its own, where that is by more than a pixel; the first on a
    tie; elsewhere the block's own."""
    rows, cols = vec.shape[0], vec.shape[1]
    out = np.empty((rows, cols, 2), np.int32)
    for r in range(rows):
        for c in range(cols):
            bu, bv = vec[r, c, 0], vec[r, c, 1]
            best_d = 1
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                nr = min(max(r + dr, 0), rows - 1)
                nc = min(max(c + dc, 0), cols - 1)
                nu, nv = vec[nr, nc, 0], vec[nr, nc, 1]
                d = max(abs(nu - vec[r, c, 0]), abs(nv - vec[r, c, 1]))
                if d > best_d:
                    best_d = d
                    bu, bv = nu, nv
            out[r, c, 0] = bu
            out[r, c, 1] = bv
    return out


@numba.njit(cache=True, nogil=True)
def parabola_subpixel(vec: I32, sad: F32, side: F32, settled: NDArray[np.bool_]) -> F32:
    """The integer vectors plus, where ``settled``, the offset of the parabola's minimum
    through the SADs one pixel around (``side``: +u, -u, +v, -v), in [-0.5, 0.5] and 0 where
    they do not curve upwards (float32)."""
    rows, cols = vec.shape[0], vec.shape[1]
    out = np.empty((rows, cols, 2), np.float32)
    two = np.float32(2.0)
    half = np.float32(0.5)
    flat = np.float32(1e-6)
    for r in range(rows):
        for c in range(cols):
            for k in range(2):
                value = np.float32(vec[r, c, k])
                if settled[r, c]:
                    plus, minus = side[2 * k, r, c], side[2 * k + 1, r, c]
                    den = minus - two * sad[r, c] + plus
                    off = np.float32(0.0)
                    if den > flat:
                        off = min(max(half * (minus - plus) / den, -half), half)
                    value += off
                out[r, c, k] = value
    return out


@numba.njit(cache=True, nogil=True)
def _eigenvalues(
    sxx: np.float32, sxy: np.float32, syy: np.float32
) -> tuple[np.float32, np.float32]:
    """lambda_max and lambda_min (not below 0) of [[sxx, sxy], [sxy, syy]], in float32."""
    zero = np.float32(0.0)
    half_tr = np.float32(0.5) * (sxx + syy)
    d = sxx - syy
    disc = np.sqrt(max(np.float32(0.25) * (d * d) + sxy * sxy, zero))
    return half_tr + disc, max(half_tr - disc, zero)


@numba.njit(cache=True, nogil=True)
def principal_axes(tensor: F32) -> F32:
    """(4, rows, cols): lambda_max, lambda_min and the unit eigenvector (ex, ey) of
    lambda_max of each block's [[sxx, sxy], [sxy, syy]] (``tensor``: rows, cols, 3), (1, 0)
    where the tensor is isotropic. In float32, as numpy's elementwise expression gives it."""
    rows, cols = tensor.shape[0], tensor.shape[1]
    out = np.empty((4, rows, cols), np.float32)
    for r in range(rows):
        for c in range(cols):
            lam_max, lam_min, ex, ey = _axes(tensor[r, c, 0], tensor[r, c, 1], tensor[r, c, 2])
            out[0, r, c] = lam_max
            out[1, r, c] = lam_min
            out[2, r, c] = ex
            out[3, r, c] = ey
    return out


@numba.njit(cache=True, nogil=True)
def _axes(
    sxx: np.float32, sxy: np.float32, syy: np.float32
) -> tuple[np.float32, np.float32, np.float32, np.float32]:
    """lambda_max, lambda_min and the unit eigenvector (ex, ey) of lambda_max of
    [[sxx, sxy], [sxy, syy]], (1, 0) where it is isotropic; in float32."""
    lam_max, lam_min = _eigenvalues(sxx, sxy, syy)
    ex, ey = sxy, lam_max - sxx
    norm = np.hypot(ex, ey)
    if norm < np.float32(1e-9):
        return lam_max, lam_min, np.float32(1.0), np.float32(0.0)
    return lam_max, lam_min, ex / norm, ey / norm


@numba.njit(cache=True, nogil=True)
def edge_blocks(
    tensor: F32,
    u: F32,
    v: F32,
    weight: F32,
    frac: F32,
    inside: F32,
    limits: tuple[float, float, float, float],
) -> tuple[NDArray[np.intp], F32, F32, F32, F32]:
    """The inner blocks (not the outermost ring) whose ``weight`` is under ``below`` and whose
    texture (``tensor``'s principal axes, as ``principal_axes`` gives them) is an edge:
    lambda_min under ``anisotropy`` times lambda_max, and lambda_max / (lambda_max + ``floor2``)
    times ``frac`` times ``inside`` at least ``least``, their vector (``u``, ``v``) finite.
    ``limits`` is (below, anisotropy, floor2, least).

    Returns their flat grid indices (row by row), the unit normal (ex, ey), their vector's
    component along it and that weight; in float32, as numpy's elementwise expressions give
    them (the limits taken as float32, as numpy takes a Python float beside a float32 array).
    """
    below = np.float32(limits[0])
    anisotropy = np.float32(limits[1])
    floor2 = np.float32(limits[2])
    least = np.float32(limits[3])
    rows, cols = weight.shape
    flat = np.empty(rows * cols, np.intp)
    ex_out = np.empty(rows * cols, np.float32)
    ey_out = np.empty(rows * cols, np.float32)
    normal = np.empty(rows * cols, np.float32)
    wt = np.empty(rows * cols, np.float32)
    k = 0
    for r in range(1, rows - 1):
        for c in range(1, cols - 1):
            lam_max, lam_min, ex, ey = _axes(tensor[r, c, 0], tensor[r, c, 1], tensor[r, c, 2])
            w = lam_max / (lam_max + floor2) * frac[r, c] * inside[r, c]
            bu, bv = u[r, c], v[r, c]
            if not (
                weight[r, c] < below
                and lam_min < anisotropy * lam_max
                and w >= least
                and np.isfinite(bu)
                and np.isfinite(bv)
            ):
                continue
            flat[k] = r * cols + c
            ex_out[k] = ex
            ey_out[k] = ey
            normal[k] = ex * bu + ey * bv
            wt[k] = w
            k += 1
    return flat[:k].copy(), ex_out[:k].copy(), ey_out[:k].copy(), normal[:k].copy(), wt[:k].copy()


@numba.njit(cache=True, nogil=True)
def aperture_speed(ru: F32, rv: F32, tensor: F32, floor: float, scale: F32) -> F32:
    """Per block, the residual (``ru, rv``) speed with its component along the block's weak
    texture direction (``tensor``'s principal axes, as ``principal_axes`` gives them) scaled
    by sqrt(lambda_min / lambda_max), not below sqrt(``floor``), times ``scale``; in float32,
    as numpy's elementwise expression gives it."""
    rows, cols = ru.shape
    out = np.empty((rows, cols), np.float32)
    tiny, least = np.float32(1e-9), np.float32(floor)
    for r in range(rows):
        for c in range(cols):
            lam_max, lam_min, ex, ey = _axes(tensor[r, c, 0], tensor[r, c, 1], tensor[r, c, 2])
            across = ru[r, c] * ex + rv[r, c] * ey
            along = rv[r, c] * ex - ru[r, c] * ey
            ratio = max(lam_min / max(lam_max, tiny), least)
            out[r, c] = np.sqrt(across * across + ratio * along * along) * scale[r, c]
    return out


@numba.njit(cache=True, nogil=True)
def block_confidence(
    means: F32, centre: F32, side: F32, frac: F32, texture_sq: float, distinct: float
) -> F32:
    """Per block, the weight of its vector for its texture and for how distinct its SAD
    minimum is, times ``frac`` (float32): lambda_min / (lambda_min + ``texture_sq``) of the
    structure tensor (``means``' first three planes: gx gx, gx gy, gy gy) times
    rise / (rise + ``distinct``), the rise of the lowest SAD around (``side``, 4 planes) over
    ``centre`` (0 where one around is lower)."""
    rows, cols = centre.shape
    out = np.empty((rows, cols), np.float32)
    zero = np.float32(0.0)
    floor_t = np.float32(texture_sq)
    floor_d = np.float32(distinct)
    for r in range(rows):
        for c in range(cols):
            sxx, sxy, syy = means[0, r, c], means[1, r, c], means[2, r, c]
            lam = _eigenvalues(sxx, sxy, syy)[1]
            w_tex = lam / (lam + floor_t)
            lowest = min(side[0, r, c], side[1, r, c], side[2, r, c], side[3, r, c])
            rise = max(lowest - centre[r, c], zero)
            out[r, c] = w_tex * (rise / (rise + floor_d)) * frac[r, c]
    return out


@numba.njit(cache=True, nogil=True)
def fill_in(u: F32, v: F32, fu: F32, fv: F32, own: F32, support: F32, gain: float) -> F32:
    """(2, rows, cols): each block's vector (``u``, ``v``) blended with its neighbourhood's
    (``fu``, ``fv``) by how much it keeps its own: min(``own`` * ``gain``, 1), but at least
    1 - ``support`` (where no neighbourhood is trusted either). In float32."""
    rows, cols = u.shape
    out = np.empty((2, rows, cols), np.float32)
    g = np.float32(gain)
    one = np.float32(1.0)
    for r in range(rows):
        for c in range(cols):
            keep = max(min(own[r, c] * g, one), one - support[r, c])
            out[0, r, c] = fu[r, c] + keep * (u[r, c] - fu[r, c])
            out[1, r, c] = fv[r, c] + keep * (v[r, c] - fv[r, c])
    return out


@numba.njit(cache=True, nogil=True)
def _pyr_down(src: F32) -> F32:
    """cv2.pyrDown of a (h, w, k) float32 image: the 5 x 5 binomial filter
    ([1 4 6 4 1] / 16 each way, the edge reflected), every other pixel; (h + 1) // 2 x
    (w + 1) // 2."""
    h, w, k = src.shape
    oh, ow = (h + 1) // 2, (w + 1) // 2
    taps = (1.0, 4.0, 6.0, 4.0, 1.0)
    rows = np.empty((h, ow, k), np.float32)
    for y in range(h):
        for x in range(ow):
            for q in range(k):
                total = 0.0
                for t in range(5):
                    total += taps[t] * src[y, _reflect101(2 * x + t - 2, w), q]
                rows[y, x, q] = total
    out = np.empty((oh, ow, k), np.float32)
    for y in range(oh):
        for x in range(ow):
            for q in range(k):
                total = 0.0
                for t in range(5):
                    total += taps[t] * rows[_reflect101(2 * y + t - 2, h), x, q]
                out[y, x, q] = total / 256.0
    return out


@numba.njit(cache=True, nogil=True)
def _linear_tap(d: int, src_n: int, dst_n: int) -> tuple[int, int, float]:
    """cv2.resize's bilinear sampling along one axis: the source pixels (i, i + 1, clamped)
    and the weight of the second for destination pixel ``d`` (pixel centres aligned)."""
    f = (d + 0.5) * (src_n / dst_n) - 0.5
    i = int(np.floor(f))
    f -= i
    if i < 0:
        i, f = 0, 0.0
    if i >= src_n - 1:
        i, f = src_n - 1, 0.0
    return i, min(i + 1, src_n - 1), f


@numba.njit(cache=True, nogil=True)
def push_pull(planes: F32, fill_trust: float, support_trust: float) -> tuple[F32, F32]:
    """The confidence-weighted means of a (rows, cols, 3) field of planes (weight * u,
    weight * v, weight) over a pyramid of ever larger neighbourhoods (cv2.pyrDown's, down to
    2 pixels), the finest with enough weight winning: from the coarsest level's weighted means
    up, each level's estimate is (its sums + ``fill_trust`` times the coarser estimate,
    bilinearly upsampled) / (its weight + ``fill_trust``). Returns the estimate (rows, cols, 2)
    and its support (rows, cols) in [0, 1], with seen = weight / (weight + ``support_trust``)
    per level: seen + (1 - seen) times the coarser support."""
    pyramid = [planes]
    while min(pyramid[-1].shape[0], pyramid[-1].shape[1]) > 2:
        pyramid.append(_pyr_down(pyramid[-1]))
    top = pyramid[-1]
    h, w = top.shape[0], top.shape[1]
    est = np.empty((h, w, 2), np.float32)
    support = np.empty((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            wsum = top[y, x, 2]
            est[y, x, 0] = top[y, x, 0] / max(wsum, 1e-6)
            est[y, x, 1] = top[y, x, 1] / max(wsum, 1e-6)
            support[y, x] = wsum / (wsum + support_trust)
    for lv in range(len(pyramid) - 2, -1, -1):
        level = pyramid[lv]
        fh, fw = level.shape[0], level.shape[1]
        ch, cw = est.shape[0], est.shape[1]
        finer = np.empty((fh, fw, 2), np.float32)
        finer_support = np.empty((fh, fw), np.float32)
        for y in range(fh):
            y0, y1, fy = _linear_tap(y, ch, fh)
            for x in range(fw):
                x0, x1, fx = _linear_tap(x, cw, fw)
                wsum = level[y, x, 2]
                seen = wsum / (wsum + support_trust)
                for q in range(2):
                    up = (1.0 - fy) * ((1.0 - fx) * est[y0, x0, q] + fx * est[y0, x1, q]) + fy * (
                        (1.0 - fx) * est[y1, x0, q] + fx * est[y1, x1, q]
                    )
                    finer[y, x, q] = (level[y, x, q] + fill_trust * up) / (wsum + fill_trust)
                up_s = (1.0 - fy) * ((1.0 - fx) * support[y0, x0] + fx * support[y0, x1]) + fy * (
                    (1.0 - fx) * support[y1, x0] + fx * support[y1, x1]
                )
                finer_support[y, x] = seen + (1.0 - seen) * up_s
        est, support = finer, finer_support
    return est, support


@numba.njit(cache=True, nogil=True)
def inside_weight(u: F32, v: F32, n: int, height: int, width: int) -> F32:
    """Per block of the height x width image, the weight of its match by how much of it lies
    inside the previous frame: the fraction of its real pixels whose match (x - (u, v)) is
    inside, f, as min(max(2 f - 1, 0), 1) (float32): full wholly inside, none at half."""
    rows, cols = u.shape
    out = np.empty((rows, cols), np.float32)
    w = np.float32(width)
    h = np.float32(height)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    two = np.float32(2.0)
    for r in range(rows):
        y0 = np.float32(r * n)
        y1 = min(y0 + np.float32(n), h)
        for c in range(cols):
            x0 = np.float32(c * n)
            x1 = min(x0 + np.float32(n), w)
            du, dv = u[r, c], v[r, c]
            wide = min(x1 - du, w) - max(x0 - du, zero)
            tall = min(y1 - dv, h) - max(y0 - dv, zero)
            f = max(wide, zero) * max(tall, zero) / ((x1 - x0) * (y1 - y0))
            out[r, c] = min(max(two * f - one, zero), one)
    return out


# --- the ego-motion fit: residuals and iteratively reweighted least squares -------------------

# The models by number of parameters (``fit_model``'s ``params``): 2 translation, 4 similarity,
# 6 affine, 8 homography.


@numba.njit(cache=True, nogil=True)
def model_residuals(
    hs: NDArray[np.float64],
    nx: NDArray[np.float64],
    ny: NDArray[np.float64],
    npx: NDArray[np.float64],
    npy: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(k, n) distance between where each of the k models ``hs`` (k, 3, 3) maps the points
    (``nx``, ``ny``) and where they were (``npx``, ``npy``); a denominator within 1e-9 of zero
    counts as 1e-9."""
    k, n = hs.shape[0], nx.size
    out = np.empty((k, n), np.float64)
    for m in range(k):
        h = hs[m]
        for i in range(n):
            x, y = nx[i], ny[i]
            den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
            if not abs(den) > 1e-9:
                den = 1e-9
            ex = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den - npx[i]
            ey = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den - npy[i]
            out[m, i] = np.hypot(ex, ey)
    return out


@numba.njit(cache=True, nogil=True)
def _rows(
    params: int,
    x: float,
    y: float,
    px: float,
    py: float,
    rx: NDArray[np.float64],
    ry: NDArray[np.float64],
) -> tuple[float, float]:
    """The two rows (``rx``, ``ry``, filled) and right-hand sides of one point's equations
    current -> previous; the homography linearised as px (h7 x + h8 y + 1) = h1 x + h2 y + h3."""
    rx[:] = 0.0
    ry[:] = 0.0
    if params == 2:
        rx[0] = 1.0
        ry[1] = 1.0
        return px - x, py - y
    if params == 4:
        rx[0], rx[1], rx[2] = x, -y, 1.0
        ry[0], ry[1], ry[3] = y, x, 1.0
        return px, py
    rx[0], rx[1], rx[2] = x, y, 1.0
    ry[3], ry[4], ry[5] = x, y, 1.0
    if params == 8:
        rx[6], rx[7] = -x * px, -y * px
        ry[6], ry[7] = -x * py, -y * py
    return px, py


@numba.njit(cache=True, nogil=True)
def _solve_in_place(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Solve ``a`` p = ``b`` by Gaussian elimination with partial pivoting (as LAPACK's gesv),
    leaving p in ``b``; False when a pivot is zero or the solution is not finite."""
    p = b.size
    for col in range(p):
        pivot = col
        for r in range(col + 1, p):
            if abs(a[r, col]) > abs(a[pivot, col]):
                pivot = r
        if a[pivot, col] == 0.0:
            return False
        if pivot != col:
            for c in range(p):
                a[col, c], a[pivot, c] = a[pivot, c], a[col, c]
            b[col], b[pivot] = b[pivot], b[col]
        for r in range(col + 1, p):
            f = a[r, col] / a[col, col]
            for c in range(col, p):
                a[r, c] -= f * a[col, c]
            b[r] -= f * b[col]
    for r in range(p - 1, -1, -1):
        total = b[r]
        for c in range(r + 1, p):
            total -= a[r, c] * b[c]
        b[r] = total / a[r, r]
    return bool(np.isfinite(b).all())


@numba.njit(cache=True, nogil=True)
def _matrix(params: int, q: NDArray[np.float64]) -> NDArray[np.float64]:
    h = np.eye(3)
    if params == 2:
        h[0, 2], h[1, 2] = q[0], q[1]
    elif params == 4:
        h[0, 0], h[0, 1], h[0, 2] = q[0], -q[1], q[2]
        h[1, 0], h[1, 1], h[1, 2] = q[1], q[0], q[3]
    else:
        h[0, 0], h[0, 1], h[0, 2] = q[0], q[1], q[2]
        h[1, 0], h[1, 1], h[1, 2] = q[3], q[4], q[5]
        if params == 8:
            h[2, 0], h[2, 1] = q[6], q[7]
    return h


@numba.njit(cache=True, nogil=True)
def _map_point(h: NDArray[np.float64], x: float, y: float) -> tuple[float, float]:
    """Where the model ``h`` maps (``x``, ``y``); a denominator within 1e-9 of zero counts as
    1e-9."""
    den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    if not abs(den) > 1e-9:
        den = 1e-9
    return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den


@numba.njit(cache=True, nogil=True)
def spread_score(
    agree: NDArray[np.bool_], flat: NDArray[np.intp], rows: int, cols: int, cells: int
) -> NDArray[np.float64]:
    """Per hypothesis (row of ``agree``: hypotheses x blocks, the blocks at flat indices
    ``flat`` of a rows x cols grid), the agreeing blocks counted at most an even share
    (max(2, ceil(blocks / cells^2))) in each cell of a cells x cells grid over the frame, plus
    1e-3 times the plain count (ties go to it)."""
    k, m = agree.shape
    cap = max(2, -(-m // (cells * cells)))
    cell = np.empty(m, np.intp)
    for b in range(m):
        cell[b] = ((flat[b] // cols) * cells // rows) * cells + (flat[b] % cols) * cells // cols
    counts = np.zeros(cells * cells, np.int64)
    out = np.empty(k, np.float64)
    for h in range(k):
        counts[:] = 0
        plain = 0
        for b in range(m):
            if agree[h, b]:
                counts[cell[b]] += 1
                plain += 1
        capped = 0
        for q in range(cells * cells):
            capped += min(counts[q], cap)
        out[h] = capped + 1e-3 * plain
    return out


@numba.njit(cache=True, nogil=True)
def three_point_affines(
    nx: NDArray[np.float64],
    ny: NDArray[np.float64],
    npx: NDArray[np.float64],
    npy: NDArray[np.float64],
    picks: NDArray[np.intp],
    min_det: float,
) -> NDArray[np.float64]:
    """(k, 3, 3): per row of ``picks`` (three block indices), the affine map of the three
    blocks (``nx``, ``ny``) onto where they were (``npx``, ``npy``), for the samples whose
    matrix of rows (x, y, 1) has a determinant above ``min_det`` in magnitude (a near-
    collinear sample fixes nothing), in order. Gaussian elimination with partial pivoting,
    as LAPACK's solver."""
    out = np.zeros((picks.shape[0], 3, 3), np.float64)
    a = np.empty((3, 3), np.float64)
    b = np.empty((3, 2), np.float64)
    k = 0
    for s in range(picks.shape[0]):
        for i in range(3):
            j = picks[s, i]
            a[i, 0], a[i, 1], a[i, 2] = nx[j], ny[j], 1.0
            b[i, 0], b[i, 1] = npx[j], npy[j]
        det = 1.0
        for col in range(3):
            pivot = col
            for i in range(col + 1, 3):
                if abs(a[i, col]) > abs(a[pivot, col]):
                    pivot = i
            if pivot != col:
                det = -det
                for q in range(3):
                    a[col, q], a[pivot, q] = a[pivot, q], a[col, q]
                for q in range(2):
                    b[col, q], b[pivot, q] = b[pivot, q], b[col, q]
            det *= a[col, col]
            if a[col, col] == 0.0:
                break
            for i in range(col + 1, 3):
                f = a[i, col] / a[col, col]
                for q in range(col, 3):
                    a[i, q] -= f * a[col, q]
                for q in range(2):
                    b[i, q] -= f * b[col, q]
        if not abs(det) > min_det:
            continue
        for q in range(2):  # back substitution: the x row, then the y row of the affine
            for i in range(2, -1, -1):
                total = b[i, q]
                for j in range(i + 1, 3):
                    total -= a[i, j] * out[k, q, j]
                out[k, q, i] = total / a[i, i]
        out[k, 2, 2] = 1.0
        k += 1
    return out[:k]


@numba.njit(cache=True, nogil=True)
def model_flow(
    h: NDArray[np.float64], xs: NDArray[np.float64], ys: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The flow (x - h(x), y - h(y)) the model ``h`` predicts at the points (``xs``, ``ys``:
    1-D, as long), in numpy's order of operations (the same values as its whole-array
    expression, without its per-call cost on a few points)."""
    u = np.empty(xs.size, np.float64)
    v = np.empty(xs.size, np.float64)
    for i in range(xs.size):
        x = xs[i]
        y = ys[i]
        den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        u[i] = x - (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den
        v[i] = y - (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den
    return u, v


@numba.njit(cache=True, nogil=True)
def local_change(
    h: NDArray[np.float64], pts: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """At each point (n, 2), how the map ``h`` changes the image there: the log of its
    Jacobian's determinant, square-rooted (the log of the change of size), and the turn of
    the Jacobian, degrees; the Jacobian from the map's images of the point and of the points a
    pixel to its right and below it (as ``model_flow`` maps them)."""
    n = pts.shape[0]
    log_size = np.empty(n, np.float64)
    turn = np.empty(n, np.float64)
    for i in range(n):
        x, y = pts[i, 0], pts[i, 1]
        x0, y0 = _flow_mapped(h, x, y)
        x1, y1 = _flow_mapped(h, x + 1.0, y)
        x2, y2 = _flow_mapped(h, x, y + 1.0)
        ax, ay = x1 - x0, y1 - y0
        bx, by = x2 - x0, y2 - y0
        det = abs(ax * by - ay * bx)
        log_size[i] = 0.5 * np.log(max(det, 1e-9))
        turn[i] = np.degrees(np.arctan2(ay - bx, ax + by))
    return log_size, turn


@numba.njit(cache=True, nogil=True)
def model_flow_field(
    h: NDArray[np.float64], xs: NDArray[np.float64], ys: NDArray[np.float64]
) -> F32:
    """``model_flow_grid`` as one (rows, cols, 2) float32 field of (u, v): a block flow's
    layout (the arithmetic in float64, rounded once)."""
    out = np.empty((ys.size, xs.size, 2), np.float32)
    for r in range(ys.size):
        y = ys[r]
        for c in range(xs.size):
            x = xs[c]
            den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
            out[r, c, 0] = x - (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den
            out[r, c, 1] = y - (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den
    return out


@numba.njit(cache=True, nogil=True)
def residual_field(
    h: NDArray[np.float64],
    u: F32,
    v: F32,
    xs: F32,
    ys: F32,
    half: float,
    height: int,
    width: int,
    min_coverage: float,
) -> tuple[F32, F32, F32, NDArray[np.bool_]]:
    """Per block (centres ``xs`` of the columns, ``ys`` of the rows): the measured flow
    ``u, v`` minus what the model ``h`` predicts there, its speed, and whether the block's
    content (a square ``2 half`` wide) was at least ``min_coverage`` inside the previous
    ``height`` x ``width`` frame by the prediction. In float32 where numpy computes these in
    float32 (the prediction in float64), to the bit."""
    rows, cols = u.shape
    ru = np.empty((rows, cols), np.float32)
    rv = np.empty((rows, cols), np.float32)
    speed = np.empty((rows, cols), np.float32)
    in_view = np.empty((rows, cols), np.bool_)
    f32 = np.float32
    hf, side, bar = f32(half), f32(2.0 * half), f32(min_coverage)
    right, bottom, low = f32(width - 0.5), f32(height - 0.5), f32(-0.5)
    zero, one = f32(0.0), f32(1.0)
    for r in range(rows):
        y = np.float64(ys[r])
        for c in range(cols):
            x = np.float64(xs[c])
            den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
            pu = x - (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den
            pv = y - (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den
            a, b = f32(u[r, c] - pu), f32(v[r, c] - pv)
            ru[r, c], rv[r, c] = a, b
            speed[r, c] = np.hypot(a, b)
            # The block's source by the prediction: x - (measured - residual).
            sx, sy = xs[c] - f32(u[r, c] - a), ys[r] - f32(v[r, c] - b)
            ox = max(f32(sx + hf) - right, zero) + max(low - f32(sx - hf), zero)
            oy = max(f32(sy + hf) - bottom, zero) + max(low - f32(sy - hf), zero)
            covered = min(max(one - ox / side, zero), one) * min(max(one - oy / side, zero), one)
            in_view[r, c] = covered >= bar
    return ru, rv, speed, in_view


@numba.njit(cache=True, nogil=True)
def _flow_mapped(h: NDArray[np.float64], x: float, y: float) -> tuple[float, float]:
    """Where ``h`` maps (x, y), as x minus the flow ``model_flow`` gives there."""
    den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return (
        x - (x - (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den),
        y - (y - (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den),
    )


@numba.njit(cache=True, nogil=True)
def model_flow_grid(
    h: NDArray[np.float64], xs: NDArray[np.float64], ys: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``model_flow`` on the grid of every x of ``xs`` (cols) with every y of ``ys`` (rows):
    (rows, cols) each."""
    u = np.empty((ys.size, xs.size), np.float64)
    v = np.empty((ys.size, xs.size), np.float64)
    for r in range(ys.size):
        y = ys[r]
        for c in range(xs.size):
            x = xs[c]
            den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
            u[r, c] = x - (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den
            v[r, c] = y - (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den
    return u, v


@numba.njit(cache=True, nogil=True)
def edge_residuals(h: NDArray[np.float64], edges: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each edge's residual across itself under the model ``h``: e . h(x) - e . x_prev, for
    ``edges`` (m, 6) rows of x, y, ex, ey, e . x_prev and weight (see ``fit_model``)."""
    m = edges.shape[0]
    out = np.empty(m, np.float64)
    for j in range(m):
        hx, hy = _map_point(h, edges[j, 0], edges[j, 1])
        out[j] = edges[j, 2] * hx + edges[j, 3] * hy - edges[j, 4]
    return out


@numba.njit(cache=True, nogil=True)
def fit_blocks(  # the trusted blocks' rows of the ego-motion fit
    u: F32,
    v: F32,
    weight: F32,
    gx: NDArray[np.float64],
    gy: NDArray[np.float64],
    centre: tuple[float, float],
    norm_px: float,
    min_weight: float,
    most: int,
) -> tuple[
    NDArray[np.intp],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    int,
]:
    """The blocks (flat indices, row by row) weighing ``min_weight`` or more with a finite
    flow, evenly thinned to at most ``most`` (every k-th), in normalised coordinates: index,
    x, y (block centre ``gx, gy`` about ``centre``, over ``norm_px``), where they were in the
    previous frame (x - u / norm_px, ...) and their weight; and how many there were before
    the thinning."""
    n = u.size
    uf, vf, wf = u.ravel(), v.ravel(), weight.ravel()
    good = np.empty(n, np.intp)
    k = 0
    for i in range(n):
        fu, fv, fw = np.float64(uf[i]), np.float64(vf[i]), np.float64(wf[i])
        if fw >= min_weight and np.isfinite(fu) and np.isfinite(fv):
            good[k] = i
            k += 1
    step = max(-(-k // most), 1)
    m = -(-k // step)
    idx = np.empty(m, np.intp)
    nx, ny = np.empty(m, np.float64), np.empty(m, np.float64)
    npx, npy = np.empty(m, np.float64), np.empty(m, np.float64)
    w0 = np.empty(m, np.float64)
    cx, cy = centre
    for j in range(m):
        i = good[j * step]
        idx[j] = i
        x = (gx[i] - cx) / norm_px
        y = (gy[i] - cy) / norm_px
        nx[j], ny[j] = x, y
        npx[j] = x - np.float64(uf[i]) / norm_px
        npy[j] = y - np.float64(vf[i]) / norm_px
        w0[j] = wf[i]
    return idx, nx, ny, npx, npy, w0, k


@numba.njit(cache=True, nogil=True)
def edge_rows(
    flat: NDArray[np.intp],
    ex: F32,
    ey: F32,
    normal: F32,
    weight: F32,
    gx: NDArray[np.float64],
    gy: NDArray[np.float64],
    centre: tuple[float, float],
    norm_px: float,
    most: int,
) -> NDArray[np.float64]:
    """(m, 6) rows x, y, ex, ey, e . x_prev, weight of the edges (flat grid indices ``flat``,
    unit normals, their flow along the normal in px) in normalised coordinates (about
    ``centre``, over ``norm_px``), evenly thinned to at most ``most`` (every k-th)."""
    n = flat.size
    step = max(-(-n // most), 1)
    m = -(-n // step)
    rows = np.empty((m, 6), np.float64)
    cx, cy = centre
    for j in range(m):
        k = j * step
        i = flat[k]
        x, y = (gx[i] - cx) / norm_px, (gy[i] - cy) / norm_px
        a, b = np.float64(ex[k]), np.float64(ey[k])
        rows[j, 0], rows[j, 1], rows[j, 2], rows[j, 3] = x, y, a, b
        rows[j, 4] = a * x + b * y - np.float64(normal[k]) / norm_px
        rows[j, 5] = weight[k]
    return rows


@numba.njit(cache=True, nogil=True)
def narrow_spread(
    x: NDArray[np.float64], y: NDArray[np.float64], inlier: NDArray[np.bool_]
) -> float:
    """The std of the ``inlier`` points' positions along their narrower principal axis (0
    for none)."""
    n = 0
    mx = my = 0.0
    for i in range(x.size):
        if inlier[i]:
            n += 1
            mx += x[i]
            my += y[i]
    if n == 0:
        return 0.0
    mx /= n
    my /= n
    cxx = cyy = cxy = 0.0
    for i in range(x.size):
        if inlier[i]:
            dx, dy = x[i] - mx, y[i] - my
            cxx += dx * dx
            cyy += dy * dy
            cxy += dx * dy
    cxx, cyy, cxy = cxx / n, cyy / n, cxy / n
    half_tr = 0.5 * (cxx + cyy)
    disc = np.sqrt(max(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0.0))
    return float(np.sqrt(max(half_tr - disc, 0.0)))


@numba.njit(cache=True, nogil=True)
def _robust_weights(
    w: NDArray[np.float64], w0: NDArray[np.float64], resid: NDArray[np.float64],
    huber: float, cut: float,
) -> None:  # fmt: skip
    """``w`` = ``w0`` times a Huber weight on |``resid``| (1 up to ``huber``, then
    ``huber`` / r), nothing beyond ``cut``."""
    for i in range(w.size):
        r = abs(resid[i])
        wh = 1.0 if r <= huber else huber / max(r, 1e-12)
        w[i] = w0[i] * wh if r <= cut else 0.0


@numba.njit(cache=True, nogil=True)
def _homography_normals(
    ata: NDArray[np.float64],
    atb: NDArray[np.float64],
    w: NDArray[np.float64],
    nx: NDArray[np.float64],
    ny: NDArray[np.float64],
    npx: NDArray[np.float64],
    npy: NDArray[np.float64],
) -> None:
    """The points' part of the homography's normal equations (the upper triangle), added to
    ``ata`` and ``atb``: what ``fit_model``'s loop over ``_rows`` adds, to the bit (each sum
    in the same order, its exactly-zero terms left out), with the rows as plain numbers."""
    a00 = a01 = a02 = a06 = a07 = a11 = a12 = a16 = a17 = a22 = a26 = a27 = 0.0
    a36 = a37 = a46 = a47 = a56 = a57 = a66 = a67 = a77 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = 0.0
    for i in range(nx.size):
        wi = w[i]
        if wi == 0.0:
            continue
        x, y, px, py = nx[i], ny[i], npx[i], npy[i]
        # rx = (x, y, 1, 0, 0, 0, -x px, -y px), ry = (0, 0, 0, x, y, 1, -x py, -y py)
        x6, x7, y6, y7 = -x * px, -y * px, -x * py, -y * py
        w0, w1, w2 = wi * x, wi * y, wi * 1.0  # wi * rx[r] for r < 3 (= wi * ry[r + 3])
        w6x, w7x, w6y, w7y = wi * x6, wi * x7, wi * y6, wi * y7
        b0 += w0 * px
        b1 += w1 * px
        b2 += w2 * px
        b3 += w0 * py
        b4 += w1 * py
        b5 += w2 * py
        b6 += w6x * px + w6y * py
        b7 += w7x * px + w7y * py
        a00 += w0 * x
        a01 += w0 * y
        a02 += w0 * 1.0
        a06 += w0 * x6
        a07 += w0 * x7
        a11 += w1 * y
        a12 += w1 * 1.0
        a16 += w1 * x6
        a17 += w1 * x7
        a22 += w2 * 1.0
        a26 += w2 * x6
        a27 += w2 * x7
        a36 += w0 * y6
        a37 += w0 * y7
        a46 += w1 * y6
        a47 += w1 * y7
        a56 += w2 * y6
        a57 += w2 * y7
        a66 += w6x * x6 + w6y * y6
        a67 += w6x * x7 + w6y * y7
        a77 += w7x * x7 + w7y * y7
    atb[0] += b0
    atb[1] += b1
    atb[2] += b2
    atb[3] += b3
    atb[4] += b4
    atb[5] += b5
    atb[6] += b6
    atb[7] += b7
    ata[0, 0] += a00
    ata[0, 1] += a01
    ata[0, 2] += a02
    ata[0, 6] += a06
    ata[0, 7] += a07
    ata[1, 1] += a11
    ata[1, 2] += a12
    ata[1, 6] += a16
    ata[1, 7] += a17
    ata[2, 2] += a22
    ata[2, 6] += a26
    ata[2, 7] += a27
    ata[3, 3] += a00  # the same products as the x rows' block
    ata[3, 4] += a01
    ata[3, 5] += a02
    ata[3, 6] += a36
    ata[3, 7] += a37
    ata[4, 4] += a11
    ata[4, 5] += a12
    ata[4, 6] += a46
    ata[4, 7] += a47
    ata[5, 5] += a22
    ata[5, 6] += a56
    ata[5, 7] += a57
    ata[6, 6] += a66
    ata[6, 7] += a67
    ata[7, 7] += a77


@numba.njit(cache=True, nogil=True)
def fit_model(
    nx: NDArray[np.float64],
    ny: NDArray[np.float64],
    npx: NDArray[np.float64],
    npy: NDArray[np.float64],
    w0: NDArray[np.float64],
    inlier: NDArray[np.bool_],
    start: NDArray[np.float64],
    params: int,
    iterations: int,
    huber: float,
    cut: float,
    converged: float,
    edges: NDArray[np.float64],
    edge_inlier: NDArray[np.bool_],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Iteratively reweighted least squares of the model with ``params`` parameters mapping the
    points (``nx``, ``ny``) to (``npx``, ``npy``), from ``start`` (3 x 3): (matrix, residual of
    every point, residual of every edge). The first solve weighs the ``inlier`` points by
    ``w0``; each later one by ``w0`` times a Huber weight on the last residual (1 up to
    ``huber``, then ``huber`` / r), nothing beyond ``cut``. Up to ``iterations`` solves; it
    stops early once a solve moves no residual by ``converged`` or more, or when the system is
    degenerate (the last matrix stands).

    ``edges`` (m, 6: x, y, ex, ey, pn, weight) are points known only across an edge: where
    each was along the unit normal (``ex``, ``ey``), ``pn`` = e . x_prev. Each gives one
    equation, the projection on its normal of the two a point gives (the along-edge part of
    where it was taken from the current model), weighed like the points; the ``edge_inlier``
    ones take part."""
    n = nx.size
    m = edges.shape[0]
    w = np.empty(n, np.float64)
    for i in range(n):
        w[i] = w0[i] if inlier[i] else 0.0
    we0 = edges[:, 5].copy()
    we = np.empty(m, np.float64)
    for j in range(m):
        we[j] = we0[j] if edge_inlier[j] else 0.0
    h = start.copy()
    resid = model_residuals(h.reshape(1, 3, 3), nx, ny, npx, npy)[0]
    eres = edge_residuals(h, edges)
    ata = np.empty((params, params), np.float64)
    atb = np.empty(params, np.float64)
    rx = np.empty(params, np.float64)
    ry = np.empty(params, np.float64)
    for _ in range(iterations):
        ata[:] = 0.0
        atb[:] = 0.0
        if params == 8:  # the usual model, its rows' zeros skipped
            _homography_normals(ata, atb, w, nx, ny, npx, npy)
        else:
            for i in range(n):
                wi = w[i]
                if wi == 0.0:
                    continue
                bx, by = _rows(params, nx[i], ny[i], npx[i], npy[i], rx, ry)
                for r in range(params):
                    wx, wy = wi * rx[r], wi * ry[r]
                    atb[r] += wx * bx + wy * by
                    for c in range(r, params):  # the upper triangle; mirrored below
                        ata[r, c] += wx * rx[c] + wy * ry[c]
        for j in range(m):
            wj = we[j]
            if wj == 0.0:
                continue
            x, y, ex, ey = edges[j, 0], edges[j, 1], edges[j, 2], edges[j, 3]
            # Where it was: across the edge as measured, along it as the model says.
            hx, hy = _map_point(h, x, y)
            off = edges[j, 4] - (ex * hx + ey * hy)
            bx, by = _rows(params, x, y, hx + ex * off, hy + ey * off, rx, ry)
            b = ex * bx + ey * by
            for r in range(params):
                a_r = ex * rx[r] + ey * ry[r]
                atb[r] += wj * a_r * b
                for c in range(r, params):
                    ata[r, c] += wj * a_r * (ex * rx[c] + ey * ry[c])
        for r in range(1, params):
            for c in range(r):
                ata[r, c] = ata[c, r]
        if not _solve_in_place(ata, atb):
            break
        h = _matrix(params, atb)
        last, elast = resid, eres
        resid = model_residuals(h.reshape(1, 3, 3), nx, ny, npx, npy)[0]
        eres = edge_residuals(h, edges)
        moved = 0.0
        for i in range(n):
            moved = max(moved, abs(resid[i] - last[i]))
        for j in range(m):
            moved = max(moved, abs(eres[j] - elast[j]))
        if moved < converged:
            break
        _robust_weights(w, w0, resid, huber, cut)
        _robust_weights(we, we0, eres, huber, cut)
    return h, resid, eres


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for the argument types the block flow
    passes, so that the first frame does not pay for it: a service calls this at start."""
    n = 4
    image = np.zeros((2 * n, 2 * n), np.float32)
    vec = np.zeros((2, 2, 2), np.int32)
    none = np.zeros((0, 2, 2, 2), np.int32)
    block_tensor(image, n, 2 * n, 2 * n)
    search_blocks(image, image, n, 1, none)
    diamond_blocks(image, image, vec, none, n, 1, 2)
    refine_blocks(image, image, vec, none, n, 1, 0.05, 1.5, 0.5)
    pts = np.zeros(9, np.float64)
    edges = np.zeros((3, 6), np.float64)
    for params in (2, 4, 6, 8):
        fit_model(
            pts, pts, pts, pts, pts, pts > 0, np.eye(3), params, 1, 1.0, 2.0, 1e-5,
            edges, edges[:, 0] > 0,
        )  # fmt: skip
    model_residuals(np.eye(3).reshape(1, 3, 3), pts, pts, pts, pts)
    grid = pts.copy()
    grid.flags.writeable = False  # as egomotion's memo hands the block centres over
    field32 = np.zeros((3, 3), np.float32)
    fit_blocks(field32, field32, field32, grid, grid, (0.0, 0.0), 1.0, 0.1, 4)
    flat = np.arange(3, dtype=np.intp)
    line = np.zeros(3, np.float32)
    edge_rows(flat, line, line, line, line, grid, grid, (0.0, 0.0), 1.0, 2)
    narrow_spread(pts, pts, pts > 0)
    fixed = np.eye(3)
    fixed.flags.writeable = False  # as numeric.inverse's memo hands a matrix over
    for matrix in (np.eye(3), fixed):
        model_flow(matrix, pts, pts)
        local_change(matrix, np.zeros((2, 2), np.float64))
    picks = np.zeros((2, 3), np.intp)
    picks.flags.writeable = False  # as egomotion's memo hands them over
    three_point_affines(pts, pts, pts, pts, picks, 1e-4)
    spread_score(np.zeros((2, 9), np.bool_), np.arange(9, dtype=np.intp), 3, 3, 2)
    looming(np.zeros((2, 5, 3), np.float64), np.full(2, 5, np.int64), 30.0, 0.1, 2.0, 0.025)
    model_flow_grid(np.eye(3), pts, pts)
    centres = pts.copy()
    centres.flags.writeable = False  # as the pipeline's memo hands them over
    model_flow_field(np.eye(3), centres, centres)
    plane32 = np.zeros((2, 2), np.float32)
    line32 = np.zeros(2, np.float32)
    line32.flags.writeable = False  # as the pipeline's memo hands the centres over
    for matrix in (np.eye(3), fixed):
        residual_field(matrix, plane32, plane32, line32, line32, 4.0, 8, 8, 0.9)
    ivec = np.zeros((2, 2, 2), np.int32)
    grid_vectors(ivec.astype(np.float32), 2, 2, 2.0, 2)
    beyond(ivec, ivec, 1, ivec)
    odd_neighbour(ivec)
    plane = np.zeros((2, 2), np.float32)
    parabola_subpixel(ivec, plane, np.zeros((4, 2, 2), np.float32), plane > 0)
    inside_weight(plane, plane, 4, 8, 8)
    principal_axes(np.zeros((2, 2, 3), np.float32))
    aperture_speed(plane, plane, np.zeros((2, 2, 3), np.float32), 0.1, plane)
    push_pull(np.zeros((5, 5, 3), np.float32), 0.05, 0.002)
    frac = np.zeros((2, 2), np.float32)
    frac.flags.writeable = False  # as blockflow's memo hands it over
    limits = (0.1, 0.25, 1.0, 0.5)
    edge_blocks(np.zeros((2, 2, 3), np.float32), plane, plane, plane, frac, plane, limits)
    means = np.zeros((5, 2, 2), np.float32)
    block_confidence(means, plane, np.zeros((4, 2, 2), np.float32), frac, 1.0, 0.5)
    fill_in(plane, plane, plane, plane, plane, plane, 2.0)
    field = np.zeros((5, 5), np.float32)
    offsets = np.zeros(2, np.int64)
    ring_ratio(field, field > 0, offsets, offsets, 0, 1.0)
    spots = np.zeros((9, 9), np.uint8)
    grow_spot(spots, spots, 1, 5, spots, 4, 4, 1.0, 3, 3.0, 0.3, 1.0, 0.3, 1, 0.75, 1, 0.3)
    upright_top_hat(spots, 4, 4, 5, False)
    cells = np.zeros(9, np.intp)
    cells.flags.writeable = False  # as appearance's memo hands them over
    seed_points(spots, spots, cells, cells, 1)
    tiles = np.zeros((2, 2), np.uint8)
    spot_seeds(spots, spots, tiles, tiles, 3, 3.0, 12.0, cells, cells, 1, 8, 4)
    seeds = np.array([[0, 4, 4]], np.int64)
    spot_params = (3, 3.0, 0.3, 1.0, 0.3, 1, 0.75, 1, 0.3)
    grow_seeds((spots, spots), spots, 5, seeds, np.ones(1), 1, spot_params)
    rescan_blocks(
        image, image, plane, plane, np.zeros((2, 2, 2), np.float32), np.arange(4, dtype=np.intp),
        n, 1, 16.0, 0, 0.5, 1, 0.5,
    )  # fmt: skip
    spots_at = np.zeros((2, 2), np.float64)
    associate(spots_at, spots_at, np.ones(2))
    window = np.zeros((9, 9), np.float32)
    core = np.array([3, 6, 3, 6], np.int64)
    object_extent(window, core, 1.0, 0.5, np.ones(4, np.bool_), 0.35, 90.0)


# --- the appearance cue: how a watched spot's size grows ------------------------------------


@numba.njit(cache=True, nogil=True)
def _line_fit(
    t: NDArray[np.float64], v: NDArray[np.float64], a: int, n: int
) -> tuple[float, float]:
    """The least-squares slope of ``v`` over ``t`` (1-D) over the ``n`` entries from ``a``, and
    its t-statistic; 0, 0 for fewer than four entries or no spread in t."""
    if n < 4:
        return 0.0, 0.0
    mt = mv = 0.0
    for i in range(a, a + n):
        mt += t[i]
        mv += v[i]
    mt /= n
    mv /= n
    stt = stv = 0.0
    for i in range(a, a + n):
        stt += (t[i] - mt) * (t[i] - mt)
        stv += (t[i] - mt) * (v[i] - mv)
    if not stt > 0.0:
        return 0.0, 0.0
    b = stv / stt
    sse = 0.0
    for i in range(a, a + n):
        e = (v[i] - mv) - b * (t[i] - mt)
        sse += e * e
    se = np.sqrt(max(sse, 1e-12) / max(n - 2, 1) / stt)
    return b, b / se


@numba.njit(cache=True, nogil=True)
def looming(
    samples: NDArray[np.float64],
    count: NDArray[np.int64],
    fps: float,
    min_growth_per_s: float,
    min_growth_t: float,
    recent_growth_per_s: float,
) -> NDArray[np.bool_]:
    """Per watched spot (``samples``: k x width x (frame, log span, the background's log
    expansion), the first ``count`` of each row), whether it looms: its log span grows over
    the frames by ``min_growth_per_s`` (at ``fps``) with a t-statistic of ``min_growth_t``,
    against the image and against the background alike (the slower of the two fits counts),
    and the recent half of that series grows by ``recent_growth_per_s`` at least (a size that
    stepped up once and holds, a far spot on the horizon merging with its neighbour, fits a
    rising line as well until the step leaves the window; its recent half is flat)."""
    k, width = samples.shape[0], samples.shape[1]
    out = np.zeros(k, np.bool_)
    frame, span, against = np.empty(width), np.empty(width), np.empty(width)
    for r in range(k):
        n = count[r]
        for i in range(n):
            frame[i] = samples[r, i, 0]
            span[i] = samples[r, i, 1]
            against[i] = samples[r, i, 1] - samples[r, i, 2]
        s_img, t_img = _line_fit(frame, span, 0, n)
        s_ego, t_ego = _line_fit(frame, against, 0, n)
        ego_slower = s_ego < s_img or (s_ego == s_img and t_ego < t_img)
        slope, tstat = (s_ego, t_ego) if ego_slower else (s_img, t_img)
        if not (slope * fps >= min_growth_per_s and tstat >= min_growth_t):
            continue
        half = n // 2
        recent, _ = _line_fit(frame, against if ego_slower else span, n - half, half)
        out[r] = recent * fps >= recent_growth_per_s
    return out


# --- the change around a block --------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def ring_ratio(
    pad: F32,
    where: NDArray[np.bool_],
    dr: NDArray[np.int64],
    dc: NDArray[np.int64],
    reach: int,
    floor: float,
) -> F32:
    """At the blocks ``where`` (rows, cols), the block's value of ``pad`` (the per-block field
    padded by ``reach`` on every side) over the median of its ring (the offsets ``dr``,
    ``dc``), never below ``floor``; 0 elsewhere. In float32 as numpy's ``np.median`` and
    ``np.maximum`` give it (the mean of the two middle values in float32), to the bit."""
    rows, cols = where.shape
    out = np.zeros((rows, cols), np.float32)
    k = dr.size
    half = k // 2
    ring = np.empty(k, np.float32)
    low = np.float32(floor)
    two = np.float32(2.0)
    for r in range(rows):
        for c in range(cols):
            if not where[r, c]:
                continue
            for i in range(k):  # an insertion sort: a ring is a handful of values
                value = pad[r + reach + dr[i], c + reach + dc[i]]
                j = i
                while j > 0 and ring[j - 1] > value:
                    ring[j] = ring[j - 1]
                    j -= 1
                ring[j] = value
            mid = (ring[half - 1] + ring[half]) / two if k % 2 == 0 else ring[half]
            out[r, c] = pad[r + reach, c + reach] / max(mid, low)
    return out


# --- the appearance cue: the seeds of spots ------------------------------------------------


@numba.njit(cache=True, nogil=True)
def seed_points(
    response: NDArray[np.uint8],
    bar: NDArray[np.uint8],
    xmap: NDArray[np.intp],
    ymap: NDArray[np.intp],
    edge: int,
) -> NDArray[np.intp]:
    """(k, 2) the pixels (x, y), row by row, at least ``edge`` (>= 1) from the image's edge,
    whose ``response`` reaches the ``bar`` of their cell (the cell of pixel (x, y) is
    (ymap[y], xmap[x])) and is the maximum of their 3 x 3 neighbourhood (ties included)."""
    h, w = response.shape
    out = np.empty((64, 2), np.intp)
    k = 0
    row_bar = np.empty(w, np.uint8)
    reach = np.empty(w, np.bool_)
    cell_row = -1
    for y in range(edge, h - edge):
        if ymap[y] != cell_row:  # the bars along this row of cells, stretched
            cell_row = ymap[y]
            for x in range(w):
                row_bar[x] = bar[cell_row, xmap[x]]
        for x in range(w):  # a plain compare of two rows: vectorised
            reach[x] = response[y, x] >= row_bar[x]
        for x in range(edge, w - edge):
            if not reach[x]:
                continue
            value = response[y, x]
            highest = True  # the maximum of its 3 x 3 neighbourhood, ties included
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    if response[y + dy, x + dx] > value:
                        highest = False
            if not highest:
                continue
            if k == out.shape[0]:
                out = np.concatenate((out, np.empty_like(out)))
            out[k, 0] = x
            out[k, 1] = y
            k += 1
    return out[:k]


# --- the appearance cue: one seed grown into its spot ------------------------------------------


@numba.njit(cache=True, nogil=True)
def _cell_means(cells: NDArray[np.uint8], win: int) -> F32:
    """The mean over a ``win`` x ``win`` square of cells around each cell (edges reflected
    about the edge cell, not repeating it), as ``cv2.blur`` gives it on their float32 values:
    the sum in float64, times the reciprocal of the area, rounded to float32."""
    gh, gw = cells.shape
    half = win // 2
    scale = 1.0 / (win * win)
    out = np.empty((gh, gw), np.float32)
    for r in range(gh):
        for c in range(gw):
            total = 0.0
            for dr in range(-half, half + 1):
                rr = _reflect101(r + dr, gh)
                for dc in range(-half, half + 1):
                    total += np.float64(cells[rr, _reflect101(c + dc, gw)])
            out[r, c] = np.float32(total * scale)
    return out


@numba.njit(cache=True, nogil=True)
def _smallest_first(keys: NDArray[np.floating], most: int) -> NDArray[np.intp]:
    """The indices of the ``most`` smallest ``keys`` (NaN-free), smallest first, ties in index
    order: what a stable argsort's first ``most`` are (one pass, each key inserted into the
    kept few: cheap for a few dozen, and far cheaper to compile than a sort; O(n * most), as
    when ``associate`` orders all its gated pairs, a handful a frame)."""
    n = keys.size
    most = max(min(most, n), 0)
    kept = np.empty(most, np.intp)
    if most == 0:
        return kept
    count = 0
    for i in range(n):
        key = keys[i]
        if count == most and not key < keys[kept[count - 1]]:
            continue  # no smaller than the largest kept (a tie goes to the earlier)
        at = count if count < most else most - 1
        while at > 0 and key < keys[kept[at - 1]]:
            if at < most:
                kept[at] = kept[at - 1]
            at -= 1
        kept[at] = i
        if count < most:
            count += 1
    return kept[:count]


@numba.njit(cache=True, nogil=True)
def _seeds_of(
    response: NDArray[np.uint8],
    cells: NDArray[np.uint8],
    win: int,
    min_ratio: float,
    min_contrast: float,
    xmap: NDArray[np.intp],
    ymap: NDArray[np.intp],
    edge: int,
    cell: int,
) -> tuple[NDArray[np.intp], F32, F32]:
    """One top-hat's seeds (``spot_seeds``): their points, ratios and local means."""
    f32 = np.float32
    local = _cell_means(cells, win)
    gh, gw = local.shape
    bar = np.empty((gh, gw), np.uint8)
    for r in range(gh):
        for c in range(gw):
            b = np.ceil(max(f32(min_ratio) * local[r, c], f32(min_contrast)))
            bar[r, c] = np.uint8(min(b, f32(255.0)))
    points = seed_points(response, bar, xmap, ymap, edge)
    k = points.shape[0]
    ratio = np.empty(k, np.float32)
    around = np.empty(k, np.float32)
    for i in range(k):
        x, y = points[i, 0], points[i, 1]
        a = local[y // cell, x // cell]
        around[i] = a
        ratio[i] = f32(response[y, x]) / max(a, f32(1.0))
    return points, ratio, around


@numba.njit(cache=True, nogil=True)
def spot_seeds(
    dark: NDArray[np.uint8],
    bright: NDArray[np.uint8],
    dark_cells: NDArray[np.uint8],
    bright_cells: NDArray[np.uint8],
    win: int,
    min_ratio: float,
    min_contrast: float,
    xmap: NDArray[np.intp],
    ymap: NDArray[np.intp],
    edge: int,
    cell: int,
    most: int,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float32]]:
    """The appearance cue's seeds: in each top-hat (``dark``, then ``bright``), the local
    maxima (``seed_points``) that reach ``min_ratio`` times the mean response around them (the
    mean over ``win`` x ``win`` of the top-hat's ``cells`` means, ceiled) and
    ``min_contrast``; the ``most`` with the highest ratio of response to that mean (at least
    1), ties in the order found.

    Returns (which top-hat, x, y) of each, the floor it is grown to (``min_ratio`` times its
    mean, not below ``min_contrast``) and its ratio, as numpy's float32 expressions give them."""
    pd, rd, ad = _seeds_of(dark, dark_cells, win, min_ratio, min_contrast, xmap, ymap, edge, cell)
    pb, rb, ab = _seeds_of(
        bright, bright_cells, win, min_ratio, min_contrast, xmap, ymap, edge, cell
    )
    ratio, around, points = (
        np.concatenate((rd, rb)),
        np.concatenate((ad, ab)),
        np.concatenate((pd, pb)),
    )
    which_of = np.concatenate((np.zeros(rd.size, np.int64), np.ones(rb.size, np.int64)))
    order = _smallest_first(-ratio, most)  # the highest ratio first, ties in the order found
    m = order.size
    chosen = np.empty((m, 3), np.int64)
    floors = np.empty(m, np.float64)
    ratios = np.empty(m, np.float32)
    for j in range(m):
        i = order[j]
        chosen[j, 0], chosen[j, 1], chosen[j, 2] = which_of[i], points[i, 0], points[i, 1]
        floors[j] = max(min_contrast, min_ratio * np.float64(around[i]))
        ratios[j] = ratio[i]
    return chosen, floors, ratios


@numba.njit(cache=True, nogil=True)
def _quantile_below(values: NDArray[np.float64], q: float) -> float:
    """The ``q`` quantile of ``values``, nearest below (the k-th smallest, k = q (n - 1))."""
    return float(_select(values.copy(), int(q * (values.size - 1))))


@numba.njit(cache=True, nogil=True)
def _dilated(own: NDArray[np.bool_], radius: int) -> NDArray[np.bool_]:
    """``own`` dilated by a (2 radius + 1)-square, within its own bounds (as cv2.dilate's
    default border: outside counts as nothing)."""
    hh, ww = own.shape
    out = np.zeros((hh, ww), np.bool_)
    for i in range(hh):
        for j in range(ww):
            if own[i, j]:
                for a in range(max(i - radius, 0), min(i + radius + 1, hh)):
                    for b in range(max(j - radius, 0), min(j + radius + 1, ww)):
                        out[a, b] = True
    return out


@numba.njit(cache=True, nogil=True)
def upright_top_hat(image: NDArray[np.uint8], x: int, y: int, side: int, bright: bool) -> int:
    """The top-hat of ``image`` by a vertical line ``side`` long (odd: a centred line) at
    (x, y), a pixel of the image (unchecked: the caller's spot pixels are): the dark one
    (closing - image) or the ``bright`` one (image - opening), the pixels beyond the image
    ignored, as ``cv2.morphologyEx``'s MORPH_BLACKHAT and MORPH_TOPHAT give it there."""
    h = image.shape[0]
    half = side // 2
    # Closing: the least, along the line, of the greatest along the line; opening the reverse.
    outer = 0 if bright else 255
    for yy in range(max(y - half, 0), min(y + half + 1, h)):
        inner = 255 if bright else 0
        for y2 in range(max(yy - half, 0), min(yy + half + 1, h)):
            p = int(image[y2, x])
            inner = min(inner, p) if bright else max(inner, p)
        outer = max(outer, inner) if bright else min(outer, inner)
    centre = int(image[y, x])
    return centre - outer if bright else outer - centre


@numba.njit(cache=True, nogil=True)
def grow_spot(
    response: NDArray[np.uint8],
    image: NDArray[np.uint8],
    which: int,
    side: int,
    other: NDArray[np.uint8],
    x: int,
    y: int,
    floor: float,
    reach: int,
    max_aspect: float,
    min_upright: float,
    min_contrast: float,
    max_ring: float,
    ring_px: int,
    ring_quantile: float,
    pad_px: int,
    size_fraction: float,
) -> tuple[bool, int, int, int, int, float, float, float, float, float]:
    """The spot around the seed (x, y) of one top-hat ``response``: its 8-connected component
    of pixels >= ``floor`` inside the window ``reach`` pixels around the seed, and whether it
    is one (see ``appearance._grow`` for the tests, in the same order): not touching the
    window's edge, no streak (``max_aspect``), standing out along the vertical line too
    (the ``which`` top-hat, 0 dark or 1 bright, of ``image`` by a vertical line ``side`` long,
    at one of its pixels at least: ``min_upright`` of its contrast and ``min_contrast``; see
    ``upright_top_hat``), a plain ring
    (the ``ring_quantile`` of ``response`` + ``other`` on the ring from 2 to ``ring_px`` + 1
    pixels out at most ``max_ring`` of its contrast).

    Returns (is a spot, box x, y, w, h in the window's image, centre x, y, area, span,
    contrast), the contrast the 0.9 quantile of its pixels' response, the area and span those
    of the pixels within ``pad_px`` of it that respond with ``size_fraction`` of the contrast
    (partial pixels counted by how much).
    """
    h, w = response.shape
    wx0, wy0 = max(x - reach, 0), max(y - reach, 0)
    wx1, wy1 = min(x + reach + 1, w), min(y + reach + 1, h)
    wh, ww = wy1 - wy0, wx1 - wx0
    nothing = (False, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0)
    level = np.float32(floor)
    above = np.empty((wh, ww), np.bool_)
    for i in range(wh):
        for j in range(ww):
            above[i, j] = np.float32(response[wy0 + i, wx0 + j]) >= level
    own = np.zeros((wh, ww), np.bool_)
    if above[y - wy0, x - wx0]:  # the seed's component, by a flood fill
        stack = np.empty((wh * ww, 2), np.int64)
        stack[0, 0], stack[0, 1] = y - wy0, x - wx0
        own[y - wy0, x - wx0] = True
        top = 1
        while top > 0:
            top -= 1
            i, j = stack[top, 0], stack[top, 1]
            for a in range(max(i - 1, 0), min(i + 2, wh)):
                for b in range(max(j - 1, 0), min(j + 2, ww)):
                    if above[a, b] and not own[a, b]:
                        own[a, b] = True
                        stack[top, 0], stack[top, 1] = a, b
                        top += 1
    else:  # what connected-component labelling calls label 0: every pixel below the floor
        for i in range(wh):
            for j in range(ww):
                own[i, j] = not above[i, j]
    x0, y0, x1, y1 = ww, wh, -1, -1
    count = 0
    for i in range(wh):
        for j in range(ww):
            if own[i, j]:
                count += 1
                x0, x1 = min(x0, j), max(x1, j)
                y0, y1 = min(y0, i), max(y1, i)
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    if x0 == 0 or y0 == 0 or x1 == ww - 1 or y1 == wh - 1:
        return nothing
    if bw > max_aspect * bh + 1 or bh > max_aspect * bw + 1:
        return nothing
    values = np.empty(count, np.float64)
    k = 0
    for i in range(wh):
        for j in range(ww):
            if own[i, j]:
                values[k] = response[wy0 + i, wx0 + j]
                k += 1
    contrast = max(_quantile_below(values, 0.9), 1e-6)
    # Only whether one pixel reaches the bar matters: the first that does ends the search
    # (the vertical top-hat at a pixel costs a line squared; a whole frame's, four passes).
    upright_bar = max(min_upright * contrast, min_contrast)
    stands = False
    for i in range(wh):
        for j in range(ww):
            if own[i, j] and not stands:
                stands = upright_top_hat(image, wx0 + j, wy0 + i, side, which == 1) >= upright_bar
    if not stands:
        return nothing
    near = _dilated(own, 1)
    wide = _dilated(own, ring_px + 1)
    n_ring = 0
    for i in range(wh):
        for j in range(ww):
            if wide[i, j] and not near[i, j]:
                n_ring += 1
    if n_ring > 0:
        both = np.empty(n_ring, np.float64)
        k = 0
        for i in range(wh):
            for j in range(ww):
                if wide[i, j] and not near[i, j]:
                    both[k] = float(response[wy0 + i, wx0 + j]) + float(other[wy0 + i, wx0 + j])
                    k += 1
        if _quantile_below(both, ring_quantile) > max_ring * contrast:
            return nothing
    pad = _dilated(own, pad_px)
    area = sx = sy = 0.0
    cover = np.zeros((wh, ww), np.float64)
    # In float32, as numpy weighs the float32 response against a Python float.
    bar = np.float32(size_fraction * contrast)
    scale = np.float32(contrast)
    for i in range(wh):
        for j in range(ww):
            value = np.float32(response[wy0 + i, wx0 + j])
            if pad[i, j] and value >= bar:
                part = float(min(value / scale, np.float32(1.0)))
                cover[i, j] = part
                area += part
                sx += part * j
                sy += part * i
    area = max(area, 1.0)
    cx, cy = sx / area, sy / area
    sxx = syy = sxy = 0.0
    for i in range(wh):
        for j in range(ww):
            part = cover[i, j]
            sxx += part * (j - cx) * (j - cx)
            syy += part * (i - cy) * (i - cy)
            sxy += part * (i - cy) * (j - cx)
    sxx, syy, sxy = sxx / area, syy / area, sxy / area
    lam = 0.5 * (sxx + syy) + np.sqrt(max(0.25 * (sxx - syy) ** 2 + sxy * sxy, 0.0))
    span = np.sqrt(12.0 * lam) + 1.0
    return (True, wx0 + x0, wy0 + y0, bw, bh, wx0 + cx, wy0 + cy, area, span, contrast)


@numba.njit(cache=True, nogil=True)
def grow_seeds(
    lines: tuple[NDArray[np.uint8], NDArray[np.uint8]],
    image: NDArray[np.uint8],
    side: int,
    seeds: NDArray[np.int64],
    floors: NDArray[np.float64],
    most: int,
    params: tuple[int, float, float, float, float, int, float, int, float],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """``grow_spot`` for each seed (k, 3: which top-hat, 0 dark or 1 bright, x, y) in order,
    at its floor, skipping the seeds inside a spot already found, until ``most`` spots are
    found. ``lines`` are the dark and bright top-hats of ``image`` by the horizontal line
    ``side`` long (the vertical one's are taken where a spot needs them); ``params`` the rest
    of ``grow_spot``'s arguments (reach, max_aspect,
    min_upright, min_contrast, max_ring, ring_px, ring_quantile, pad_px, size_fraction).

    Returns, per spot found, its seed's index, its box (x, y, w, h) and its (centre x,
    centre y, area, span, contrast)."""
    reach, max_aspect, min_upright, min_contrast, max_ring, ring_px, quantile, pad, part = params
    index = np.empty(most, np.int64)
    boxes = np.empty((most, 4), np.int64)
    measures = np.empty((most, 5), np.float64)
    found = 0
    for k in range(seeds.shape[0]):
        if found >= most:
            break
        which, x, y = seeds[k, 0], seeds[k, 1], seeds[k, 2]
        inside = False
        for f in range(found):  # another maximum of a spot already found
            bx, by, bw, bh = boxes[f, 0], boxes[f, 1], boxes[f, 2], boxes[f, 3]
            if bx <= x < bx + bw and by <= y < by + bh:
                inside = True
                break
        if inside:
            continue
        other = lines[1] if which == 0 else lines[0]
        spot, bx, by, bw, bh, cx, cy, area, span, contrast = grow_spot(
            lines[which], image, which, side, other, x, y, floors[k], reach, max_aspect,
            min_upright, min_contrast, max_ring, ring_px, quantile, pad, part,
        )  # fmt: skip
        if not spot:
            continue
        index[found] = k
        boxes[found, 0], boxes[found, 1], boxes[found, 2], boxes[found, 3] = bx, by, bw, bh
        measures[found, 0], measures[found, 1], measures[found, 2] = cx, cy, area
        measures[found, 3], measures[found, 4] = span, contrast
        found += 1
    return index[:found], boxes[:found], measures[:found]


# --- the extent of a detection: its own pixels in a window ------------------------------------


@numba.njit(cache=True, nogil=True)
def _select(values: NDArray[np.floating], k: int) -> np.floating:
    """The k-th smallest of ``values`` (NaN-free), found by partitioning them in place (Hoare's
    selection): afterwards none before position k is larger and none after it smaller."""
    lo, hi = 0, values.size - 1
    while lo < hi:
        pivot = values[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    found: np.floating = values[k]
    return found


@numba.njit(cache=True, nogil=True)
def _percentile_f32(values: F32, q: float) -> np.float32:
    """numpy's default (linear) percentile of a non-empty float32 array, in float32 as numpy
    interpolates it (``numeric.percentile``), to the bit: NaN-free input (reordered)."""
    n = values.size
    virtual = (n - 1) * (q / 100.0)
    if virtual >= n - 1:
        top: np.float32 = values.max()
        return top
    below = min(int(np.floor(virtual)), n - 1)
    a = _select(values, below)  # a selection, not a sort: O(n)
    b = values[below + 1 :].min()  # the next in order (below < n - 1 here)
    t = virtual - below
    step = np.float32(b - a)
    if t >= 0.5:
        return np.float32(b - np.float32(step * np.float32(1.0 - t)))
    return np.float32(a + np.float32(step * np.float32(t)))


@numba.njit(cache=True, nogil=True)
def object_extent(
    diff: F32,
    core: NDArray[np.int64],
    bar: float,
    spread: float,
    open_sides: NDArray[np.bool_],
    max_spread_ratio: float,
    contrast_q: float,
) -> tuple[int, NDArray[np.int64], float, float, float]:
    """The object a window's ``diff`` (how far each pixel is from the background) shows: the
    8-connected components of the pixels above ``bar`` that reach into the ``core`` (rows
    core[0]:core[1], columns core[2]:core[3]: the detection's own blocks).

    (status, box (x, y, w, h), centre x, centre y, size) in window pixels. Status 0: nothing
    reliable (no such pixel; the background's ``spread`` above ``max_spread_ratio`` of the
    object's contrast, its pixels' ``contrast_q`` percentile: texture; it runs past a side
    of the window at the frame's edge); 1: it runs past an ``open_sides`` side (left, top,
    right, bottom) of the window, where a larger one may take it in; 2: found. Its size is the
    square root of its area with partial pixels (the component dilated by one, each pixel
    counted by its diff over the contrast, up to one), the centre that area's centroid."""
    h, w = diff.shape
    above = np.float32(bar)  # as numpy compares a float32 array with a Python float
    box = np.zeros(4, np.int64)
    # The pixels above the bar (1; 2 once taken), with a border of none: no bounds to check.
    stride = w + 2
    mark = np.zeros((h + 2) * stride, np.uint8)
    for y in range(h):
        row = (y + 1) * stride + 1
        for x in range(w):
            mark[row + x] = diff[y, x] > above
    stack = np.empty(h * w, np.int64)
    top = 0
    for y in range(core[0], core[1]):
        row = (y + 1) * stride + 1
        for x in range(core[2], core[3]):
            if mark[row + x] == 1:
                mark[row + x] = 2
                stack[top] = row + x
                top += 1
    if top == 0:
        return 0, box, 0.0, 0.0, 0.0
    steps = (-stride - 1, -stride, -stride + 1, -1, 1, stride - 1, stride, stride + 1)
    x0, y0, x1, y1 = w, h, -1, -1
    count = 0
    while top > 0:  # the components through the core, 8-connected
        top -= 1
        p = stack[top]
        y, x = p // stride - 1, p % stride - 1
        count += 1
        x0, x1, y0, y1 = min(x0, x), max(x1, x), min(y0, y), max(y1, y)
        for step in steps:
            q = p + step
            if mark[q] == 1:
                mark[q] = 2
                stack[top] = q
                top += 1
    box[0], box[1], box[2], box[3] = x0, y0, x1 - x0 + 1, y1 - y0 + 1
    values = np.empty(count, np.float32)
    k = 0
    for y in range(y0, y1 + 1):
        row = (y + 1) * stride + 1
        for x in range(x0, x1 + 1):
            if mark[row + x] == 2:
                values[k] = diff[y, x]
                k += 1
    contrast = _percentile_f32(values, contrast_q)
    if spread > max_spread_ratio * contrast:
        return 0, box, 0.0, 0.0, 0.0  # a textured background
    touching = (x0 == 0, y0 == 0, x1 == w - 1, y1 == h - 1)
    if touching[0] or touching[1] or touching[2] or touching[3]:
        for side in range(4):
            if touching[side] and open_sides[side]:
                return 1, box, 0.0, 0.0, 0.0
        return 0, box, 0.0, 0.0, 0.0
    # Partial pixels at the object's edge: the component dilated by one (inside the window:
    # it touches no side), each pixel counted by its contrast.
    area = sx = sy = 0.0
    for y in range(y0 - 1, y1 + 2):
        row = (y + 1) * stride + 1
        for x in range(x0 - 1, x1 + 2):
            near = False
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    if mark[row + dy * stride + x + dx] == 2:
                        near = True
            if not near:
                continue
            ratio = np.float32(diff[y, x] / contrast)
            cover = 0.0 if ratio < 0.0 else 1.0 if ratio > 1.0 else float(ratio)
            area += cover
            sx += cover * x
            sy += cover * y
    if area < 1.0:
        return 0, box, 0.0, 0.0, 0.0
    return 2, box, sx / area, sy / area, np.sqrt(area)


# --- the rescan: blocks searched again around the ego-motion's vector -------------------------


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _window_ssd(
    prev: F32, cur: F32, y0: int, x0: int, wy: int, wx: int, n: int, radius: int
) -> NDArray[np.float64]:
    """(2 radius + 1)^2 squared differences of ``cur``'s n x n block at (x0, y0) against the
    previous image's window from (wx, wy), its edge replicated beyond the image (as
    ``cv2.matchTemplate``'s TM_SQDIFF over the replicated window gives them)."""
    h, w = prev.shape
    side = n + 2 * radius
    window = np.empty((side, side), np.float32)
    for i in range(side):
        yy = min(max(wy + i, 0), h - 1)
        for j in range(side):
            window[i, j] = prev[yy, min(max(wx + j, 0), w - 1)]
    span = 2 * radius + 1
    ssd = np.empty((span, span), np.float64)
    for dy in range(span):
        for dx in range(span):
            total = np.float32(0.0)
            for i in range(n):
                for j in range(n):
                    d = cur[y0 + i, x0 + j] - window[dy + i, dx + j]
                    total += d * d
            ssd[dy, dx] = total
    return ssd


@numba.njit(cache=True, nogil=True)
def _vertex(left: float, centre: float, right: float) -> float:
    """Offset of the minimum of the parabola through three equally spaced values, in
    [-0.5, 0.5]; 0 where they do not curve upwards."""
    den = left - 2.0 * centre + right
    return min(max(0.5 * (left - right) / den, -0.5), 0.5) if den > 0 else 0.0


@numba.njit(cache=True, nogil=True, fastmath=True)
def rescan_blocks(
    prev: F32,
    cur: F32,
    u: F32,
    v: F32,
    predicted: F32,
    blocks: NDArray[np.intp],
    n: int,
    radius: int,
    floor: float,
    near: int,
    gain: float,
    apart: int,
    distinct: float,
) -> NDArray[np.bool_]:
    """Search ``blocks`` (flat indices) of the (rows, cols) field ``u, v`` again, exhaustively
    within ``radius`` px of ``predicted`` (the ego-motion's vectors), in place; True where a
    block's vector was replaced (see ``blockflow.rescan`` for the tests a match must pass).
    Clipped edge blocks, and blocks whose window lies more than a block beyond the image,
    are skipped."""
    h, w = cur.shape
    rows, cols = u.shape
    replaced = np.zeros((rows, cols), np.bool_)
    reach = radius + n
    span = 2 * radius + 1
    for k in blocks:
        r, c = k // cols, k % cols
        y0, x0 = r * n, c * n
        if y0 + n > h or x0 + n > w:
            continue
        # Where the ego-motion says the block was: the window's corner in the previous image.
        wx = int(np.rint(x0 - np.float64(predicted[r, c, 0]))) - radius
        wy = int(np.rint(y0 - np.float64(predicted[r, c, 1]))) - radius
        if wx < -reach or wy < -reach or wx + n + 2 * radius > w + reach:
            continue
        if wy + n + 2 * radius > h + reach:
            continue
        if n == FULL:  # constant sizes: unrolled, vectorised
            ssd = _window_ssd(prev, cur, y0, x0, wy, wx, FULL, radius)
        else:
            ssd = _window_ssd(prev, cur, y0, x0, wy, wx, n, radius)
        my = mx = 0
        for dy in range(span):
            for dx in range(span):
                if ssd[dy, dx] < ssd[my, mx]:
                    my, mx = dy, dx
        best = ssd[my, mx] + floor
        if max(abs(mx - radius), abs(my - radius)) <= near:
            continue
        ego = ssd[radius, radius]  # (all finite: fastmath may assume so)
        for dy in range(radius - 1, radius + 2):
            for dx in range(radius - 1, radius + 2):
                ego = min(ego, ssd[dy, dx])
        if not best < gain * ego:
            continue
        if not (0 < mx < 2 * radius and 0 < my < 2 * radius):
            continue  # at the window's edge: the true minimum may lie beyond
        other, seen = 0.0, False  # the best match more than ``apart`` px away
        for dy in range(span):
            for dx in range(span):
                if (abs(dy - my) > apart or abs(dx - mx) > apart) and (
                    not seen or ssd[dy, dx] < other
                ):
                    other, seen = ssd[dy, dx], True
        if seen and not best < distinct * other:
            continue
        at = ssd[my, mx]
        sx = _vertex(ssd[my, mx - 1], at, ssd[my, mx + 1])
        sy = _vertex(ssd[my - 1, mx], at, ssd[my + 1, mx])
        u[r, c] = x0 - (wx + mx + sx)
        v[r, c] = y0 - (wy + my + sy)
        replaced[r, c] = True
    return replaced


# --- association of points to predictions --------------------------------------------------


@numba.njit(cache=True, nogil=True)
def associate(
    predicted: NDArray[np.float64], found: NDArray[np.float64], gate: NDArray[np.float64]
) -> NDArray[np.int64]:
    """(k, 2) pairs (predicted index, found index): greedy, nearest first (ties in the order
    of the predicted index, then the found one), each found point (m, 2) at most once, each
    inside its prediction's (n, 2) ``gate`` (n,)."""
    n, m = predicted.shape[0], found.shape[0]
    pairs = np.empty((n * m, 2), np.int64)
    dist = np.empty(n * m, np.float64)
    k = 0
    for i in range(n):
        for j in range(m):
            d = np.hypot(found[j, 0] - predicted[i, 0], found[j, 1] - predicted[i, 1])
            if d <= gate[i]:
                pairs[k, 0], pairs[k, 1] = i, j
                dist[k] = d
                k += 1
    order = _smallest_first(dist[:k], k)
    taken_p = np.zeros(n, np.bool_)
    taken_f = np.zeros(m, np.bool_)
    out = np.empty((min(n, m), 2), np.int64)
    t = 0
    for q in order:
        i, j = pairs[q, 0], pairs[q, 1]
        if taken_p[i] or taken_f[j]:
            continue
        taken_p[i] = taken_f[j] = True
        out[t, 0], out[t, 1] = i, j
        t += 1
    return out[:t]
