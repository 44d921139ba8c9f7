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
detection leaves, and the object is the top-hat. Over a textured background, or when the object
overflows the window, nothing reliable comes out: the detection keeps its blocks. Pure.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import DetectConfig
from service.messages import Detection
from service.vision.numeric import median, percentile

F32 = NDArray[np.float32]

_RING_PX = 3  # width of the background ring at the window's edge
_CONTRAST_PERCENTILE = 90.0  # the object's contrast: this percentile of its pixels' difference
_MAX_SPREAD_RATIO = 0.35  # background spread above this fraction of the contrast: textured


def block_size_px(det: Detection) -> float:
    """The size a detection's blocks give: the square root of its box's area."""
    return math.sqrt(max(det.bbox_px[2] * det.bbox_px[3], 1))


def refine_extent(
    det: Detection, gray: NDArray[np.uint8], block_px: int, cfg: DetectConfig
) -> Detection:
    """The detection with its centre, box and size from its own pixels where they stand out
    from a plain background; else with its size from its blocks (``size_px`` always set).

    The background is first the ring's median (sky, haze, a smooth field). Where that fails (a
    ring across the horizon: bright sky above, darker ground below, reads as texture), it is
    what a closing (a dark object) or an opening (a bright one) by a square larger than the
    detection leaves: the object is removed, the sky and the ground and the edge between them
    stay, and the object's pixels are the top-hat that remains. An object at our own altitude,
    the one on a collision course, sits on the horizon; without this its size would come in
    whole blocks, and its looming would show only when it spans another block."""
    fallback = replace(det, size_px=block_size_px(det))
    h, w = gray.shape
    x, y, bw, bh = det.bbox_px
    pad = max(block_px, 2 * _RING_PX + 1)
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + bw + pad, w), min(y + bh + pad, h)
    if x1 - x0 <= 2 * _RING_PX + 1 or y1 - y0 <= 2 * _RING_PX + 1:
        return fallback
    window = gray[y0:y1, x0:x1].astype(np.float32)
    ring = np.ones(window.shape, bool)
    ring[_RING_PX:-_RING_PX, _RING_PX:-_RING_PX] = False
    core = (slice(y - y0, y - y0 + bh), slice(x - x0, x - x0 + bw))
    for difference in (_against_ring, _against_top_hat):
        found = _extent(difference(window, ring, core, max(bw, bh) + 1), ring, core, cfg)
        if found is not None:
            box, center, size = found
            return replace(
                det,
                bbox_px=(x0 + box[0], y0 + box[1], box[2], box[3]),
                center_px=(center[0] + x0, center[1] + y0),
                size_px=size,
                span_px=float(max(box[2], box[3])),
            )
    return fallback


_Core = tuple[slice, slice]


def _against_ring(window: F32, ring: NDArray[np.bool_], _core: _Core, _side: int) -> F32:
    """|pixel - the ring's median|."""
    return np.asarray(np.abs(window - median(window[ring])), np.float32)


def _against_top_hat(window: F32, _ring: NDArray[np.bool_], core: _Core, side: int) -> F32:
    """The dark top-hat (closing - pixel) or the bright one (pixel - opening) by a ``side``
    square, whichever is the stronger inside the detection's blocks."""
    square = cv2.getStructuringElement(cv2.MORPH_RECT, (side, side))
    dark = cv2.morphologyEx(window, cv2.MORPH_CLOSE, square) - window
    bright = window - cv2.morphologyEx(window, cv2.MORPH_OPEN, square)
    strong = percentile(dark[core].ravel(), _CONTRAST_PERCENTILE) >= percentile(
        bright[core].ravel(), _CONTRAST_PERCENTILE
    )
    return np.asarray(dark if strong else bright, np.float32)


def _extent(
    diff: F32, ring: NDArray[np.bool_], core: _Core, cfg: DetectConfig
) -> tuple[tuple[int, int, int, int], tuple[float, float], float] | None:
    """(box, centre, size) in window pixels of the object ``diff`` shows (how far each pixel
    is from the background); None when nothing reliable comes out."""
    spread = 1.4826 * median(diff[ring])  # the ring's median absolute deviation
    mask = (diff > max(cfg.extent_k_spread * spread, cfg.extent_min_contrast)).astype(np.uint8)
    count, labels = cv2.connectedComponents(mask, connectivity=8)
    # The object: the components that reach into the detection's own blocks.
    keep = np.bincount(labels[core].ravel(), minlength=count) > 0
    keep[0] = False  # the background
    if not keep.any():
        return None
    selected = keep[labels]
    sx, sy, sw, sh = cv2.boundingRect(selected.astype(np.uint8))
    touches = sx == 0 or sy == 0 or sx + sw == diff.shape[1] or sy + sh == diff.shape[0]
    contrast = percentile(diff[selected], _CONTRAST_PERCENTILE)
    if touches or spread > _MAX_SPREAD_RATIO * contrast:
        return None  # overflowing the window, or a textured background
    # Partial pixels at the object's edge: dilate by one and count each by its contrast.
    edge = cv2.dilate(selected.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    cover = np.where(edge, np.clip(diff / contrast, 0.0, 1.0), 0.0)
    area = float(cover.sum())
    if area < 1.0:
        return None
    rows, cols = np.indices(diff.shape)
    center = (float((cover * cols).sum() / area), float((cover * rows).sum() / area))
    return (sx, sy, sw, sh), center, math.sqrt(area)
