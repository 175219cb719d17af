"""The labels whose match leaves the other image: masked (the paper) or left to the pairwise terms.

A left pixel at column ``x`` has no match for ``d > x`` (its match ``x - d`` is outside the
right image); the right-referenced volume has none for ``x + d > W - 1``. The paper's CRF gives
those labels probability 0 (``"mask"``), so a pixel whose true disparity exceeds ``x`` is wrong
whatever the CRF learns, and training never sees it: 5-9 % of the pixels of the 256x512
validation crops (KITTI, FlyingThings3D, Middlebury, synthetic), 98.6-100 % of them wrong
(docs/training.md). ``"mean"`` keeps every label: an unmatched label's unary is the pixel's mean
unary over its matched labels (neither preferred nor ruled out), so the messages from the
pixel's neighbours decide it, and a loss can supervise it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from crfstereo.errors import InputError

__all__ = ["UNMATCHED", "check_unmatched", "fill_unmatched", "output_label_mask"]

#: The choices of :attr:`crfstereo.crf.MeanFieldConfig.unmatched`.
UNMATCHED = ("mask", "mean")


def check_unmatched(value: str) -> None:
    if value not in UNMATCHED:
        raise InputError(
            f"expected unmatched in {UNMATCHED} (how the labels whose match leaves the other "
            f"image are treated), got {value!r}"
        )


def fill_unmatched(volume: Tensor, match_mask: Tensor) -> Tensor:
    """The volume with each unmatched entry replaced by its pixel's mean over matched labels.

    Works on a similarity or a cost alike (the mean of the negation is the negated mean).
    Out of place and differentiable in ``volume`` (the filled entries pass their gradient to
    the pixel's matched ones).

    Args:
        volume: ``(B, D, H, W)`` similarity or cost.
        match_mask: bool, broadcastable to ``volume`` (e.g. ``(1, D, 1, W)``); True where a
            match exists. A pixel with no matched label at all keeps its values.

    Returns:
        ``(B, D, H, W)``, equal to ``volume`` where ``match_mask`` is True.
    """
    if volume.ndim != 4:
        raise InputError(f"expected a (B, D, H, W) volume, got shape {tuple(volume.shape)}")
    try:
        mask = match_mask.to(torch.bool).expand_as(volume)
    except RuntimeError as error:
        raise InputError(
            f"expected a match mask broadcastable to {tuple(volume.shape)}, got "
            f"{tuple(match_mask.shape)}"
        ) from error
    weight = match_mask.to(volume.dtype)  # small: (1, D, 1, W) for a cost volume's mask
    count = weight.sum(dim=1, keepdim=True)
    total = (volume * weight).sum(dim=1, keepdim=True)
    mean = total / count.clamp(min=1)
    keep = mask | (count == 0)  # a pixel without any match keeps its values
    return torch.where(keep, volume, mean.expand_as(volume))


def output_label_mask(unmatched: str, match_mask: Tensor | None) -> Tensor | None:
    """The labels a CRF's output ranges over: ``match_mask`` itself with ``"mask"``, every
    label (True, of the mask's shape) with ``"mean"``; None stays None."""
    check_unmatched(unmatched)
    if match_mask is None or unmatched == "mask":
        return match_mask
    return torch.ones_like(match_mask, dtype=torch.bool)
