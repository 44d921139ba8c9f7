"""The prefilter: reduction, spatial and temporal smoothing, and what it refuses."""

from __future__ import annotations

import numpy as np
import pytest

from service.config import PrefilterConfig
from service.vision.prefilter import prefilter, working_shape


def _noise(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width), dtype=np.uint8)


@pytest.mark.parametrize(
    ("level", "shape", "expected"),
    [
        (0, (48, 64), (48, 64)),
        (1, (48, 64), (24, 32)),
        (1, (49, 65), (25, 33)),
        (2, (50, 70), (13, 18)),
    ],
)
def test_reduction_gives_the_working_shape(
    level: int, shape: tuple[int, int], expected: tuple[int, int]
) -> None:
    """Each pyramid level halves the size, rounding up, and the scale says by how much."""
    cfg = PrefilterConfig(pyramid_level=level)
    out = prefilter(_noise(*shape), cfg, None)
    assert out.image.shape == expected == working_shape(*shape, cfg)
    assert out.scale == 2.0**level
    assert out.image.dtype == np.float32


def test_reduction_averages_each_block_of_input_pixels() -> None:
    """Without smoothing, working pixel i is the (8-bit) mean of input pixels 2i and 2i + 1."""
    gray = _noise(32, 48, seed=1)
    out = prefilter(gray, PrefilterConfig(sigma_px=0.0, pyramid_level=1), None).image
    expected = gray.astype(np.float32).reshape(16, 2, 24, 2).mean(axis=(1, 3))
    assert np.abs(out - expected).max() <= 0.5


def test_no_reduction_no_smoothing_is_the_frame_as_float() -> None:
    """Level 0 and sigma 0 give the grey frame itself as float32."""
    gray = _noise(20, 30, seed=2)
    out = prefilter(gray, PrefilterConfig(sigma_px=0.0, pyramid_level=0), None).image
    assert np.array_equal(out, gray.astype(np.float32))


def test_spatial_smoothing_lowers_noise_and_keeps_the_mean() -> None:
    """Gaussian smoothing shrinks pixel noise and leaves a flat frame's level alone."""
    cfg = PrefilterConfig(sigma_px=1.5, pyramid_level=0)
    gray = _noise(64, 64, seed=3)
    out = prefilter(gray, cfg, None).image
    assert float(out.std()) < 0.4 * float(gray.std())
    assert float(out.mean()) == pytest.approx(float(gray.mean()), abs=1.0)
    flat = prefilter(np.full((32, 32), 77, np.uint8), cfg, None).image
    assert np.allclose(flat, 77.0, atol=1e-3)


def test_temporal_filter_blends_the_previous_output() -> None:
    """With temporal_alpha the output is that share of the previous output plus the rest."""
    cfg = PrefilterConfig(sigma_px=0.0, pyramid_level=0, temporal_alpha=0.25)
    previous = np.full((16, 16), 200.0, np.float32)
    out = prefilter(np.full((16, 16), 100, np.uint8), cfg, previous).image
    assert np.allclose(out, 0.75 * 100.0 + 0.25 * 200.0)


def test_temporal_filter_skips_a_previous_output_of_another_size() -> None:
    """A previous output of a different shape is ignored, not broadcast."""
    cfg = PrefilterConfig(sigma_px=0.0, pyramid_level=0, temporal_alpha=0.5)
    out = prefilter(np.full((16, 16), 100, np.uint8), cfg, np.zeros((8, 8), np.float32)).image
    assert np.allclose(out, 100.0)


@pytest.mark.parametrize(
    ("gray", "message"),
    [
        (np.zeros((16, 16), np.float32), "gray must be uint8"),
        (np.zeros((16, 16, 3), np.uint8), "gray must be a non-empty 2-D"),
        (np.zeros((0, 16), np.uint8), "gray must be a non-empty 2-D"),
        ([[1, 2], [3, 4]], "gray must be a numpy array"),
    ],
)
def test_bad_frames_raise_value_error_naming_gray(gray: object, message: str) -> None:
    """Anything but a non-empty 2-D uint8 array raises ValueError naming the input."""
    with pytest.raises(ValueError, match=message):
        prefilter(gray, PrefilterConfig(), None)  # type: ignore[arg-type]
