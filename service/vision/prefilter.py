"""Spatio-temporal Gaussian smoothing of the grey frame (the paper's prefilter).

Spatial smoothing raises the SNR of the SAD criterion and attenuates aliasing; the optional
reduction by 2**pyramid_level (an area average: working pixel i covers input pixels
[i * 2**level, (i + 1) * 2**level)) removes high-frequency noise at the cost of very small
objects; the temporal part is a first-order recursive filter.
"""

from __future__ import annotations

import functools
import math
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


def working_shape(height: int, width: int, cfg: PrefilterConfig) -> tuple[int, int]:
    """(H, W) of the working image for an input frame of height x width."""
    f = 2**cfg.pyramid_level
    return -(-height // f), -(-width // f)


@functools.lru_cache(maxsize=8)
def _kernel(sigma_px: float) -> F32:
    """A Gaussian cut at 3 sigma (a memo: the configuration does not change)."""
    ksize = 2 * math.ceil(3.0 * sigma_px) + 1
    kernel = np.asarray(cv2.getGaussianKernel(ksize, sigma_px, cv2.CV_32F), np.float32)
    kernel.flags.writeable = False
    return kernel


def prefilter(gray: NDArray[np.uint8], cfg: PrefilterConfig, previous: F32 | None) -> Prefiltered:
    """Smooth (and reduce) one grey frame; ``previous`` is the last output, for the temporal part.

    The recursive temporal filter is only applied when ``previous`` has the same shape; a size
    change is caught upstream. Raises ValueError, naming ``gray``, for anything but a 2-D
    uint8 image.
    """
    # ValueError, not TypeError, for every bad input: one exception for callers to catch.
    if not isinstance(gray, np.ndarray):
        raise ValueError(  # noqa: TRY004
            f"prefilter: gray must be a numpy array, got {type(gray).__name__}"
        )
    if gray.dtype != np.uint8:
        raise ValueError(f"prefilter: gray must be uint8, got {gray.dtype}")
    if gray.ndim != 2 or gray.size == 0:
        raise ValueError(f"prefilter: gray must be a non-empty 2-D image, got shape {gray.shape}")
    img: NDArray[np.uint8] = gray
    if cfg.pyramid_level > 0:
        # One area average in 8 bits (a fifth of the cost of pyrDown, whose Gaussian the blur
        # below supersedes; its rounding is far below the sensor noise), and it keeps pixel
        # centres where the pipeline maps them.
        hs, ws = working_shape(gray.shape[0], gray.shape[1], cfg)
        img = np.asarray(cv2.resize(gray, (ws, hs), interpolation=cv2.INTER_AREA), np.uint8)
    if cfg.sigma_px > 0.0:
        k = _kernel(cfg.sigma_px)
        # Straight from uint8 to float32: no rounding of the smoothed values.
        work = cv2.sepFilter2D(img, cv2.CV_32F, k, k, borderType=cv2.BORDER_REPLICATE)
    else:
        work = img.astype(np.float32)
    if cfg.temporal_alpha > 0.0 and previous is not None and previous.shape == work.shape:
        work = cv2.addWeighted(work, 1.0 - cfg.temporal_alpha, previous, cfg.temporal_alpha, 0.0)
    return Prefiltered(image=np.asarray(work, dtype=np.float32), scale=float(2**cfg.pyramid_level))
