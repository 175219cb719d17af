"""MC-CNN's final smoothing: a 5x5 median and a thresholded Gaussian ("bilateral") filter."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from crfstereo.errors import InputError
from crfstereo.runtime._engine import resolve_engine

__all__ = ["median_filter", "thresholded_gaussian_filter", "gaussian_window"]


def _check(disparity: torch.Tensor) -> None:
    if not isinstance(disparity, torch.Tensor) or disparity.dim() != 4 or disparity.shape[1] != 1:
        shape = tuple(disparity.shape) if isinstance(disparity, torch.Tensor) else disparity
        raise InputError(f"expected a disparity of shape (B, 1, H, W), got {shape}")


def median_filter(
    disparity: torch.Tensor, *, kernel_size: int = 5, engine: str = "auto"
) -> torch.Tensor:
    """Median over a square window clipped at the image border (``median2d``).

    The in-image values of the window are sorted and element ``n // 2`` is taken (for an even
    count near the border: the upper of the two middle values).

    Args:
        disparity: ``(B, 1, H, W)``.
        kernel_size: odd window size (5 in MC-CNN).
        engine: ``"numba"`` (compiled, CPU), ``"torch"`` (the reference, any device) or
            ``"auto"`` (numba on CPU when it imports); both give the same result.

    Returns:
        ``(B, 1, H, W)``.
    """
    _check(disparity)
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise InputError(f"expected an odd positive kernel_size, got {kernel_size}")
    B, _, H, W = disparity.shape
    radius = kernel_size // 2
    if resolve_engine(engine, disparity, what="median_filter") == "numba":
        from crfstereo.postprocess._numba import median_kernel
        from crfstereo.runtime import numba_threads

        out = torch.empty((B, 1, H, W), dtype=disparity.dtype)
        numba_threads()
        median_kernel(disparity.detach()[:, 0].contiguous().numpy(), radius, out[:, 0].numpy())
        return out
    padded = F.pad(disparity, (radius,) * 4, value=float("inf"))
    windows = F.unfold(padded, kernel_size)  # (B, 1, H+2r, W+2r) -> (B, k*k, H*W)
    inside = F.unfold(F.pad(torch.ones_like(disparity), (radius,) * 4), kernel_size)
    count = inside.sum(dim=1).long()  # (B, H*W)
    ordered = windows.sort(dim=1).values
    median = ordered.gather(1, (count // 2).unsqueeze(1))  # (B, 1, H*W)
    return median.view(B, 1, H, W)


def gaussian_window(sigma: float) -> torch.Tensor:
    """Unnormalised Gaussian weights ``exp(-(x^2 + y^2) / (2 sigma^2))`` on a
    ``(2 ceil(3 sigma) + 1)^2`` window, float32 (the original's ``gaussian(sigma)``)."""
    radius = math.ceil(sigma * 3)
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float64)
    squared = offsets.view(-1, 1) ** 2 + offsets.view(1, -1) ** 2
    return torch.exp(-squared / (2 * sigma * sigma)).to(torch.float32)


def thresholded_gaussian_filter(
    disparity: torch.Tensor, *, sigma: float, threshold: float, engine: str = "auto"
) -> torch.Tensor:
    """Gaussian-weighted mean over in-image neighbours whose disparity differs by < threshold.

    MC-CNN's "bilateral" step (``mean2d``): weights from :func:`gaussian_window` (``sigma =
    blur_sigma``), only pixels ``q`` inside the image with ``|d(q) - d(p)| < threshold``
    (``blur_t``) contribute; the result is ``sum w d / sum w``.

    Args:
        disparity: ``(B, 1, H, W)``.
        sigma: ``blur_sigma`` in pixels.
        threshold: ``blur_t`` in pixels of disparity.
        engine: ``"numba"`` (compiled, CPU), ``"torch"`` (the reference, any device) or
            ``"auto"`` (numba on CPU when it imports); both sum in the same order and dtype.

    Returns:
        ``(B, 1, H, W)``.
    """
    _check(disparity)
    if sigma <= 0:
        raise InputError(f"expected sigma > 0, got {sigma}")
    B, _, H, W = disparity.shape
    window = gaussian_window(sigma).to(disparity.device, disparity.dtype)
    if resolve_engine(engine, disparity, what="thresholded_gaussian_filter") == "numba":
        from crfstereo.postprocess._numba import thresholded_gaussian_kernel
        from crfstereo.runtime import numba_threads

        values = disparity.detach()[:, 0].contiguous().numpy()  # (B, 1, H, W) -> (B, H, W)
        out = torch.empty((B, 1, H, W), dtype=disparity.dtype)
        numba_threads()
        thresholded_gaussian_kernel(
            values,
            window.numpy(),
            torch.tensor(threshold, dtype=disparity.dtype).numpy()[()],
            np.empty_like(values),
            np.empty_like(values),
            out[:, 0].numpy(),
        )
        return out
    radius = window.shape[0] // 2
    size = window.shape[0]
    values = disparity[:, 0]  # (B, 1, H, W) -> (B, H, W)
    # Pixels outside the image get a value no neighbour is within ``threshold`` of, so the
    # threshold test alone excludes them.
    outside = values.abs().max().item() + 2 * abs(threshold) + 1 if values.numel() else 1.0
    padded = F.pad(values, (radius, radius, radius, radius), value=outside)
    total = torch.zeros_like(values)
    weight = torch.zeros_like(values)
    difference = torch.empty_like(values)
    keep = torch.empty_like(values)
    for dy in range(size):
        for dx in range(size):
            neighbour = padded[:, dy : dy + H, dx : dx + W]  # (B, H, W) view
            w = float(window[dy, dx])
            torch.sub(neighbour, values, out=difference)
            difference.abs_()
            torch.lt(difference, threshold, out=keep)  # 1.0 / 0.0 in the disparity dtype
            total.addcmul_(keep, neighbour, value=w)
            weight.add_(keep, alpha=w)
    return (total / weight).unsqueeze(1)
