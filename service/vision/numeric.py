"""Small numeric helpers the frame path calls dozens of times a frame."""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray


def median(values: NDArray[np.floating]) -> float:
    """``float(np.median(values))`` of a non-empty 1-D float array, to the bit (NaN if any value
    is NaN; the mean of the two middle values in the array's own precision).

    One partition, as ``np.median`` does, without its layers of dispatch, which cost more than
    the partition itself on the few hundred values a frame's statistics take."""
    n = values.size
    if values.ndim != 1 or n == 0:
        raise ValueError(f"median: expected a non-empty 1-D array, got shape {values.shape}")
    h = n // 2
    part = values.copy()
    part.partition((h - 1, h, n - 1) if n % 2 == 0 else (h, n - 1))
    if math.isnan(part[n - 1]):
        return math.nan
    if n % 2:
        return float(part[h])
    return float((part[h - 1] + part[h]) / 2)


def inverse(matrix: NDArray[np.floating]) -> NDArray[np.float64]:
    """``np.linalg.inv`` of a 3x3 matrix (as float64), read-only, remembered for the last few
    distinct matrices: one frame's ego-motion is inverted by the tracker, the appearance watch
    and the flow step, and each inversion costs more in numpy's checks than in arithmetic.
    Raises ``np.linalg.LinAlgError`` for a singular matrix, as numpy does."""
    m = np.ascontiguousarray(matrix, np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"inverse: expected a 3x3 matrix, got shape {m.shape}")
    return _inverse_of(m.tobytes())


@functools.lru_cache(maxsize=8)
def _inverse_of(key: bytes) -> NDArray[np.float64]:
    inv = np.asarray(np.linalg.inv(np.frombuffer(key, np.float64).reshape(3, 3)), np.float64)
    inv.flags.writeable = False
    return inv


def percentile(values: NDArray[np.number], q: float) -> float:
    """``float(np.percentile(values, q))`` of a non-empty 1-D array (numpy's default, linear
    method), to the bit: NaN if any value is NaN; float arrays interpolate in their own
    precision, integer ones in float64, as numpy does."""
    n = values.size
    if values.ndim != 1 or n == 0:
        raise ValueError(f"percentile: expected a non-empty 1-D array, got shape {values.shape}")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile: q must be in [0, 100], got {q}")
    virtual = (n - 1) * (q / 100.0)
    below = min(math.floor(virtual), n - 1)
    above = min(below + 1, n - 1)
    part = values.copy() if values.dtype.kind == "f" else values.astype(np.float64)
    part.partition(sorted({0, below, above, n - 1}))
    if math.isnan(part[n - 1]):
        return math.nan
    a, b = part[below], part[above]
    if virtual >= n - 1:
        return float(part[n - 1])
    t = virtual - below
    step = b - a
    # numpy's lerp: from the nearer end (a + (b - a) t, or b - (b - a)(1 - t) from t = 0.5).
    return float(b - step * (1 - t) if t >= 0.5 else a + step * t)
