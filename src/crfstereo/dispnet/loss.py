"""Multi-scale L1 (end-point) loss of DispNetCorr1D.

Each prediction ``pr_k`` (scale factor ``s = 2**k``) is compared with the ground truth
downsampled to its scale: the GT is padded on the bottom/right (as invalid) to ``s`` times the
prediction size, each ``s x s`` block is averaged over its **valid** pixels, and the value is
divided by ``s`` (disparities are in pixels of the scale). A block without a valid pixel is
invalid. The loss of a scale is the mean absolute error over its valid pixels (per sample, then
averaged over the batch); the total is ``sum_k weight_k * loss_k``. For 1-D disparity the
absolute error is the end-point error.

Weights: Mayer et al. train with a curriculum that moves the loss weight from the coarse to the
fine predictions. Fixed weights ``(pr1 ... pr6) = (1, 1/2, 1/4, 1/8, 1/16, 1/32)`` are the
default (:data:`DEFAULT_LOSS_WEIGHTS`, our choice, not the paper's numbers). A schedule is a
sequence of ``(first_step, weights)`` phases (:func:`weights_at`);
:func:`coarse_to_fine_schedule` gives ours: four equal phases over a run, each with its peak
weight one scale finer, the last one the default weights.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.nn import functional

from crfstereo.dispnet.model import PREDICTION_SCALES, DispNetOutput
from crfstereo.errors import InputError

__all__ = [
    "DEFAULT_LOSS_WEIGHTS",
    "coarse_to_fine_schedule",
    "downsample_disparity",
    "multiscale_loss",
    "weights_at",
]

DEFAULT_LOSS_WEIGHTS = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)

#: pr1 ... pr6 weights of the four phases of :func:`coarse_to_fine_schedule`, coarse first.
#: Every prediction keeps some weight, so that the full-resolution output (from pr1) is trained,
#: and its validation means something, from the first step.
_PHASES = (
    (0.125, 0.125, 0.25, 0.5, 1.0, 1.0),
    (0.25, 0.25, 0.5, 1.0, 1.0, 0.5),
    (0.5, 0.5, 1.0, 0.5, 0.25, 0.125),
    DEFAULT_LOSS_WEIGHTS,
)

LossSchedule = Sequence[tuple[int, Sequence[float]]]


def coarse_to_fine_schedule(total_steps: int) -> tuple[tuple[int, tuple[float, ...]], ...]:
    """Four phases of ``total_steps / 4`` steps: the loss weight peaks at pr5-pr6 (1/32-1/64),
    then pr4-pr5, then pr3, and ends on :data:`DEFAULT_LOSS_WEIGHTS` (peak at pr1), as Mayer et
    al. move it from the coarse to the fine predictions (the numbers are ours; unlike theirs,
    no prediction has weight 0)."""
    if isinstance(total_steps, bool) or not isinstance(total_steps, int) or total_steps < 4:
        raise InputError(f"expected total_steps an integer >= 4, got {total_steps!r}")
    return tuple((phase * total_steps // 4, weights) for phase, weights in enumerate(_PHASES))


def weights_at(schedule: LossSchedule, step: int) -> tuple[float, ...]:
    """The weights of the last phase of ``schedule`` that starts at or before ``step``.

    ``schedule``: ``(first_step, weights)`` phases in increasing ``first_step``, the first at 0.
    """
    starts = [int(start) for start, _ in schedule]
    if not starts or starts[0] != 0 or starts != sorted(set(starts)):
        raise InputError(
            f"expected loss-schedule phases starting at step 0 in increasing order, got {starts}"
        )
    chosen = max(index for index, start in enumerate(starts) if start <= step)
    return tuple(float(weight) for weight in schedule[chosen][1])


def downsample_disparity(
    disparity: torch.Tensor, valid_mask: torch.Tensor, factor: int, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth at scale ``1 / factor``: masked block mean, divided by ``factor``.

    Args:
        disparity: ``(B, 1, H, W)`` full-resolution pixels.
        valid_mask: ``(B, 1, H, W)`` bool.
        factor: block size ``s``.
        size: ``(h, w)`` of the target scale with ``h * s >= H`` and ``w * s >= W`` (the extra
            rows/columns are padding and invalid).

    Returns:
        ``(disparity, valid_mask)`` of shape ``(B, 1, h, w)``; 0 where invalid.
    """
    B, _, H, W = disparity.shape
    height, width = size
    if height * factor < H or width * factor < W:
        raise InputError(
            f"expected a scale-{factor} size covering {H}x{W}, got {height}x{width}; fix by "
            "passing predictions made from this ground truth's images"
        )
    valid = valid_mask.to(disparity.dtype)
    padding = (0, width * factor - W, 0, height * factor - H)
    values = functional.pad(torch.where(valid_mask, disparity, 0.0), padding)
    weights = functional.pad(valid, padding)
    total = functional.avg_pool2d(values, factor) * factor**2  # (B, 1, h, w) block sums
    count = functional.avg_pool2d(weights, factor) * factor**2
    valid_small = count > 0.5
    small = torch.where(valid_small, total / count.clamp(min=1) / factor, 0.0)
    return small, valid_small


