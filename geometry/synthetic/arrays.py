"""Small numpy helpers of the generator: row-wise vector algebra and running max/min filters.

Performance note: no BLAS in the per-frame path. On this 2-core machine OpenBLAS worker threads that spin
after even a tiny matrix product roughly halved the speed of the numpy code around them.

The running filters replace ``scipy.ndimage.maximum_filter`` / ``minimum_filter1d`` (odd window, centred,
``nearest`` or ``wrap`` borders) so the package needs numpy and OpenCV only; max and min are exact, so the
results are bit for bit those of scipy.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotate_rows", "row_dot", "normalized_rows", "running_max", "running_min"]


def rotate_rows(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for ``N,3`` float32 rows and a ``3,3`` rotation, without BLAS (whose idle worker threads
    spin on this 2-core machine and cost more than the product)."""
    R = np.asarray(R, np.float32)
    out = np.empty(v.shape, np.float32)
    for i in range(3):
        out[:, i] = v[:, 0] * R[i, 0] + v[:, 1] * R[i, 1] + v[:, 2] * R[i, 2]
    return out


def row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of ``N,3`` arrays (einsum: numpy's sum over a length-3 axis is slow)."""
    return np.einsum("ij,ij->i", a, b)


def normalized_rows(a: np.ndarray, eps: float = 0.0) -> np.ndarray:
    """Rows of ``a`` (``N,3``) divided by their length (plus ``eps``)."""
    return a / (np.sqrt(row_dot(a, a))[:, None] + eps)


def _running(a: np.ndarray, size: int, axis: int, mode: str, op) -> np.ndarray:
    if size < 1 or size % 2 == 0:
        raise ValueError(f"size must be odd and positive, got {size}")
    if mode not in ("nearest", "wrap"):
        raise ValueError(f"mode must be 'nearest' or 'wrap', got {mode!r}")
    a = np.asarray(a)
    axis = axis % a.ndim
    n, half = a.shape[axis], size // 2
    pad = [(0, 0)] * a.ndim
    pad[axis] = (half, half)
    m = np.pad(a, pad, mode="edge" if mode == "nearest" else "wrap")

    def part(x: np.ndarray, start: int, stop: int | None) -> np.ndarray:
        index = [slice(None)] * x.ndim
        index[axis] = slice(start, stop)
        return x[tuple(index)]

    # Doubling: after each pass m[i] is the extreme of the padded input over [i, i + w).
    w = 1
    while 2 * w <= size:
        m = op(part(m, 0, -w), part(m, w, None))
        w *= 2
    # Two overlapping windows of w cover [i, i + size).
    return op(part(m, 0, n), part(m, size - w, size - w + n))


def running_max(a: np.ndarray, size: int, axis: int = -1, mode: str = "nearest") -> np.ndarray:
    """Maximum over a centred window of odd ``size`` along ``axis`` (same shape and dtype as ``a``);
    ``mode`` ``"nearest"`` repeats the edge values, ``"wrap"`` treats the axis as periodic (scipy's
    ``maximum_filter1d`` with those modes)."""
    return _running(a, size, axis, mode, np.maximum)


def running_min(a: np.ndarray, size: int, axis: int = -1, mode: str = "nearest") -> np.ndarray:
    """Minimum over a centred window of odd ``size`` along ``axis`` (see :func:`running_max`)."""
    return _running(a, size, axis, mode, np.minimum)
