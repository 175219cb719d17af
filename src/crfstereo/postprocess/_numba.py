"""Numba kernels of MC-CNN's post-processing stages (``engine="numba"``).

Each kernel computes exactly the rule of its PyTorch stage (the reference) pixel by pixel,
parallel over image rows; they take plain contiguous NumPy buffers, write into a given output
and allocate nothing per pixel. The thread count is set by the caller
(:func:`crfstereo.runtime.numba_threads`).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = [
    "fill_mismatches_kernel",
    "left_right_check_kernel",
    "median_kernel",
    "thresholded_gaussian_kernel",
]

_MATCH, _OCCLUSION, _MISMATCH = 0, 1, 2


@njit(cache=True, parallel=True)
def left_right_check_kernel(left, right, max_disparity, tolerance, out):
    """Labels of :func:`crfstereo.postprocess.left_right_check` (``left``, ``right``:
    ``(B, H, W)`` float32 integer-valued disparities; ``out``: ``(B, H, W)`` int64)."""
    B, H, W = left.shape
    for row in prange(B * H):
        b = row // H
        y = row % H
        for x in range(W):
            target = x - np.int64(left[b, y, x])  # truncation, as the kernel's int conversion
            if target < 0:
                out[b, y, x] = _OCCLUSION
                continue
            if abs(left[b, y, x] - right[b, y, target]) < tolerance:
                out[b, y, x] = _MATCH
                continue
            label = _OCCLUSION
            for d in range(min(max_disparity, x + 1)):  # d with x - d >= 0 (and d < W)
                if abs(np.float32(d) - right[b, y, x - d]) < tolerance:
                    label = _MISMATCH
                    break
            out[b, y, x] = label


@njit(cache=True)
def _round_half_away(value):
    """C's ``round`` (halves away from zero) of a float64, as int64."""
    if value >= 0:
        return np.int64(np.floor(value + 0.5))
    return -np.int64(np.floor(-value + 0.5))


@njit(cache=True, inline="always")
def _insert_sorted(values, n, value):
    """Insert ``value`` into the sorted ``values[:n]`` (insertion sort step); returns ``n + 1``."""
    position = n
    while position > 0 and values[position - 1] > value:
        values[position] = values[position - 1]
        position -= 1
    values[position] = value
    return n + 1


@njit(cache=True, parallel=True)
def fill_mismatches_kernel(disparity, labels, directions, out):
    """:func:`crfstereo.postprocess.fill_mismatches` (``disparity`` ``(B, H, W)``; ``labels``
    ``(B, H, W)`` int64; ``directions`` ``(16, 2)`` float64 ``(dx, dy)``; ``out`` a copy of
    ``disparity`` that mismatched pixels are overwritten in)."""
    B, H, W = disparity.shape
    K = directions.shape[0]
    for row in prange(B * H):
        b = row // H
        y0 = row % H
        values = np.empty(K, np.float64)  # one per row, reused for every pixel of the row
        for x0 in range(W):
            if labels[b, y0, x0] != _MISMATCH:
                continue
            n = 0
            for k in range(K):
                dx = directions[k, 0]
                dy = directions[k, 1]
                count = 0.0
                while True:
                    xi = _round_half_away(x0 + count * dx)
                    yi = _round_half_away(y0 + count * dy)
                    inside = 0 <= xi < W and 0 <= yi < H
                    if not inside or labels[b, yi, xi] != _MISMATCH:
                        break
                    count += 1.0
                if inside:
                    n = _insert_sorted(values, n, np.float64(disparity[b, yi, xi]))
            if n > 0:
                out[b, y0, x0] = values[n // 2]


@njit(cache=True, parallel=True)
def median_kernel(disparity, radius, out):
    """:func:`crfstereo.postprocess.median_filter`: element ``n // 2`` of the sorted in-image
    values of the ``(2 radius + 1)^2`` window (``(B, H, W)`` in and out)."""
    B, H, W = disparity.shape
    size = (2 * radius + 1) ** 2
    for row in prange(B * H):
        b = row // H
        y = row % H
        values = np.empty(size, disparity.dtype)  # one per row
        for x in range(W):
            n = 0
            for yy in range(max(0, y - radius), min(H, y + radius + 1)):
                for xx in range(max(0, x - radius), min(W, x + radius + 1)):
                    n = _insert_sorted(values, n, disparity[b, yy, xx])
            out[b, y, x] = values[n // 2]


@njit(cache=True, parallel=True)
def thresholded_gaussian_kernel(disparity, window, threshold, total, weight, out):
    """:func:`crfstereo.postprocess.thresholded_gaussian_filter`.

    ``out(p) = sum w(q - p) d(q) / sum w(q - p)`` over in-image ``q`` of the window with
    ``|d(q) - d(p)| < threshold``. Accumulated over the window offsets in the reference's order
    (rows of the window, then columns), vectorised along the image row, in the disparity's dtype.

    Args:
        disparity: ``(B, H, W)``; window: ``(S, S)`` weights, same dtype; threshold: same dtype.
        total, weight: ``(B, H, W)`` work space, same dtype; out: ``(B, H, W)``.
    """
    B, H, W = disparity.shape
    size = window.shape[0]
    radius = size // 2
    zero = window.dtype.type(0)  # 0 and 1 in the disparity's dtype
    one = window.dtype.type(1)
    for row in prange(B * H):
        b = row // H
        y = row % H
        centre = disparity[b, y]
        row_total = total[b, y]
        row_weight = weight[b, y]
        for x in range(W):
            row_total[x] = 0
            row_weight[x] = 0
        for i in range(size):
            yy = y + i - radius
            if yy < 0 or yy >= H:
                continue  # outside the image: never within the threshold
            neighbour_row = disparity[b, yy]
            for j in range(size):
                offset = j - radius
                w = window[i, j]
                start = max(0, -offset)
                stop = min(W, W - offset)
                # Slices, so that the loop index is never negative (no wraparound test, which
                # would stop the vectorisation).
                neighbours = neighbour_row[start + offset : stop + offset]
                centres = centre[start:stop]
                totals = row_total[start:stop]
                weights = row_weight[start:stop]
                for x in range(stop - start):
                    neighbour = neighbours[x]
                    # keep is 0 or 1 in the dtype. The reference's addcmul (total + w keep d)
                    # runs as a fused multiply-add on CPUs that have one: the product and sum
                    # in float64, rounded once, give its result (exact for float32 products).
                    keep = one if abs(neighbour - centres[x]) < threshold else zero
                    totals[x] = np.float64(totals[x]) + np.float64(w * keep) * np.float64(neighbour)
                    weights[x] += w * keep
        for x in range(W):
            out[b, y, x] = row_total[x] / row_weight[x]
