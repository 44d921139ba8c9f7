"""Validation of frames entering the vision core: one place that says what a frame must be."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from service.errors import FrameError

_FLOAT_DTYPES = (np.float32, np.float64)


def to_gray(image: NDArray[np.generic], name: str = "frame") -> NDArray[np.uint8]:
    """Return the frame as 8-bit grey, or raise FrameError naming what is wrong with it.

    Accepted: uint8 grey (H, W) or (H, W, 1), BGR (H, W, 3), BGRA (H, W, 4); uint16 (scaled);
    float frames in [0, 1] (NaN or infinity rejected). Anything else is a user's mistake.
    """
    if not isinstance(image, np.ndarray):
        raise FrameError(f"{name}: expected a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3):
        raise FrameError(
            f"{name}: expected a 2-D grey or 3-D colour image, got shape {image.shape}"
        )
    if image.ndim == 3 and image.shape[2] not in (3, 4):
        raise FrameError(f"{name}: expected 1, 3 (BGR) or 4 (BGRA) channels, got {image.shape[2]}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise FrameError(f"{name}: frame of {image.shape[1]}x{image.shape[0]} is too small")
    img8: NDArray[np.uint8]
    if image.dtype == np.uint8:
        img8 = np.asarray(image, dtype=np.uint8)
    elif image.dtype == np.uint16:
        img8 = (np.asarray(image, dtype=np.uint16) >> 8).astype(np.uint8)
    elif image.dtype in _FLOAT_DTYPES:
        as_float = np.asarray(image, dtype=np.float64)
        if not np.isfinite(as_float).all():
            raise FrameError(f"{name}: float frame contains NaN or infinity")
        img8 = np.clip(as_float * 255.0 + 0.5, 0, 255).astype(np.uint8)
    else:
        raise FrameError(
            f"{name}: unsupported dtype {image.dtype} (expected uint8, uint16 or float in [0, 1])"
        )
    if img8.ndim == 2:
        return np.ascontiguousarray(img8)
    code = cv2.COLOR_BGR2GRAY if img8.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
    return np.asarray(cv2.cvtColor(img8, code), dtype=np.uint8)
