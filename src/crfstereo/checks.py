"""What a pipeline accepts: the size rules of a stereo pair and the check at its boundary.

Below both :mod:`crfstereo.pipeline` and the stages (:mod:`crfstereo.stages`,
:mod:`crfstereo.opencv_sgbm`), which report their smallest image as a :class:`SizeLimit`; the
pipeline and the library entry points (``predict``, ``pseudo-label``) call :func:`check_pair`
before any work. :mod:`crfstereo.pipeline` re-exports all three.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from crfstereo.errors import InputError

__all__ = ["SizeLimit", "check_broadcastable", "check_pair", "minimum_image_size"]


@dataclass(frozen=True)
class SizeLimit:
    """The smallest image a pipeline accepts, and why, in the user's terms (every pipeline
    also needs ``W > max_disparity``, checked by :func:`check_pair`).

    Attributes:
        height, width: the minimum ``H`` and ``W`` in pixels.
        reason: what needs that size, e.g. "MC-CNN's 9x9 patch: ..."; empty when only the
            universal rule ``W > max_disparity`` applies.
    """

    height: int = 1
    width: int = 1
    reason: str = ""


def minimum_image_size(pipeline: nn.Module, max_disparity: int) -> SizeLimit:
    """The :class:`SizeLimit` of ``pipeline`` for ``max_disparity`` labels (its
    ``minimum_size(max_disparity)`` when it has one, else 1 x 1)."""
    method = getattr(pipeline, "minimum_size", None)
    return method(max_disparity) if callable(method) else SizeLimit()


def check_pair(
    left: torch.Tensor,
    right: torch.Tensor,
    max_disparity: int,
    *,
    minimum: SizeLimit | None = None,
    pipeline: str | None = None,
) -> None:
    """Validate a batch of stereo pairs and the number of disparity labels.

    Args:
        left, right: ``(B, 1|3, H, W)`` images.
        max_disparity: labels ``D``; every pipeline needs ``0 < D < W``.
        minimum: the pipeline's smallest accepted image (:func:`minimum_image_size`).
        pipeline: the pipeline's name, for the message.

    Raises:
        InputError: unless both are ``(B, 1|3, H, W)`` of one shape, at least ``minimum`` and
            ``0 < D < W``.
    """
    if left.dim() != 4 or left.shape[1] not in (1, 3):
        raise InputError(f"expected images of shape (B, 1 or 3, H, W), got {tuple(left.shape)}")
    if left.shape != right.shape:
        raise InputError(
            f"left and right images must have the same size, got {tuple(left.shape[-2:])} and "
            f"{tuple(right.shape[-2:])} (H, W); rectify and crop the pair to one size"
        )
    height, width = left.shape[-2:]
    if minimum is not None and (height < minimum.height or width < minimum.width):
        label = f"the {pipeline} pipeline" if pipeline else "this pipeline"
        reason = f" ({minimum.reason})" if minimum.reason else ""
        raise InputError(
            f"expected images of at least {minimum.height} x {minimum.width} pixels (H x W) for "
            f"{label}{reason}, got {height} x {width}; fix by using larger images"
        )
    if not 0 < max_disparity < width:
        raise InputError(
            f"expected 0 < max-disparity < image width {width}, got {max_disparity}; pass the "
            "number of disparity labels to search (e.g. --max-disparity 128)"
        )


def check_broadcastable(mask: torch.Tensor, shape: torch.Size, expected: str) -> None:
    """Raise ``InputError("expected <expected> <shape>, got <mask's shape>")`` unless ``mask``
    broadcasts to ``shape`` (e.g. ``expected="a match mask broadcastable to the cost"``)."""
    try:
        torch.broadcast_shapes(mask.shape, shape)
    except RuntimeError:
        raise InputError(f"expected {expected} {tuple(shape)}, got {tuple(mask.shape)}") from None
