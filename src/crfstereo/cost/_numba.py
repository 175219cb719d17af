"""Numba kernel of MC-CNN's test-time cost volumes of both views (``engine="numba"``).

One pass over the left image's pixels computes every dot product ``<P_L(x), P_R(x - d)>`` once
and writes it, negated, into both volumes: the left-referenced one at ``(d, y, x)`` and the
right-referenced one at ``(d, y, x - d)`` (``<P_R(x'), P_L(x' + d)>`` with ``x' = x - d``). The
descriptors are read channels-last (MC-CNN's own output layout), so each dot product runs over
contiguous memory; its summation order differs from the matrix products of the PyTorch path by
float32 rounding only.
"""

from __future__ import annotations

from numba import njit, prange

__all__ = ["both_costs_kernel"]


@njit(cache=True, parallel=True, fastmath=True)
def both_costs_kernel(left, right, max_disparity, border_columns, cost_left, cost_right):
    """Both views' costs ``-<P, P'>``, 0 similarity (cost ``-0``) where no match exists, then
    the original border fix (the left volume's last ``n`` columns copy column ``W - 1 - n``,
    the right volume's first ``n`` copy column ``n``).

    Args:
        left, right: ``(B, H, W, C)`` descriptors (channels last, contiguous).
        max_disparity: ``D``. border_columns: ``n`` (0: no border fix).
        cost_left, cost_right: ``(B, D, H, W)`` outputs.
    """
    B, H, W, C = left.shape
    D = max_disparity
    zero = -(left[0, 0, 0, 0] * 0)  # -0.0 in the dtype, as -similarity of an empty entry
    for row in prange(B * H):
        b = row // H
        y = row % H
        for d in range(D):
            for x in range(min(d, W)):
                cost_left[b, d, y, x] = zero  # x - d < 0: no match
            for x in range(max(0, W - d), W):
                cost_right[b, d, y, x] = zero  # x + d > W - 1: no match
        for x in range(W):
            pixel = left[b, y, x]
            for d in range(min(D, x + 1)):
                other = right[b, y, x - d]
                total = pixel[0] * other[0]
                for c in range(1, C):
                    total += pixel[c] * other[c]
                cost_left[b, d, y, x] = -total
                cost_right[b, d, y, x - d] = -total
        n = border_columns
        if n > 0:
            for d in range(D):
                edge = cost_left[b, d, y, W - 1 - n]
                for x in range(W - n, W):
                    cost_left[b, d, y, x] = edge
                edge = cost_right[b, d, y, n]
                for x in range(n):
                    cost_right[b, d, y, x] = edge
