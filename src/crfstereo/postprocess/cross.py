"""Cross construction and cross-based cost aggregation (CBCA; Zhang et al. 2009, as in MC-CNN).

Every pixel gets four arms (left, right, up, down) that grow while the intensity stays within
``intensity_threshold`` (``tau1``) of the pixel's and the arm is shorter than ``max_arm_length``
(``L1``); the first neighbour is always included. CBCA averages the cost over the intersection of
the supports of a pixel in the reference image and of its match in the other image, row by row
(the original ``cbca`` kernel's exact region). MC-CNN's fast presets use zero CBCA iterations.
"""

from __future__ import annotations

import torch

from crfstereo.errors import InputError

__all__ = ["cross_arms", "cross_based_cost_aggregation"]


def _check_grey(grey: torch.Tensor, name: str) -> None:
    if not isinstance(grey, torch.Tensor) or grey.dim() != 4 or grey.shape[1] != 1:
        shape = tuple(grey.shape) if isinstance(grey, torch.Tensor) else type(grey).__name__
        raise InputError(f"expected {name} of shape (B, 1, H, W), got {shape}")


def cross_arms(
    grey: torch.Tensor, *, max_arm_length: int, intensity_threshold: float
) -> torch.Tensor:
    """Arm ends of every pixel's cross.

    Args:
        grey: ``(B, 1, H, W)`` grey image (MC-CNN: the normalised grey image).
        max_arm_length: ``L1``; an arm stops at distance ``>= L1`` (distance 1 always included).
        intensity_threshold: ``tau1``; an arm stops where ``|I(q) - I(p)| >= tau1``.

    Returns:
        ``(B, 4, H, W)`` int64: the first column to the left / right and the first row above /
        below that is *outside* the support (``-1`` or ``W`` / ``H`` at the image border).
    """
    _check_grey(grey, "grey")
    B, _, H, W = grey.shape
    image = grey[:, 0]  # (B, 1, H, W) -> (B, H, W)
    ys = torch.arange(H, device=grey.device).view(1, H, 1).expand(B, H, W)
    xs = torch.arange(W, device=grey.device).view(1, 1, W).expand(B, H, W)
    ends = []
    for axis, step in ((2, -1), (2, 1), (1, -1), (1, 1)):
        size = W if axis == 2 else H
        coordinate = xs if axis == 2 else ys
        end = torch.full_like(coordinate, -1)
        alive = torch.ones_like(coordinate, dtype=torch.bool)
        for distance in range(1, max(max_arm_length, 2) + size):
            position = coordinate + step * distance
            outside = (position < 0) | (position >= size)
            stop = outside.clone()
            if distance > 1:
                clamped = position.clamp(0, size - 1)
                neighbour = image.gather(axis, clamped)
                stop |= (neighbour - image).abs() >= intensity_threshold
                stop |= distance >= max_arm_length
            newly = alive & stop
            end = torch.where(newly, position, end)
            alive &= ~stop
            if not bool(alive.any()):
                break
        ends.append(end)
    return torch.stack(ends, dim=1)


def cross_based_cost_aggregation(
    cost: torch.Tensor,
    left_arms: torch.Tensor,
    right_arms: torch.Tensor,
    *,
    reference: str = "left",
) -> torch.Tensor:
    """One iteration of cross-based cost aggregation (the original ``cbca`` kernel).

    For entry ``(d, y, x)`` with match column ``x' = x - d`` (left reference) or ``x + d``
    (right): rows strictly between ``max(top)`` and ``min(bottom)`` of the two pixels' vertical
    arms, and in each such row ``yy`` the columns strictly inside both horizontal arms of
    ``(yy, x)`` and of ``(yy, x')`` (shifted back by ``d``); the mean of the cost there.
    Entries without a match are returned unchanged. Like the original program, both views pass
    the left image's arms as ``left_arms`` and the right image's as ``right_arms``.

    Args:
        cost: ``(B, D, H, W)`` cost.
        left_arms, right_arms: ``(B, 4, H, W)`` from :func:`cross_arms`.
        reference: ``"left"`` or ``"right"``.

    Returns:
        ``(B, D, H, W)`` aggregated cost.
    """
    if cost.dim() != 4:
        raise InputError(f"expected a cost volume (B, D, H, W), got {tuple(cost.shape)}")
    if reference not in ("left", "right"):
        raise InputError(f"expected reference 'left' or 'right', got {reference!r}")
    B, D, H, W = cost.shape
    for name, arms in (("left_arms", left_arms), ("right_arms", right_arms)):
        if arms.shape != (B, 4, H, W):
            raise InputError(f"expected {name} of shape {(B, 4, H, W)}, got {tuple(arms.shape)}")
    sign = -1 if reference == "left" else 1
    xs = torch.arange(W, device=cost.device).view(1, 1, W).expand(B, H, W)
    out = cost.clone()
    accumulate = torch.float64
    for d in range(D):
        match_x = xs + sign * d  # (B, H, W)
        valid = (match_x >= 0) & (match_x < W)
        clamped = match_x.clamp(0, W - 1)
        other = right_arms.gather(3, clamped.unsqueeze(1).expand(B, 4, H, W))  # arms at match
        # Horizontal part: for every row yy and column x, the columns inside both arms.
        low = torch.maximum(left_arms[:, 0], other[:, 0] - sign * d)
        high = torch.minimum(left_arms[:, 1], other[:, 1] - sign * d)
        values = cost[:, d].to(accumulate)  # (B, H, W)
        prefix = torch.nn.functional.pad(values.cumsum(dim=2), (1, 0))  # (B, H, W + 1)
        low_c = (low + 1).clamp(0, W)
        high_c = torch.maximum(high.clamp(0, W), low_c)
        row_sum = prefix.gather(2, high_c) - prefix.gather(2, low_c)
        row_count = (high_c - low_c).to(accumulate)
        # Vertical part: rows strictly between the tighter top and bottom arm ends.
        top = torch.maximum(left_arms[:, 2], other[:, 2])
        bottom = torch.minimum(left_arms[:, 3], other[:, 3])
        prefix_sum = torch.nn.functional.pad(row_sum.cumsum(dim=1), (0, 0, 1, 0))  # (B, H+1, W)
        prefix_count = torch.nn.functional.pad(row_count.cumsum(dim=1), (0, 0, 1, 0))
        top_c = (top + 1).clamp(0, H)
        bottom_c = torch.maximum(bottom.clamp(0, H), top_c)
        total = prefix_sum.gather(1, bottom_c) - prefix_sum.gather(1, top_c)
        count = prefix_count.gather(1, bottom_c) - prefix_count.gather(1, top_c)
        mean = (total / count.clamp(min=1)).to(cost.dtype)
        out[:, d] = torch.where(valid & (count > 0), mean, cost[:, d])
    return out
