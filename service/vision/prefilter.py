"""Spatio-temporal Gaussian smoothing of the grey frame (the paper's prefilter).

Spatial smoothing raises the SNR of the SAD criterion and attenuates aliasing; the optional
reduction by pyramid levels (each a 5-tap Gaussian and a decimation) removes high-frequency noise
at the cost of very small objects; the temporal part is a first-order recursive filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import PrefilterConfig

F32 = NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class Prefiltered:
    """A smoothed working image and the factor from its pixels to input-frame pixels."""

    image: F32
    scale: float  # input px per working px (2**pyramid_level)


def prefilter(gray: NDArray[np.uint8], cfg: PrefilterConfig, previous: F32 | None) -> Prefiltered:
    """Smooth (and reduce) one grey frame; ``previous`` is the last output, for the temporal part.

    The recursive temporal filter is only applied when ``previous`` has the same shape; a size
    change is caught upstream.
    """
    img: NDArray[np.generic] = gray
    for _ in range(cfg.pyramid_level):
        img = cv2.pyrDown(img)
    work = img.astype(np.float32)
    if cfg.sigma_px > 0.0:
        work = cv2.GaussianBlur(work, (0, 0), cfg.sigma_px)
    if cfg.temporal_alpha > 0.0 and previous is not None and previous.shape == work.shape:
        work = cv2.addWeighted(work, 1.0 - cfg.temporal_alpha, previous, cfg.temporal_alpha, 0.0)
    return Prefiltered(image=np.asarray(work, dtype=np.float32), scale=float(2**cfg.pyramid_level))
