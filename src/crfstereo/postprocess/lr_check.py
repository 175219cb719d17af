"""Left-right consistency check of MC-CNN (``outlier_detection`` of the original program).

Labels every left pixel as a *match* (the right view agrees), an *occlusion* (no disparity makes
the two views agree, or the match leaves the image) or a *mismatch* (some other disparity would
agree). The fills in :mod:`crfstereo.postprocess.fill` consume these labels.
"""

from __future__ import annotations

import numpy as np
import torch

from crfstereo.errors import InputError
from crfstereo.runtime._engine import resolve_engine

__all__ = ["MATCH", "OCCLUSION", "MISMATCH", "left_right_check"]

MATCH = 0
OCCLUSION = 1
MISMATCH = 2


def _check_disparity(disparity: torch.Tensor, name: str) -> None:
    if not isinstance(disparity, torch.Tensor) or disparity.dim() != 4 or disparity.shape[1] != 1:
        shape = tuple(disparity.shape) if isinstance(disparity, torch.Tensor) else disparity
        raise InputError(f"expected {name} of shape (B, 1, H, W), got {shape}")


def left_right_check(
    disparity_left: torch.Tensor,
    disparity_right: torch.Tensor,
    *,
    max_disparity: int,
    tolerance: float = 1.1,
    engine: str = "auto",
) -> torch.Tensor:
    """Match / occlusion / mismatch labels from integer WTA maps of both views.

    Rules (``d_L`` left-referenced, ``d_R`` right-referenced, both integer-valued):
    ``x - d_L < 0`` -> occlusion; ``|d_L(x) - d_R(x - d_L)| < tolerance`` -> match; otherwise
    mismatch if some ``d < max_disparity`` with ``x - d >= 0`` has ``|d - d_R(x - d)| <
    tolerance``, else occlusion.

    Args:
        disparity_left: ``(B, 1, H, W)`` left-referenced integer disparities (float or int).
        disparity_right: ``(B, 1, H, W)`` right-referenced integer disparities.
        max_disparity: number of labels ``D``.
        tolerance: agreement threshold (1.1 in the original).
        engine: ``"numba"`` (compiled, CPU), ``"torch"`` (the reference, any device) or
            ``"auto"`` (numba on CPU when it imports); both give the same labels.

    Returns:
        ``(B, 1, H, W)`` int64 labels: :data:`MATCH` (0), :data:`OCCLUSION` (1),
        :data:`MISMATCH` (2).
    """
    _check_disparity(disparity_left, "disparity_left")
    _check_disparity(disparity_right, "disparity_right")
    if disparity_left.shape != disparity_right.shape:
        raise InputError(
            f"expected both views' disparities to have one shape, got "
            f"{tuple(disparity_left.shape)} and {tuple(disparity_right.shape)}"
        )
    B, _, H, W = disparity_left.shape
    left = disparity_left.to(torch.float32)
    right = disparity_right.to(torch.float32)
    if resolve_engine(engine, left, right, what="left_right_check") == "numba":
        from crfstereo.postprocess._numba import left_right_check_kernel
        from crfstereo.runtime import numba_threads

        labels = torch.empty((B, 1, H, W), dtype=torch.long)
        numba_threads()
        left_right_check_kernel(
            left.detach()[:, 0].contiguous().numpy(),
            right.detach()[:, 0].contiguous().numpy(),
            max_disparity,
            np.float32(tolerance),
            labels[:, 0].numpy(),
        )
        return labels
    d_left = left.long()  # truncation, as the kernel's int conversion
    xs = torch.arange(W, device=left.device).view(1, 1, 1, W)
    target = xs - d_left
    inside = target >= 0
    partner = right.gather(3, target.clamp(0, W - 1))
    match = inside & ((left - partner).abs() < tolerance)
    # Could any disparity agree with the right view here?
    any_agreement = torch.zeros_like(match)
    for d in range(max_disparity):
        if d >= W:
            break
        shifted = torch.nn.functional.pad(right[..., : W - d], (d, 0))  # d_R(x - d)
        agree = ((d - shifted).abs() < tolerance) & (xs >= d)
        any_agreement |= agree
    labels = torch.full_like(d_left, OCCLUSION)
    labels = torch.where(inside & ~match & any_agreement, torch.full_like(labels, MISMATCH), labels)
    labels = torch.where(match, torch.full_like(labels, MATCH), labels)
    return labels
