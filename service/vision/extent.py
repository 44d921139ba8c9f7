"""The pixel extent of a detection: its centre and size finer than the blocks that found it.

A detection's blocks are 16 px apart at the default settings, so its box and centre jump by a
block as the object drifts across block borders, and its size comes in whole blocks: a size
growth rate (looming, time to contact) fitted to that is noise, and so is a line-of-sight rate
differenced from the centre. Against a plain background (sky, haze, a smooth field: where an
airborne object is usually seen) the object's own pixels tell more: those that differ from the
background around it. The background is the median of a ring of pixels around the blocks, its
spread their median absolute deviation; object pixels differ from it by more than
``extent_k_spread`` spreads and at least ``extent_min_contrast`` grey levels. The size is the
square root of the object's area counted with partial pixels (a pixel at half the object's
contrast is half covered), the centre that area's centroid. Where the ring straddles the
horizon (bright sky above, darker ground below) the ring's median fails; the background is then
what a closing (a dark object) or an opening (a bright one) by a square larger than the
detection leaves, and the object is the top-hat. Against a plain background, an object that
runs past the window (a helicopter close by, of which only a rotor or the tail moved enough to
be found) is followed into a window grown to take it in, if what that finds is no line and has
moved. Over a textured background, or when the object overflows even the largest window,
nothing reliable comes out: the detection keeps its blocks. Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import DetectConfig
from service.messages import Detection
from service.vision import kernels
from service.vision.detect import Change
from service.vision.numeric import median, percentile

F32 = NDArray[np.float32]

_RING_PX = 3  # width of the background ring at the window's edge
_CONTRAST_PERCENTILE = 90.0  # the object's contrast: this percentile of its pixels' difference
_MAX_SPREAD_RATIO = 0.35  # background spread above this fraction of the contrast: textured
_MAX_PAD_PX = 64  # the window around a detection grows (doubling) up to this margin, pixels
_MAX_GROWN_ASPECT = 3.0  # ... and what it finds there is no longer than this times its width


def block_size_px(det: Detection) -> float:
    """The size a detection's blocks give: the square root of its box's area."""
    return math.sqrt(max(det.bbox_px[2] * det.bbox_px[3], 1))


def refine_extent(
    det: Detection,
    gray: NDArray[np.uint8],
    block_px: int,
    cfg: DetectConfig,
    change: Change | None = None,
) -> Detection:
    """The detection with its centre, box and size from its own pixels where they stand out
    from a plain background; else with its size from its blocks (``size_px`` always set).

    The background is first the ring's median (sky, haze, a smooth field). Where that fails (a
    ring across the horizon: bright sky above, darker ground below, reads as texture), it is
    what a closing (a dark object) or an opening (a bright one) by a square larger than the
    detection leaves: the object is removed, the sky and the ground and the edge between them
    stay, and the object's pixels are the top-hat that remains. An object at our own altitude,
    the one on a collision course, sits on the horizon; without this its size would come in
    whole blocks, and its looming would show only when it spans another block.

    Often only part of a large object moves enough to be found (the rotor or the tail of a
    helicopter close by): against a plain background its pixels run past the window, which
    then grows (doubling its margin up to ``_MAX_PAD_PX``, with the first window's background
    and threshold) until the object fits. What it takes in must not be a line (the horizon, a
    roof's edge: longer than ``_MAX_GROWN_ASPECT`` times its width) and must have moved: the
    motion-compensated ``change`` over it as high as a detection's must be (a cloud beside a
    small object has not)."""
    fallback = replace(det, size_px=block_size_px(det))
    first_pad = max(block_px, 2 * _RING_PX + 1)
    first = _window(gray, det.bbox_px, first_pad)
    if first is None:
        return fallback
    side = max(det.bbox_px[2], det.bbox_px[3]) + 1
    level = median(first.image[first.ring])
    for difference in (_against_ring, _against_top_hat):
        win, pad = first, first_pad
        diff = difference(win, level, side)
        spread = 1.4826 * median(diff[win.ring])  # the ring's median absolute deviation
        found = _extent(diff, win, spread, cfg)
        # Only against a plain background does a larger window see more of the same object
        # (a top-hat's overflow is as often its own border, the morphology's edge replication):
        # with the first window's background and threshold, the object's pixels go on.
        while isinstance(found, _Overflow) and difference is _against_ring and pad < _MAX_PAD_PX:
            pad *= 2
            grown = _window(gray, det.bbox_px, pad)
            if grown is None:
                break
            win = grown
            found = _extent(difference(win, level, side), win, spread, cfg)
        if found is None or isinstance(found, _Overflow):
            continue
        (bx, by, bw, bh), center, size = found
        box = (win.x0 + bx, win.y0 + by, bw, bh)
        if pad > first_pad and not _grown_is_object(box, change, block_px, cfg):
            return fallback
        return replace(
            det,
            bbox_px=box,
            center_px=(center[0] + win.x0, center[1] + win.y0),
            size_px=size,
            span_px=float(max(bw, bh)),
        )
    return fallback


@dataclass(frozen=True, slots=True)
class _Window:
    """The pixels around a detection: the ring at the window's edge is the background, the
    core the detection's own blocks; ``open_sides`` (left, top, right, bottom) are those not at
    the frame's edge (where the window could grow)."""

    x0: int
    y0: int
    image: F32
    ring: NDArray[np.bool_]
    core: tuple[slice, slice]
    open_sides: tuple[bool, bool, bool, bool]