def multiscale_loss(
    output: DispNetOutput | Sequence[torch.Tensor],
    disparity: torch.Tensor,
    valid_mask: torch.Tensor,
    *,
    weights: Sequence[float] = DEFAULT_LOSS_WEIGHTS,
    scales: Sequence[int] = PREDICTION_SCALES,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted sum of per-scale masked L1 losses.

    Args:
        output: a :class:`~crfstereo.dispnet.DispNetOutput` or the predictions ``(pr1, ...)``
            (each ``(B, 1, h_k, w_k)``).
        disparity: ``(B, 1, H, W)`` ground truth (0 where invalid).
        valid_mask: ``(B, 1, H, W)`` bool; invalid pixels contribute exactly zero gradient.
        weights: one weight per prediction, finest first.
        scales: downsampling factor of each prediction (ignored for a ``DispNetOutput``).

    Returns:
        ``(loss, {"epe_pr1": ..., ..., "epe_pr6": ...})``: the scalar loss and the per-scale
        errors (in pixels of each scale, detached).
    """
    if isinstance(output, DispNetOutput):
        predictions, scales = output.predictions, output.scales
    else:
        predictions = tuple(output)
    if not len(predictions) == len(scales) == len(weights):
        raise InputError(
            f"expected one weight and one scale per prediction, got {len(predictions)} "
            f"predictions, {len(weights)} weights and {len(scales)} scales"
        )
    if disparity.ndim != 4 or disparity.shape[1] != 1 or valid_mask.shape != disparity.shape:
        raise InputError(
            f"expected disparity and valid_mask of shape (B, 1, H, W), got "
            f"{tuple(disparity.shape)} and {tuple(valid_mask.shape)}"
        )
    if valid_mask.dtype != torch.bool:
        raise InputError(f"expected a bool valid_mask, got {valid_mask.dtype}")
    total = disparity.new_zeros(())
    logged: dict[str, torch.Tensor] = {}
    for index, (prediction, scale, weight) in enumerate(
        zip(predictions, scales, weights, strict=True)
    ):
        target, valid = downsample_disparity(
            disparity, valid_mask, scale, tuple(prediction.shape[-2:])
        )
        # where() (not a product with the mask) so masked pixels get exactly zero gradient.
        error = torch.where(valid, (prediction - target).abs(), 0.0)
        per_sample = error.sum(dim=(1, 2, 3)) / valid.sum(dim=(1, 2, 3)).clamp(min=1)
        scale_loss = per_sample.mean()
        logged[f"epe_pr{index + 1}"] = scale_loss.detach()
        if weight != 0:
            total = total + weight * scale_loss
    return total, logged
