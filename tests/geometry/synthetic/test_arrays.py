"""Row-wise vector helpers and the running filters that replace scipy.ndimage in the generator."""

import numpy as np
import pytest
from scipy import ndimage

from geometry.synthetic.arrays import normalized_rows, rotate_rows, row_dot, running_max, running_min


def test_row_helpers_match_matrix_algebra():
    rng = np.random.default_rng(0)
    v = rng.standard_normal((50, 3)).astype(np.float32)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    assert np.allclose(rotate_rows(v, q), v @ q.T, atol=1e-5)
    assert np.allclose(row_dot(v, 2 * v), 2 * (v**2).sum(1), rtol=1e-5)
    assert np.allclose(np.linalg.norm(normalized_rows(v), axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("size", [1, 3, 7, 15, 45])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_running_filters_equal_scipy_nearest(size, dtype):
    # Exactly (max and min are exact), including arrays shorter than the window.
    for n in (5, 100):
        a = np.random.default_rng(size + n).standard_normal(n).astype(dtype)
        hi, lo = running_max(a, size), running_min(a, size)
        assert hi.dtype == lo.dtype == dtype
        assert np.array_equal(hi, ndimage.maximum_filter1d(a, size, mode="nearest"))
        assert np.array_equal(lo, ndimage.minimum_filter1d(a, size, mode="nearest"))


@pytest.mark.parametrize("size", [7, 15])
def test_two_dimensional_running_max_equals_scipy_wrap(size):
    a = np.random.default_rng(size).standard_normal((40, 64)).astype(np.float32)
    box = running_max(running_max(a, size, 0, "wrap"), size, 1, "wrap")
    assert np.array_equal(box, ndimage.maximum_filter(a, size=size, mode="wrap"))


def test_running_filters_reject_even_windows_and_unknown_modes():
    with pytest.raises(ValueError, match="odd"):
        running_max(np.zeros(8), 4)
    with pytest.raises(ValueError, match="mode"):
        running_min(np.zeros(8), 3, mode="reflect")