def _window(gray: NDArray[np.uint8], bbox: tuple[int, int, int, int], pad: int) -> _Window | None:
    h, w = gray.shape
    x, y, bw, bh = bbox
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + bw + pad, w), min(y + bh + pad, h)
    if x1 - x0 <= 2 * _RING_PX + 1 or y1 - y0 <= 2 * _RING_PX + 1:
        return None
    ring = np.ones((y1 - y0, x1 - x0), bool)
    ring[_RING_PX:-_RING_PX, _RING_PX:-_RING_PX] = False
    return _Window(
        x0,
        y0,
        gray[y0:y1, x0:x1].astype(np.float32),
        ring,
        (slice(y - y0, y - y0 + bh), slice(x - x0, x - x0 + bw)),
        (x0 > 0, y0 > 0, x1 < w, y1 < h),
    )


def _against_ring(win: _Window, level: float, _side: int) -> F32:
    """|pixel - the background's ``level``| (the first window's ring median)."""
    return np.asarray(np.abs(win.image - np.float32(level)), np.float32)


def _against_top_hat(win: _Window, _level: float, side: int) -> F32:
    """The dark top-hat (closing - pixel) or the bright one (pixel - opening) by a ``side``
    square, whichever is the stronger inside the detection's blocks."""
    square = cv2.getStructuringElement(cv2.MORPH_RECT, (side, side))
    dark = cv2.morphologyEx(win.image, cv2.MORPH_CLOSE, square) - win.image
    bright = win.image - cv2.morphologyEx(win.image, cv2.MORPH_OPEN, square)
    strong = percentile(dark[win.core].ravel(), _CONTRAST_PERCENTILE) >= percentile(
        bright[win.core].ravel(), _CONTRAST_PERCENTILE
    )
    return np.asarray(dark if strong else bright, np.float32)


class _Overflow:
    """The object runs past the window on a side where the frame goes on."""


_OVERFLOW = _Overflow()


def _extent(
    diff: F32, win: _Window, spread: float, cfg: DetectConfig
) -> tuple[tuple[int, int, int, int], tuple[float, float], float] | _Overflow | None:
    """(box, centre, size) in window pixels of the object ``diff`` shows (how far each pixel
    is from the background, whose spread is ``spread``); ``_OVERFLOW`` when it reaches a side
    of the window where the frame goes on; None when nothing reliable comes out (one compiled
    pass: ``kernels.object_extent``)."""
    rows, cols = win.core
    # The core as numpy would slice it (the kernel reads it unchecked): within the window.
    r0, r1, _ = rows.indices(diff.shape[0])
    c0, c1, _ = cols.indices(diff.shape[1])
    status, box, cx, cy, size = kernels.object_extent(
        np.ascontiguousarray(diff, np.float32),
        np.array([r0, max(r1, r0), c0, max(c1, c0)], np.int64),
        max(cfg.extent_k_spread * spread, cfg.extent_min_contrast),
        spread,
        np.array(win.open_sides, np.bool_),
        _MAX_SPREAD_RATIO,
        _CONTRAST_PERCENTILE,
    )
    if status == 0:
        return None
    if status == 1:
        return _OVERFLOW
    bx, by, bw, bh = (int(v) for v in box)
    return (bx, by, bw, bh), (cx, cy), size


def _grown_is_object(
    box: tuple[int, int, int, int], change: Change | None, block_px: int, cfg: DetectConfig
) -> bool:
    """Whether what a grown window found is an object: not a line, and (where the change is
    known) changed as much over its blocks as a detection's block must."""
    _, _, bw, bh = box
    if max(bw, bh) > _MAX_GROWN_ASPECT * min(bw, bh):
        return False
    if change is None or cfg.change_ratio <= 0:
        return True
    return _change_over(change, box, block_px) >= cfg.change_ratio * change.typical


def _change_over(change: Change, box: tuple[int, int, int, int], block_px: int) -> float:
    """The mean change peak over the blocks a box covers."""
    x, y, w, h = box
    rows, cols = change.peak.shape
    c0, c1 = x // block_px, min(-(-(x + w) // block_px), cols)
    r0, r1 = y // block_px, min(-(-(y + h) // block_px), rows)
    return float(change.peak[r0:r1, c0:c1].mean())
