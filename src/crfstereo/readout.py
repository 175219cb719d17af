"""Disparity read-out from a cost volume or label scores, honouring the match mask.

See ``docs/conventions.md``: volumes are ``(B, D, H, W)``, label ``d`` is disparity ``d`` pixels,
``match_mask`` (bool, broadcastable, True = a match exists) marks the entries that may be chosen.
"""

from __future__ import annotations

import torch

from crfstereo.errors import InputError

__all__ = ["winner_take_all", "argmax_disparity", "parabola_subpixel", "check_volume"]


def check_volume(volume: torch.Tensor, match_mask: torch.Tensor | None, *, what: str) -> None:
    """Raise :class:`InputError` unless ``volume`` is ``(B, D, H, W)`` and the mask broadcasts."""
    if volume.dim() != 4:
        raise InputError(f"expected {what} of shape (B, D, H, W), got {tuple(volume.shape)}")
    if match_mask is not None:
        if match_mask.dtype != torch.bool:
            raise InputError(f"expected a bool match_mask, got {match_mask.dtype}")
        try:
            torch.broadcast_shapes(match_mask.shape, volume.shape)
        except RuntimeError as error:
            raise InputError(
                f"match_mask of shape {tuple(match_mask.shape)} does not broadcast to {what} of "
                f"shape {tuple(volume.shape)}"
            ) from error


def _masked(volume: torch.Tensor, match_mask: torch.Tensor | None, fill: float) -> torch.Tensor:
    if match_mask is None:
        return volume
    return volume.masked_fill(~match_mask, fill)


def winner_take_all(cost: torch.Tensor, match_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Integer disparity of the lowest **cost** over the labels that have a match.

    Args:
        cost: ``(B, D, H, W)`` cost volume (lower is better).
        match_mask: bool, broadcastable to ``cost``; entries without a match are never chosen.
            Label 0 always has a match, so every pixel gets a disparity.

    Returns:
        ``(B, 1, H, W)`` float disparity in pixels (integer values).

    Example:
        >>> cost = torch.rand(1, 8, 4, 5)
        >>> winner_take_all(cost).shape
        torch.Size([1, 1, 4, 5])
    """
    check_volume(cost, match_mask, what="cost")
    masked = _masked(cost, match_mask, float("inf"))
    return masked.argmin(dim=1, keepdim=True).to(cost.dtype)


def argmax_disparity(score: torch.Tensor, match_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Integer disparity of the highest **score** (e.g. CRF marginals ``Q``); see
    :func:`winner_take_all` for shapes."""
    check_volume(score, match_mask, what="score")
    masked = _masked(score, match_mask, float("-inf"))
    return masked.argmax(dim=1, keepdim=True).to(score.dtype)


def parabola_subpixel(
    cost: torch.Tensor,
    disparity: torch.Tensor,
    match_mask: torch.Tensor | None = None,
    *,
    min_denominator: float = 1e-5,
) -> torch.Tensor:
    """Refine integer disparities by a parabola through the costs at ``d - 1, d, d + 1``.

    MC-CNN's rule (DESIGN.md section 4): for ``1 <= d < D - 1`` with
    ``denom = 2 (c+ + c- - 2 c0) > min_denominator``, ``d - clamp((c+ - c-) / denom, -1, 1)``;
    other pixels, and pixels whose neighbour label has no match, keep ``d``.

    Args:
        cost: ``(B, D, H, W)`` cost volume (lower is better).
        disparity: ``(B, 1, H, W)`` integer-valued disparity, e.g. from :func:`winner_take_all`.
        match_mask: bool, broadcastable to ``cost``.

    Returns:
        ``(B, 1, H, W)`` float disparity.
    """
    check_volume(cost, match_mask, what="cost")
    B, D, H, W = cost.shape
    index = disparity.long().clamp(0, D - 1)
    lower = (index - 1).clamp(min=0)
    upper = (index + 1).clamp(max=D - 1)
    c0 = cost.gather(1, index)
    c_minus = cost.gather(1, lower)
    c_plus = cost.gather(1, upper)
    denominator = 2 * (c_plus + c_minus - 2 * c0)
    usable = (index >= 1) & (index < D - 1) & (denominator > min_denominator)
    if match_mask is not None:
        mask = match_mask.expand(B, D, H, W)
        usable &= mask.gather(1, lower) & mask.gather(1, upper)
    safe = torch.where(usable, denominator, torch.ones_like(denominator))
    offset = ((c_plus - c_minus) / safe).clamp(-1, 1)
    return torch.where(usable, index.to(cost.dtype) - offset, index.to(cost.dtype))
