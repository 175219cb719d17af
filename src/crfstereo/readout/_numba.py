"""Numba kernel of :func:`crfstereo.readout.winner_take_all` (``engine="numba"``)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["winner_take_all_kernel", "winner_take_all_rows"]


@njit(cache=True, parallel=True)
def winner_take_all_kernel(cost, match_mask, masked, out):
    """First label of the lowest cost among the matched ones, as ``argmin`` of the cost with
    ``+inf`` at entries without a match (label 0 where none has a match).

    Args:
        cost: ``(B, D, H, W)`` any strides (e.g. SGM's ``(B, H, W, D)`` buffer seen as
            ``(B, D, H, W)``: the label loop then reads contiguous memory).
        match_mask: ``(B, D, H, W)`` bool, any strides (a broadcast view); read when ``masked``.
        out: ``(B, H, W)`` disparities (float).
    """
    B, D, H, W = cost.shape
    for row in prange(B * H):
        b = row // H
        y = row % H
        for x in range(W):
            # float64 holds every float32 / float64 cost exactly, and +inf for "no match"
            best = np.float64(cost[b, 0, y, x]) if not masked or match_mask[b, 0, y, x] else np.inf
            label = 0
            for d in range(1, D):
                if masked and not match_mask[b, d, y, x]:
                    continue
                value = cost[b, d, y, x]
                if value < best:
                    best = value
                    label = d
            out[b, y, x] = label


@njit(cache=True, parallel=True)
def winner_take_all_rows(cost, match_mask, masked, out):
    """:func:`winner_take_all_kernel` for a cost whose rows of ``x`` are contiguous (the
    label-major ``(B, D, H, W)`` volume): per image row, the labels in order over the whole
    row, each a pass along ``x``, instead of one pixel's labels one row of memory apart each.
    The same comparisons in the same label order per pixel: the same result, ties and NaN
    included."""
    B, D, H, W = cost.shape
    for row in prange(B * H):
        b = row // H
        y = row % H
        best = np.empty(W, np.float64)
        label = np.zeros(W, np.int64)
        first = cost[b, 0, y]
        for x in range(W):
            best[x] = np.float64(first[x]) if not masked or match_mask[b, 0, y, x] else np.inf
        for d in range(1, D):
            values = cost[b, d, y]
            if masked:
                matched = match_mask[b, d, y]
                for x in range(W):
                    if matched[x] and values[x] < best[x]:
                        best[x] = values[x]
                        label[x] = d
            else:
                for x in range(W):
                    if values[x] < best[x]:
                        best[x] = values[x]
                        label[x] = d
        target = out[b, y]
        for x in range(W):
            target[x] = label[x]
