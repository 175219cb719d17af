"""A slow, obviously correct Semi-Global Matching: plain Python loops over pixels and labels.

Written for tests only (tiny volumes). Entries without a match are NaN and skipped by
NaN-ignoring minima, which is how the original MC-CNN program treated its NaN entries; compare
with :func:`crfstereo.sgm.semi_global_matching`, which reaches the same numbers vectorised.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from crfstereo.sgm.semi_global_matching import (
    EIGHT_DIRECTIONS,
    MCCNN_DIRECTIONS,
    ConstantPenalties,
    MCCNNPenalties,
)

__all__ = ["semi_global_matching_reference"]


def _nanmin(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return min(finite) if finite else math.nan


def _penalties_at(
    penalties: ConstantPenalties | MCCNNPenalties,
    first: np.ndarray | None,
    second: np.ndarray | None,
    y: int,
    x: int,
    d: int,
    direction: tuple[int, int],
    sign: int,
) -> tuple[float, float, float]:
    """(P1 for d-1 -> d, P1 for d+1 -> d, P2) at pixel (y, x), label d."""
    if isinstance(penalties, ConstantPenalties):
        return penalties.p1, penalties.p1, penalties.p2
    assert first is not None and second is not None
    dy, dx = direction
    H, W = first.shape
    d1 = abs(first[y, x] - first[y - dy, x - dx])
    match_x = x + sign * d
    if 0 <= match_x < W and 0 <= match_x - dx < W:
        d2 = abs(second[y, match_x] - second[y - dy, match_x - dx])
    else:
        d2 = penalties.outside_difference
    t = penalties.d_threshold
    if d1 < t and d2 < t:
        divisor = 1.0
    elif d1 > t and d2 > t:
        divisor = penalties.q1 * penalties.q2
    else:
        divisor = penalties.q1
    p1 = penalties.p1 / divisor
    p2 = penalties.p2 / divisor
    below = p1 / penalties.v if direction == (1, 0) else p1
    above = p1 / penalties.v if direction == (-1, 0) else p1
    return below, above, p2


def semi_global_matching_reference(
    cost: np.ndarray,
    *,
    penalties: ConstantPenalties | MCCNNPenalties,
    match_mask: np.ndarray | None = None,
    left_grey: np.ndarray | None = None,
    right_grey: np.ndarray | None = None,
    directions: int | Sequence[tuple[int, int]] = 4,
    reference: str = "left",
    reduction: str | None = None,
) -> np.ndarray:
    """Loop-by-loop SGM with the same arguments as :func:`semi_global_matching`, in NumPy.

    Args:
        cost: ``(B, D, H, W)`` cost (lower is better).
        match_mask: bool broadcastable to ``cost``; False entries become NaN and are skipped.
        left_grey, right_grey: ``(B, 1, H, W)`` normalised grey images (adaptive penalties only).

    Returns:
        ``(B, D, H, W)`` float64 aggregated cost, NaN at masked entries.
    """
    if reduction is None:
        reduction = "mean" if isinstance(penalties, MCCNNPenalties) else "sum"
    if directions == 4:
        steps = MCCNN_DIRECTIONS
    elif directions == 8:
        steps = EIGHT_DIRECTIONS
    else:
        steps = tuple(directions)  # type: ignore[arg-type]
    volume = np.array(cost, dtype=np.float64)
    if match_mask is not None:
        volume = np.where(np.broadcast_to(match_mask, volume.shape), volume, np.nan)
    B, D, H, W = volume.shape
    sign = -1 if reference == "left" else 1
    total = np.zeros_like(volume)
    for b in range(B):
        first = second = None
        if isinstance(penalties, MCCNNPenalties):
            assert left_grey is not None and right_grey is not None
            images = (np.asarray(left_grey, np.float64), np.asarray(right_grey, np.float64))
            images = tuple(i[b if i.shape[0] > 1 else 0, 0] for i in images)
            first, second = images
            if reference == "right" and penalties.right_view_images == "consistent":
                first, second = second, first
        for direction in steps:
            dy, dx = direction
            path = np.full((H, W, D), np.nan)
            rows = range(H) if dy >= 0 else range(H - 1, -1, -1)
            columns = range(W) if dx >= 0 else range(W - 1, -1, -1)
            for y in rows:
                for x in columns:
                    here = [volume[b, d, y, x] for d in range(D)]
                    py, px = y - dy, x - dx
                    if not (0 <= py < H and 0 <= px < W):
                        path[y, x] = here  # the first pixel of the path
                        continue
                    previous = [path[py, px, d] for d in range(D)]
                    smallest = _nanmin(previous)
                    for d in range(D):
                        below, above, p2 = _penalties_at(
                            penalties, first, second, y, x, d, direction, sign
                        )
                        candidates = [previous[d], smallest + p2]
                        if d > 0:
                            candidates.append(previous[d - 1] + below)
                        if d < D - 1:
                            candidates.append(previous[d + 1] + above)
                        path[y, x, d] = here[d] + _nanmin(candidates) - smallest
            total[b] += path.transpose(2, 0, 1)
    if reduction == "mean":
        total /= len(steps)
    return total
