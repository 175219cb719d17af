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

import numpy as np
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
    "disparity_distribution_loss_from_logits",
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


def _split_bins(target: torch.Tensor, num_labels: int):
    """PL's target for ground truths ``target`` ``(N,)`` in ``[0, D - 1]``: the bins ``lower``,
    ``upper = lower + 1`` (both clamped to ``D - 1``) and the weight ``fraction`` of ``upper``."""
    lower = target.floor().long().clamp(max=num_labels - 1)
    upper = (lower + 1).clamp(max=num_labels - 1)
    return lower, upper, (target - lower.to(target.dtype)).clamp(0, 1)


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
    lower, upper, fraction = _split_bins(disparity[mask], D)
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


class _FusedDistributionLoss(torch.autograd.Function):
    """``(rows (M, D) logits, pixels, lower, upper, fraction, alpha) -> loss``: CE / PL plus
    ``alpha * H(Q)``, averaged over the ``pixels`` rows, by the Numba kernels of
    :mod:`crfstereo.losses._numba` (one pass forward, one backward)."""

    @staticmethod
    def forward(ctx, rows, pixels, lower, upper, fraction, entropy_weight):  # type: ignore[override]
        from crfstereo.losses import _numba as kernels
        from crfstereo.runtime import numba_threads

        numba_threads()
        S = pixels.numel()
        weight = rows.detach().numpy().dtype.type(entropy_weight)
        normaliser, entropy = torch.empty(S, dtype=rows.dtype), torch.empty(S, dtype=rows.dtype)
        partial = np.zeros(-(-S // kernels._BLOCK), np.float64)
        arguments = (rows.detach(), pixels, lower, upper, fraction)
        kernels.distribution_loss_forward(
            *[t.numpy() for t in arguments], weight, normaliser.numpy(), entropy.numpy(), partial
        )
        ctx.save_for_backward(*arguments, normaliser, entropy)
        ctx.entropy_weight = weight
        return torch.tensor(float(partial.sum()) / S, dtype=rows.dtype)

    @staticmethod
    def backward(ctx, grad_loss):  # type: ignore[override]
        from crfstereo.losses import _numba as kernels
        from crfstereo.runtime import numba_threads

        numba_threads()
        saved = ctx.saved_tensors
        rows, pixels = saved[0], saved[1]
        grad = torch.zeros_like(rows)  # rows of unsupervised pixels: 0
        scale = ctx.entropy_weight.dtype.type(float(grad_loss) / pixels.numel())
        kernels.distribution_loss_backward(
            *[t.numpy() for t in saved[:5]], ctx.entropy_weight, saved[5].numpy(),
            saved[6].numpy(), scale, grad.numpy(),
        )  # fmt: skip
        return grad, None, None, None, None, None


def disparity_distribution_loss_from_logits(
    logits: torch.Tensor,
    disparity: torch.Tensor,
    valid_mask: torch.Tensor,
    *,
    kind: str = "pl",
    entropy_weight: float = 0.1,
    match_mask: torch.Tensor | None = None,
    engine: str = "auto",
) -> torch.Tensor:
    """:func:`disparity_distribution_loss` of ``log_softmax(logits, 1)``, from the **logits**
    ``(B, D, H, W)``: the same value and gradient (tests/test_losses.py).

    ``engine``: ``"numba"`` computes the CE / PL loss and the entropy in one fused pass over the
    volume, and the gradient in one more (CPU float32 / float64; the logits are read pixel-major,
    without a copy when their ``(B, H, W, D)`` permutation is contiguous, as the CRF returns
    them); ``"torch"`` is the composite of :func:`torch.log_softmax` and
    :func:`disparity_distribution_loss` (any device, any kind); ``"auto"`` (default) takes
    ``"numba"`` where it applies (CPU, ``kind`` ``"ce"`` or ``"pl"``, float32 / float64) and
    Numba imports.
    """
    _check(logits, disparity, valid_mask)
    losses = ("ce", "pl", "tolerance")
    if kind not in losses:
        raise InputError(f"unknown loss kind {kind!r}; valid kinds: {', '.join(sorted(losses))}")
    if engine not in ("auto", "numba", "torch"):
        raise InputError(f"expected engine 'auto', 'numba' or 'torch', got {engine!r}")
    applies = (
        logits.device.type == "cpu"
        and kind in ("ce", "pl")
        and logits.dtype in (torch.float32, torch.float64)
    )
    if engine == "numba" and not applies:
        raise InputError(
            "engine 'numba' of the distribution loss takes CPU float32 / float64 logits and kind "
            f"'ce' or 'pl', got {logits.device.type} {logits.dtype} and {kind!r}; fix by passing "
            "engine='torch' (or 'auto')"
        )
    if engine == "auto":
        from crfstereo.runtime import numba_available

        engine = "numba" if applies and numba_available() else "torch"
    if engine == "torch":
        return disparity_distribution_loss(
            F.log_softmax(logits, dim=1),
            disparity,
            valid_mask,
            kind=kind,
            entropy_weight=entropy_weight,
            match_mask=match_mask,
        )
    B, D, H, W = logits.shape
    mask = training_mask(disparity, valid_mask, D, match_mask)
    pixels = mask.reshape(-1).nonzero().squeeze(1)
    if pixels.numel() == 0:
        return logits.sum() * 0.0  # as _mean: no supervised pixel, zero gradients
    target = disparity.reshape(-1)[pixels].to(logits.dtype)
    if kind == "ce":
        lower = target.round().long()
        upper, fraction = lower, torch.zeros_like(target)
    else:
        lower, upper, fraction = _split_bins(target, D)
    rows = logits.permute(0, 2, 3, 1).reshape(B * H * W, D)  # a view for pixel-major logits
    if not rows.is_contiguous():
        rows = rows.contiguous()
    return _FusedDistributionLoss.apply(rows, pixels, lower, upper, fraction, entropy_weight)


class DisparityDistributionLoss(nn.Module):
    """Module form of :func:`disparity_distribution_loss_from_logits`: ``forward(logits,
    disparity, valid_mask)`` takes **logits** (``log_softmax`` over the label axis gives
    ``log Q``)."""

    def __init__(self, *, kind: str = "pl", entropy_weight: float = 0.1) -> None:
        super().__init__()
        self.kind = kind
        self.entropy_weight = entropy_weight

    def forward(
        self, logits: torch.Tensor, disparity: torch.Tensor, valid_mask: torch.Tensor
    ) -> torch.Tensor:
        return disparity_distribution_loss_from_logits(
            logits, disparity, valid_mask, kind=self.kind, entropy_weight=self.entropy_weight
        )
