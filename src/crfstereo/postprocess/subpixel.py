"""Subpixel enhancement of MC-CNN (``subpixel_enchancement`` of the original program)."""

from __future__ import annotations

import torch

from crfstereo.errors import InputError

__all__ = ["subpixel_enhancement"]


def subpixel_enhancement(
    disparity: torch.Tensor, cost: torch.Tensor, match_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Refines integer disparities with a parabola through three costs.

    For integer ``d`` with ``1 <= d < D - 1``: ``denom = 2 (c(d+1) + c(d-1) - 2 c(d))``; where
    ``denom > 1e-5`` the result is ``d - clamp((c(d+1) - c(d-1)) / denom, -1, 1)``, else ``d``.
    Entries whose three costs are not all matched keep ``d`` (the original's NaN comparison).

    Args:
        disparity: ``(B, 1, H, W)`` integer-valued disparities (e.g. after the fills).
        cost: ``(B, D, H, W)`` the final **cost** volume (lower is better).
        match_mask: bool broadcastable to ``cost``, or ``None``.

    Returns:
        ``(B, 1, H, W)`` float disparities in the cost's dtype.
    """
    if cost.dim() != 4 or disparity.dim() != 4 or disparity.shape[1] != 1:
        raise InputError(
            f"expected disparity (B, 1, H, W) and cost (B, D, H, W), got "
            f"{tuple(disparity.shape)} and {tuple(cost.shape)}"
        )
    B, D, H, W = cost.shape
    if disparity.shape != (B, 1, H, W):
        raise InputError(
            f"expected disparity of shape {(B, 1, H, W)}, got {tuple(disparity.shape)}"
        )
    d = disparity.to(torch.long)
    usable = (d >= 1) & (d < D - 1)
    lower = (d - 1).clamp(0, D - 1)
    centre = d.clamp(0, D - 1)
    upper = (d + 1).clamp(0, D - 1)
    c_minus, c_zero, c_plus = (cost.gather(1, index) for index in (lower, centre, upper))
    if match_mask is not None:
        mask = match_mask.expand(B, D, H, W)
        for index in (lower, centre, upper):
            usable &= mask.gather(1, index)
    denominator = 2 * (c_plus + c_minus - 2 * c_zero)
    refine = usable & (denominator > 1e-5)
    offset = (c_plus - c_minus) / torch.where(refine, denominator, torch.ones_like(denominator))
    refined = d.to(cost.dtype) - offset.clamp(-1, 1)
    return torch.where(refine, refined, d.to(cost.dtype))
