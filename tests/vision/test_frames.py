"""Frame validation: what the vision core accepts, and how it says no."""

from __future__ import annotations

import numpy as np
import pytest

from service.errors import FrameError
from service.vision.frames import to_gray


def test_bgr_uint8_becomes_grey() -> None:
    """A BGR camera frame is converted to one 8-bit channel of the same size."""
    out = to_gray(np.full((32, 48, 3), 100, np.uint8))
    assert out.shape == (32, 48)
    assert out.dtype == np.uint8


def test_float_frame_in_unit_range_is_scaled() -> None:
    """Float frames in [0, 1] map to 0..255."""
    assert to_gray(np.full((32, 32), 1.0, np.float32))[0, 0] == 255


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((32, 32), np.int32), "unsupported dtype int32"),
        (np.zeros((32, 32, 2), np.uint8), "got 2"),
        (np.zeros((32, 32, 3, 1), np.uint8), "2-D grey or 3-D colour"),
        (np.full((32, 32), np.nan, np.float32), "NaN"),
        (np.zeros((8, 8), np.uint8), "too small"),
    ],
)
def test_bad_frames_raise_frame_error_naming_the_problem(image: np.ndarray, message: str) -> None:
    """Wrong dtype, channel count, rank, NaN or a tiny frame: FrameError (a ValueError)."""
    with pytest.raises(FrameError, match=message) as info:
        to_gray(image, "frame 7")
    assert isinstance(info.value, ValueError)
    assert "frame 7" in str(info.value)
