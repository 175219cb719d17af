"""Census matching cost: a classical, training-free cost volume.

The census transform (Zabih & Woodfill 1994) encodes each pixel by which neighbours in a window are
darker than it; the cost of matching left ``(y, x)`` with right ``(y, x - d)`` is the Hamming
distance of the two codes, divided by the number of bits (so it lies in ``[0, 1]``). It is robust
to gain and bias differences between the views and is the cost of the ``census`` pipeline, the
honest baseline that needs no weights. See ``docs/conventions.md`` for layouts.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from crfstereo.cost.mccnn import to_grey
from crfstereo.errors import InputError

__all__ = ["census_transform", "census_cost", "CensusCost"]


def census_transform(grey: torch.Tensor, *, window: tuple[int, int] = (7, 9)) -> torch.Tensor:
    """Census codes as a bool tensor ``(B, K, H, W)``, ``K = wh * ww - 1`` comparisons.

    Args:
        grey: ``(B, 1, H, W)`` grey image.
        window: ``(height, width)`` of the odd-sized census window.
    """
    window_height, window_width = window
    if window_height % 2 == 0 or window_width % 2 == 0:
        raise InputError(f"expected an odd census window, got {window}")
    B, _, H, W = grey.shape
    pad_y, pad_x = window_height // 2, window_width // 2
    padded = F.pad(grey, (pad_x, pad_x, pad_y, pad_y), mode="replicate")
    # (B, 1, H, W) -> (B, wh*ww, H, W): every window neighbour of every pixel
    neighbours = F.unfold(padded, (window_height, window_width)).view(B, -1, H, W)
    centre = (window_height * window_width) // 2
    neighbours = torch.cat([neighbours[:, :centre], neighbours[:, centre + 1 :]], dim=1)
    return neighbours < grey


def census_cost(
    left: torch.Tensor,
    right: torch.Tensor,
    max_disparity: int,
    *,
    window: tuple[int, int] = (7, 9),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Left-referenced census **cost** volume and its match mask.

    Args:
        left, right: ``(B, C, H, W)`` images, ``C`` = 1 or 3, same size.
        max_disparity: number of labels ``D`` (disparities ``0 … D-1``), ``1 <= D <= W``.
        window: census window ``(height, width)``.

    Returns:
        ``(cost, match_mask)``: cost ``(B, D, H, W)`` in ``[0, 1]`` (lower is better; 0 where no
        match exists) and match_mask ``(1, D, 1, W)`` bool, True where ``x - d >= 0``.
    """
    if left.shape != right.shape:
        raise InputError(
            f"left and right images must have the same shape, got {tuple(left.shape)} and "
            f"{tuple(right.shape)}"
        )
    B, _, H, W = left.shape
    if not 1 <= max_disparity <= W:
        raise InputError(f"expected 1 <= max_disparity <= image width {W}, got {max_disparity}")
    codes_left = census_transform(to_grey(left), window=window)
    codes_right = census_transform(to_grey(right), window=window)
    num_bits = codes_left.shape[1]
    cost = left.new_zeros(B, max_disparity, H, W)
    for d in range(max_disparity):
        # left (y, x) against right (y, x - d), defined for x >= d
        differing = codes_left[..., d:] ^ codes_right[..., : W - d]
        cost[:, d, :, d:] = differing.sum(dim=1).to(cost.dtype) / num_bits
    columns = torch.arange(W, device=left.device)
    labels = torch.arange(max_disparity, device=left.device)
    match_mask = (columns.view(1, 1, 1, W) >= labels.view(1, -1, 1, 1)).expand(1, -1, 1, W)
    return cost, match_mask


class CensusCost(nn.Module):
    """Module form of :func:`census_cost`; ``forward(left, right, max_disparity)``."""

    def __init__(self, *, window: tuple[int, int] = (7, 9)) -> None:
        super().__init__()
        self.window = window

    def forward(
        self, left: torch.Tensor, right: torch.Tensor, max_disparity: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return census_cost(left, right, max_disparity, window=self.window)
