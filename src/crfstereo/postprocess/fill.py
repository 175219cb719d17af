"""Occlusion and mismatch interpolation of MC-CNN (``interpolate_occlusion`` and
``interpolate_mismatch`` of the original program), driven by :func:`left_right_check` labels."""

from __future__ import annotations

import numpy as np
import torch

from crfstereo.errors import InputError
from crfstereo.postprocess.lr_check import MATCH, MISMATCH, OCCLUSION
from crfstereo.runtime._engine import resolve_engine

__all__ = ["fill_occlusions", "fill_mismatches", "MISMATCH_DIRECTIONS"]

#: The 16 walking directions ``(dx, dy)`` of the mismatch fill, in the original's order.
MISMATCH_DIRECTIONS: tuple[tuple[float, float], ...] = (
    (0, 1), (-0.5, 1), (-1, 1), (-1, 0.5), (-1, 0), (-1, -0.5), (-1, -1), (-0.5, -1),
    (0, -1), (0.5, -1), (1, -1), (1, -0.5), (1, 0), (1, 0.5), (1, 1), (0.5, 1),
)  # fmt: skip


def _check(disparity: torch.Tensor, labels: torch.Tensor) -> None:
    if disparity.dim() != 4 or disparity.shape[1] != 1:
        raise InputError(f"expected a disparity (B, 1, H, W), got {tuple(disparity.shape)}")
    if labels.shape != disparity.shape:
        raise InputError(
            f"expected labels of the disparity's shape {tuple(disparity.shape)}, got "
            f"{tuple(labels.shape)}; fix by passing left_right_check(...) output"
        )


def fill_occlusions(disparity: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Replaces every occluded pixel by the nearest *match* to its left on the row.

    Without a match to the left, the nearest match to the right; without any match on the row,
    the pixel keeps its value.

    Args:
        disparity: ``(B, 1, H, W)`` left-referenced disparities.
        labels: ``(B, 1, H, W)`` from :func:`~crfstereo.postprocess.left_right_check`.

    Returns:
        ``(B, 1, H, W)`` disparities, same dtype.
    """
    _check(disparity, labels)
    W = disparity.shape[-1]
    xs = torch.arange(W, device=disparity.device).view(1, 1, 1, W).expand_as(labels)
    is_match = labels == MATCH
    # Index of the nearest match at or left of x (-1 if none) by a running maximum.
    left_index = torch.where(is_match, xs, torch.full_like(xs, -1)).cummax(dim=3).values
    # Nearest match at or right of x (W if none): running minimum from the right.
    flipped = torch.where(is_match, xs, torch.full_like(xs, W)).flip(3)
    right_index = (-(-flipped).cummax(dim=3).values).flip(3)
    source = torch.where(left_index >= 0, left_index, right_index)
    has_source = source < W
    filled = disparity.gather(3, source.clamp(0, W - 1))
    replace = (labels == OCCLUSION) & has_source
    return torch.where(replace, filled, disparity)


def _round_half_away(values: torch.Tensor) -> torch.Tensor:
    """C's ``round``: halves go away from zero (torch.round goes to even)."""
    return torch.sign(values) * torch.floor(values.abs() + 0.5)


def fill_mismatches(
    disparity: torch.Tensor, labels: torch.Tensor, *, engine: str = "auto"
) -> torch.Tensor:
    """Replaces every mismatched pixel by a median of the disparities around its region.

    From the pixel, walk in each of 16 directions (:data:`MISMATCH_DIRECTIONS`, positions rounded
    half away from zero) until leaving the mismatch region; the disparities met inside the image
    are sorted and element ``n // 2`` is taken. A pixel whose walks all leave the image keeps its
    value. The original applies it after :func:`fill_occlusions`, with the same labels.

    Args:
        disparity: ``(B, 1, H, W)`` disparities (usually occlusion-filled).
        labels: ``(B, 1, H, W)`` left-right labels.
        engine: ``"numba"`` (compiled, CPU), ``"torch"`` (the reference, any device) or
            ``"auto"`` (numba on CPU when it imports); both give the same result.

    Returns:
        ``(B, 1, H, W)`` disparities.
    """
    _check(disparity, labels)
    B, _, H, W = disparity.shape
    if resolve_engine(engine, disparity, labels, what="fill_mismatches") == "numba":
        from crfstereo.postprocess._numba import fill_mismatches_kernel
        from crfstereo.runtime import numba_threads

        out = disparity.detach().clone(memory_format=torch.contiguous_format)
        numba_threads()
        fill_mismatches_kernel(
            disparity.detach()[:, 0].contiguous().numpy(),
            labels[:, 0].to(torch.long).contiguous().numpy(),
            np.array(MISMATCH_DIRECTIONS, np.float64),
            out[:, 0].numpy(),
        )
        return out
    flat_labels = labels.reshape(-1)
    flat_disparity = disparity.reshape(-1)
    pixels = torch.nonzero(flat_labels == MISMATCH).squeeze(1)  # (N,)
    if pixels.numel() == 0:
        return disparity
    batch = pixels // (H * W)
    y0 = ((pixels // W) % H).to(torch.float64)
    x0 = (pixels % W).to(torch.float64)
    steps = torch.tensor(MISMATCH_DIRECTIONS, dtype=torch.float64, device=disparity.device)
    dx, dy = steps[:, 0].view(1, -1), steps[:, 1].view(1, -1)  # (1, 16)
    N = pixels.numel()
    count = torch.zeros(N, 16, dtype=torch.float64, device=disparity.device)
    stop_x = torch.zeros(N, 16, dtype=torch.long, device=disparity.device)
    stop_y = torch.zeros_like(stop_x)
    active = torch.ones(N, 16, dtype=torch.bool, device=disparity.device)
    base = (batch * H * W).view(N, 1)
    while bool(active.any()):
        xi = _round_half_away(x0.view(N, 1) + count * dx).long()
        yi = _round_half_away(y0.view(N, 1) + count * dy).long()
        inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        index = base + yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)
        walking = inside & (flat_labels[index] == MISMATCH)
        stopped = active & ~walking
        stop_x = torch.where(stopped, xi, stop_x)
        stop_y = torch.where(stopped, yi, stop_y)
        active &= walking
        count = count + active.to(count.dtype)
    inside = (stop_x >= 0) & (stop_x < W) & (stop_y >= 0) & (stop_y < H)
    index = base + stop_y.clamp(0, H - 1) * W + stop_x.clamp(0, W - 1)
    values = flat_disparity[index].to(torch.float64)
    values = torch.where(inside, values, torch.full_like(values, float("inf")))
    ordered = values.sort(dim=1).values
    n = inside.sum(dim=1)
    median = ordered.gather(1, (n // 2).clamp(max=15).view(N, 1)).squeeze(1)
    result = flat_disparity.clone()
    keep = n > 0
    result[pixels[keep]] = median[keep].to(result.dtype)
    return result.view_as(disparity)
