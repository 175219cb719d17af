"""Losses on a distribution over disparity labels, for training the CRF end to end.

The paper (DESIGN.md section 3, "Training") trains on the CRF marginals ``Q`` with per-pixel
cross-entropy (CE) or the piecewise-linear loss (PL, StixelNet) plus an entropy penalty
``alpha * H(Q)`` (alpha = 0.1) that pushes wrong bins down. All functions take
**log-probabilities** ``log Q`` of shape ``(B, D, H, W)`` (e.g. ``log_softmax(logits, 1)``), which
is stabler than ``log`` of ``Q``, and a real-valued left-referenced ground truth with its mask.

Masking: only pixels with ``valid_mask`` True and a ground truth inside the label range
``[0, D - 1]`` contribute. Pixels are *selected*, never multiplied by zero, so masked pixels get
gradients that are exactly zero (and a ``-inf`` log-probability there cannot make a NaN).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from crfstereo.errors import InputError

__all__ = [
    "cross_entropy_loss",
    "piecewise_linear_loss",
    "tolerance_loss",
    "entropy_penalty",
    "disparity_distribution_loss",
    "DisparityDistributionLoss",
    "training_mask",
]


def _check(log_probabilities: torch.Tensor, disparity: torch.Tensor, valid_mask: torch.Tensor):
    if log_probabilities.dim() != 4:
        raise InputError(
            "expected log-probabilities of shape (B, D, H, W), got "
            f"{tuple(log_probabilities.shape)}"
        )
    B, D, H, W = log_probabilities.shape
    if disparity.shape != (B, 1, H, W) or valid_mask.shape != (B, 1, H, W):
        raise InputError(
            f"expected disparity and valid_mask of shape {(B, 1, H, W)}, got "
            f"{tuple(disparity.shape)} and {tuple(valid_mask.shape)}"
        )
    if valid_mask.dtype != torch.bool:
        raise InputError(f"expected a bool valid_mask, got {valid_mask.dtype}")


def training_mask(
    disparity: torch.Tensor,
    valid_mask: torch.Tensor,
    num_labels: int,
    match_mask: torch.Tensor | None = None,
):
    """``(B, 1, H, W)`` bool: valid pixels whose ground truth lies in ``[0, num_labels - 1]``
    and, given the volume's ``match_mask`` (broadcastable to ``(B, D, H, W)``), whose two bins
    around the ground truth both have a match. Without that, a pixel whose match lies outside
    the image (e.g. at the left edge of a training crop) would be asked for a label the model
    cannot give (its logit is ``-1e9``)."""
    inside = (disparity >= 0) & (disparity <= num_labels - 1) & torch.isfinite(disparity)
    mask = valid_mask & inside
    if match_mask is not None:
        B, _, H, W = disparity.shape
        full = match_mask.expand(B, num_labels, H, W)
        safe = torch.where(mask, disparity, torch.zeros_like(disparity))
        lower = safe.floor().long().clamp(0, num_labels - 1)
        upper = safe.ceil().long().clamp(0, num_labels - 1)
        mask = mask & full.gather(1, lower) & full.gather(1, upper)
    return mask


def _picked(log_probabilities: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor):
    """``log_probabilities[b, labels[i], y, x]`` ``(N,)`` at the ``N`` pixels of ``mask``
    ``(B, 1, H, W)`` (``labels`` ``(N,)`` in mask order): one gather over the volume, whose
    backward scatters N values instead of copying N rows of D labels."""
    index = torch.zeros(mask.shape, dtype=torch.long, device=mask.device)
    index[mask] = labels
    return log_probabilities.gather(1, index)[mask]


def _selected(log_probabilities: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(B, D, H, W)`` and ``(B, 1, H, W)`` mask -> ``(N, D)`` rows of the selected pixels."""
    D = log_probabilities.shape[1]
    # (B, D, H, W) -> (B, H, W, D) -> (N, D)
    return log_probabilities.permute(0, 2, 3, 1)[mask[:, 0]].reshape(-1, D)


