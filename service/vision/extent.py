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
contrast is half covered), the centre that area's centroid. Over a textured background, or when
the object overflows the window, nothing reliable comes out: the detection keeps its blocks.
Pure.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import DetectConfig
from service.messages import Detection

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
    from a plain background; else with its size from its blocks (``size_px`` always set)."""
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
    background = float(np.median(window[ring]))
    spread = 1.4826 * float(np.median(np.abs(window[ring] - background)))
    diff = np.abs(window - background)
    mask = (diff > max(cfg.extent_k_spread * spread, cfg.extent_min_contrast)).astype(np.uint8)
    _, labels = cv2.connectedComponents(mask, connectivity=8)
    # The object: the components that reach into the detection's own blocks.
    core = labels[y - y0 : y - y0 + bh, x - x0 : x - x0 + bw]
    keep = np.unique(core[core > 0])
    if keep.size == 0:
        return fallback
    selected = np.isin(labels, keep)
    sx, sy, sw, sh = cv2.boundingRect(selected.astype(np.uint8))
    touches = sx == 0 or sy == 0 or sx + sw == window.shape[1] or sy + sh == window.shape[0]
    contrast = float(np.percentile(diff[selected], _CONTRAST_PERCENTILE))
    if touches or spread > _MAX_SPREAD_RATIO * contrast:
        return fallback  # overflowing the window, or a textured background
    # Partial pixels at the object's edge: dilate by one and count each by its contrast.
    edge = cv2.dilate(selected.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    cover = np.where(edge, np.clip(diff / contrast, 0.0, 1.0), 0.0)
    area = float(cover.sum())
    if area < 1.0:
        return fallback
    rows, cols = np.indices(window.shape)
    cx = float((cover * cols).sum() / area) + x0
    cy = float((cover * rows).sum() / area) + y0
    return replace(
        det,
        bbox_px=(x0 + sx, y0 + sy, sw, sh),
        center_px=(cx, cy),
        size_px=math.sqrt(area),
    )
