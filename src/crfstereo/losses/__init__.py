"""Training losses on the CRF's label distribution: CE, piecewise-linear (PL) and the 3-px
tolerance loss, each with the paper's entropy penalty (``distribution.py``; the fused CE / PL
pass from the logits and its gradient are compiled in ``_numba.py``)."""

from crfstereo.losses.distribution import (
    DisparityDistributionLoss,
    cross_entropy_loss,
    disparity_distribution_loss,
    disparity_distribution_loss_from_logits,
    entropy_penalty,
    piecewise_linear_loss,
    tolerance_loss,
    training_mask,
)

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
