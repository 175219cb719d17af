"""Numba kernel of MC-CNN's test-time cost volumes of both views (``engine="numba"``).

One pass over the rows computes every dot product ``<P_L(x), P_R(x - d)>`` once
and writes it, negated, into both volumes: the left-referenced one at ``(d, y, x)`` and the
right-referenced one at ``(d, y, x - d)`` (``<P_R(x'), P_L(x' + d)>`` with ``x' = x - d``). The
dot products of one image row at one disparity are accumulated together, channel by channel, over
contiguous memory; the summation order differs from the matrix products of the PyTorch path, so
the costs differ by float32 rounding only.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["both_costs_kernel"]


@njit(cache=True, parallel=True)
def both_costs_kernel(left, right, max_disparity, border_columns, cost_left, cost_right):
    """Both views' costs ``-<P, P'>``, 0 similarity (cost ``-0``) where no match exists, then
    the original border fix (the left volume's last ``n`` columns copy column ``W - 1 - n``,
    the right volume's first ``n`` copy column ``n``).

    For each image row and disparity ``d`` the dot products of all columns are accumulated
    together, channel by channel (vectorised over the columns; each dot product sums its
    channels in order), and written as one contiguous row of each volume.

    Args:
        left, right: ``(B, H, C, W)`` descriptors (channels before columns, contiguous).
        max_disparity: ``D``. border_columns: ``n`` (0: no border fix).
        cost_left, cost_right: ``(B, D, H, W)`` outputs, any strides (the caller's are
            pixel-major memory: a row of one label is then strided, but one image row of
            both volumes, 2 W D values, stays in the cache while its labels are written).
    """
    B, H, C, W = left.shape
    D = max_disparity
    zero = -(left[0, 0, 0, 0] * 0)  # -0.0 in the dtype, as -similarity of an empty entry
    for row in prange(B * H):
        b = row // H
        y = row % H
        totals = np.empty(W, left.dtype)  # one per row
        for d in range(D):
            out_left = cost_left[b, d, y]
            out_right = cost_right[b, d, y]
            n = max(0, W - d)  # columns x >= d of the left image have a match at x - d
            for x in range(W - n):
                out_left[x] = zero
                out_right[n + x] = zero
            for x in range(n):
                totals[x] = 0
            for c in range(C):
                lefts = left[b, y, c, W - n : W]  # x = d ... W - 1
                rights = right[b, y, c, 0:n]  # x - d = 0 ... W - 1 - d
                for x in range(n):
                    totals[x] += lefts[x] * rights[x]
            shifted = out_left[W - n : W]
            for x in range(n):
                shifted[x] = -totals[x]
                out_right[x] = -totals[x]
        k = border_columns
        if k > 0:
            for d in range(D):
                edge = cost_left[b, d, y, W - 1 - k]
                for x in range(W - k, W):
                    cost_left[b, d, y, x] = edge
                edge = cost_right[b, d, y, k]
                for x in range(k):
                    cost_right[b, d, y, x] = edge