def _mean(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if values.numel() == 0:
        # No supervised pixel: a zero that still belongs to the graph (zero gradients).
        return like.sum() * 0.0
    return values.mean()


def cross_entropy_loss(
    log_probabilities: torch.Tensor,
    disparity: torch.Tensor,
    valid_mask: torch.Tensor,
    match_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean over supervised pixels of ``-log Q(round(d_gt))``.

    Args:
        log_probabilities: ``(B, D, H, W)`` log ``Q``.
        disparity: ``(B, 1, H, W)`` ground truth in pixels.
        valid_mask: ``(B, 1, H, W)`` bool.
        match_mask: the volume's match mask; see :func:`training_mask`.
    """
    _check(log_probabilities, disparity, valid_mask)
    mask = training_mask(disparity, valid_mask, log_probabilities.shape[1], match_mask)
    target = disparity[mask].round().long()
    return _mean(-_picked(log_probabilities, mask, target), log_probabilities)


def piecewise_linear_loss(
    log_probabilities: torch.Tensor,
    disparity: torch.Tensor,
    valid_mask: torch.Tensor,
    match_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-entropy against a target split linearly over the two bins around ``d_gt``.

    For ``d_gt = k + f`` (``k`` integer, ``0 <= f < 1``) the target is ``1 - f`` at ``k`` and ``f``
    at ``k + 1`` (StixelNet's PL loss); shapes as :func:`cross_entropy_loss`.
    """
    _check(log_probabilities, disparity, valid_mask)
    D = log_probabilities.shape[1]
    mask = training_mask(disparity, valid_mask, D, match_mask)
    target = disparity[mask]
    lower = target.floor().long().clamp(max=D - 1)
    upper = (lower + 1).clamp(max=D - 1)
    fraction = (target - lower.to(target.dtype)).clamp(0, 1)
    log_lower = _picked(log_probabilities, mask, lower)
    log_upper = _picked(log_probabilities, mask, upper)
    # At d_gt = D - 1 exactly, fraction is 0 and both bins are the last one.
    return _mean(-((1 - fraction) * log_lower + fraction * log_upper), log_probabilities)


def tolerance_loss(
    log_probabilities: torch.Tensor,
    disparity: torch.Tensor,
    valid_mask: torch.Tensor,
    match_mask: torch.Tensor | None = None,
    *,
    tolerance: float = 3.0,
) -> torch.Tensor:
    """Mean over supervised pixels of ``-log sum_{|l - d_gt| <= tolerance} Q(l)``.

    Beyond the paper: the mass the CRF puts within the error threshold of the benchmark (3 px
    for bad3), so that training rewards "right within 3 px" rather than a sharp peak on the exact
    bin; with ``tolerance`` 0 and integer ground truth it is the CE loss. Shapes as
    :func:`cross_entropy_loss`.
    """
    _check(log_probabilities, disparity, valid_mask)
    if not tolerance >= 0:
        raise InputError(f"expected a tolerance >= 0 (pixels), got {tolerance!r}")
    D = log_probabilities.shape[1]
    mask = training_mask(disparity, valid_mask, D, match_mask)
    rows = _selected(log_probabilities, mask)
    target = disparity[mask]
    labels = torch.arange(D, device=rows.device, dtype=target.dtype)
    band = (labels[None, :] - target[:, None]).abs() <= tolerance  # (N, D)
    # The label nearest to d_gt is always in the band (training_mask keeps both bins matched).
    nearest = target.round().long().clamp(0, D - 1)
    band = band.scatter(1, nearest[:, None], True)
    in_band = rows.masked_fill(~band, float("-inf")).logsumexp(dim=1)
    return _mean(-in_band, log_probabilities)


def entropy_penalty(log_probabilities: torch.Tensor, valid_mask: torch.Tensor) -> torch.Tensor:
    """Mean over ``valid_mask`` pixels of ``H(Q) = -sum_l Q(l) log Q(l)`` (``0 log 0 = 0``)."""
    if valid_mask.dim() != 4 or valid_mask.shape[1] != 1:
        raise InputError(f"expected valid_mask (B, 1, H, W), got {tuple(valid_mask.shape)}")
    # over the whole volume, then the mask's pixels: no (N, D) copy of the selected rows (and
    # no scatter of them in the backward)
    probabilities = log_probabilities.exp()
    # 0 log 0 = 0, with a finite gradient also where log Q = -inf
    safe_log = torch.where(probabilities > 0, log_probabilities, 0.0)
    terms = (probabilities * safe_log).sum(dim=1, keepdim=True)
    return _mean(-terms[valid_mask], log_probabilities)


def disparity_distribution_loss(
    log_probabilities: torch.Tensor,
    disparity: torch.Tensor,
    valid_mask: torch.Tensor,
    *,
    kind: str = "pl",
    entropy_weight: float = 0.1,
    match_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The paper's training loss: ``CE`` or ``PL`` plus ``entropy_weight * H(Q)``.

    Args:
        kind: ``"ce"``, ``"pl"`` or ``"tolerance"`` (:func:`tolerance_loss`, 3 px).
        entropy_weight: alpha of the entropy penalty (paper: 0.1).
        match_mask: the volume's match mask; pixels whose ground-truth bins have no match are
            left out (:func:`training_mask`).
    """
    losses = {"ce": cross_entropy_loss, "pl": piecewise_linear_loss, "tolerance": tolerance_loss}
    if kind not in losses:
        raise InputError(f"unknown loss kind {kind!r}; valid kinds: {', '.join(sorted(losses))}")
    loss = losses[kind](log_probabilities, disparity, valid_mask, match_mask)
    if entropy_weight:
        mask = training_mask(disparity, valid_mask, log_probabilities.shape[1], match_mask)
        loss = loss + entropy_weight * entropy_penalty(log_probabilities, mask)
    return loss


class DisparityDistributionLoss(nn.Module):
    """Module form of :func:`disparity_distribution_loss`; ``forward(logits, disparity,
    valid_mask)`` takes **logits** and applies ``log_softmax`` over the label axis."""

    def __init__(self, *, kind: str = "pl", entropy_weight: float = 0.1) -> None:
        super().__init__()
        self.kind = kind
        self.entropy_weight = entropy_weight

    def forward(
        self, logits: torch.Tensor, disparity: torch.Tensor, valid_mask: torch.Tensor
    ) -> torch.Tensor:
        return disparity_distribution_loss(
            F.log_softmax(logits, dim=1),
            disparity,
            valid_mask,
            kind=self.kind,
            entropy_weight=self.entropy_weight,
        )
