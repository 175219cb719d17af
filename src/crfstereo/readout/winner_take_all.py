"""Integer read-out: the lowest cost (:func:`winner_take_all`, compiled in ``_numba.py`` on the
CPU) or the highest score (:func:`argmax_disparity`) over the labels that have a match."""

from __future__ import annotations

import numpy as np
import torch

from crfstereo.errors import InputError
from crfstereo.runtime._engine import resolve_engine

__all__ = ["argmax_disparity", "check_volume", "winner_take_all"]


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


def winner_take_all(
    cost: torch.Tensor, match_mask: torch.Tensor | None = None, *, engine: str = "auto"
) -> torch.Tensor:
    """Integer disparity of the lowest **cost** over the labels that have a match.

    Args:
        cost: ``(B, D, H, W)`` cost volume (lower is better).
        match_mask: bool, broadcastable to ``cost``; entries without a match are never chosen.
            Label 0 always has a match, so every pixel gets a disparity.
        engine: ``"numba"`` (compiled, CPU, reads any layout in place), ``"torch"`` (the
            reference: ``argmin`` of the masked volume, any device) or ``"auto"`` (numba on CPU
            without gradients when it imports). Ties go to the first label in both.

    Returns:
        ``(B, 1, H, W)`` float disparity in pixels (integer values).

    Example:
        >>> cost = torch.rand(1, 8, 4, 5)
        >>> winner_take_all(cost).shape
        torch.Size([1, 1, 4, 5])
    """
    check_volume(cost, match_mask, what="cost")
    if resolve_engine(engine, cost, what="winner_take_all") == "numba":
        from crfstereo.readout._numba import winner_take_all_kernel, winner_take_all_rows
        from crfstereo.runtime import numba_threads

        B, D, H, W = cost.shape
        out = torch.empty((B, 1, H, W), dtype=cost.dtype)
        mask = (
            match_mask.expand(B, D, H, W).numpy()
            if match_mask is not None
            else np.ones((1, 1, 1, 1), np.bool_)
        )
        numba_threads()
        # rows of x contiguous (label-major): a pass per label along each row; else (SGM's
        # disparity-last buffer) each pixel's labels in one pass
        rows = cost.stride(3) == 1 < cost.stride(1)
        kernel = winner_take_all_rows if rows else winner_take_all_kernel
        kernel(cost.detach().numpy(), mask, match_mask is not None, out[:, 0].numpy())
        return out
    masked = _masked(cost, match_mask, float("inf"))
    return masked.argmin(dim=1, keepdim=True).to(cost.dtype)


def argmax_disparity(score: torch.Tensor, match_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Integer disparity of the highest **score** (e.g. CRF marginals ``Q``); see
    :func:`winner_take_all` for shapes."""
    check_volume(score, match_mask, what="score")
    masked = _masked(score, match_mask, float("-inf"))
    return masked.argmax(dim=1, keepdim=True).to(score.dtype)
