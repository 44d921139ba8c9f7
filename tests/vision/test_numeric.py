"""The frame path's numeric helpers give numpy's own results, to the bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from service.vision.numeric import inverse, median, percentile

_FLOATS = st.sampled_from([np.float32, np.float64])


@settings(max_examples=300, deadline=None)
@given(
    data=st.data(),
    dtype=_FLOATS,
    n=st.integers(1, 400),
)
def test_median_is_numpys_to_the_bit(data: st.DataObject, dtype: type, n: int) -> None:
    # Repeated values, both signs, wide and narrow ranges: ties and the two-middle mean.
    elements = st.floats(-1e6, 1e6, width=32 if dtype is np.float32 else 64, allow_nan=False)
    values = data.draw(hnp.arrays(dtype, n, elements=elements | st.sampled_from([0.0, 1.5, -2.0])))
    before = values.copy()
    expected = float(np.median(values))
    got = median(values)
    assert got == expected
    assert type(got) is float
    np.testing.assert_array_equal(values, before)  # the input is left as it was


def test_median_of_an_even_count_averages_in_the_arrays_precision() -> None:
    # float32: (a + b) / 2 rounds in float32, as numpy does, not in float64.
    values = np.array([16777216.0, 16777218.0, 1.0, 3e7], np.float32)
    assert median(values) == float(np.median(values))
    assert median(np.array([1.0, 2.0])) == 1.5
    assert median(np.array([7.0])) == 7.0


def test_median_with_a_nan_is_nan_as_numpys() -> None:
    values = np.array([1.0, np.nan, 3.0, 2.0, 5.0])
    assert math.isnan(median(values))
    assert math.isnan(float(np.median(values)))


@pytest.mark.parametrize("bad", [np.zeros(0), np.zeros((3, 3))])
def test_median_names_what_it_expects(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="non-empty 1-D array"):
        median(bad)


@settings(max_examples=100, deadline=None)
@given(hnp.arrays(np.float64, (3, 3), elements=st.floats(-10, 10)))
def test_inverse_is_numpys_and_read_only(matrix: np.ndarray) -> None:
    try:
        expected = np.linalg.inv(matrix)
    except np.linalg.LinAlgError:
        with pytest.raises(np.linalg.LinAlgError):
            inverse(matrix)
        return
    got = inverse(matrix)
    np.testing.assert_array_equal(got, expected)
    assert not got.flags.writeable
    np.testing.assert_array_equal(inverse(matrix.copy()), expected)  # again, by value


def test_inverse_of_a_changed_matrix_is_the_new_ones() -> None:
    m = np.diag([2.0, 4.0, 1.0])
    first = inverse(m)
    m[0, 0] = 8.0  # the caller's array changed in place: its new value counts
    np.testing.assert_array_equal(inverse(m), np.linalg.inv(m))
    assert first[0, 0] == 0.5


def test_inverse_names_what_it_expects() -> None:
    with pytest.raises(ValueError, match="3x3"):
        inverse(np.eye(2))


@settings(max_examples=300, deadline=None)
@given(
    data=st.data(),
    dtype=st.sampled_from([np.float32, np.float64, np.uint8, np.int32]),
    n=st.integers(1, 300),
    q=st.floats(0.0, 100.0) | st.sampled_from([0.0, 50.0, 75.0, 90.0, 100.0]),
)
def test_percentile_is_numpys_to_the_bit(
    data: st.DataObject, dtype: type, n: int, q: float
) -> None:
    if np.dtype(dtype).kind == "f":
        width = 32 if dtype is np.float32 else 64
        elements = st.floats(-1e6, 1e6, width=width, allow_nan=False)
    else:
        info = np.iinfo(dtype)
        elements = st.integers(max(int(info.min), -(10**6)), min(int(info.max), 10**6))
    values = data.draw(hnp.arrays(dtype, n, elements=elements))
    before = values.copy()
    assert percentile(values, q) == float(np.percentile(values, q))
    np.testing.assert_array_equal(values, before)


def test_percentile_with_a_nan_is_nan_and_bad_input_is_named() -> None:
    assert math.isnan(percentile(np.array([1.0, np.nan, 2.0]), 90.0))
    with pytest.raises(ValueError, match="non-empty 1-D array"):
        percentile(np.zeros(0), 50.0)
    with pytest.raises(ValueError, match=r"q must be in \[0, 100\]"):
        percentile(np.ones(3), 101.0)
