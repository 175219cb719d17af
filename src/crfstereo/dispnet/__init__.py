"""DispNetCorr1D (Mayer et al. 2016), the learned end-to-end baseline of the paper's Table 1."""

from crfstereo.dispnet.correlation import Correlation1D, correlation_1d
from crfstereo.dispnet.loss import (
    DEFAULT_LOSS_WEIGHTS,
    coarse_to_fine_schedule,
    downsample_disparity,
    multiscale_loss,
    weights_at,
)
from crfstereo.dispnet.model import DispNetConfig, DispNetCorr1D, DispNetOutput
from crfstereo.dispnet.train import (
    DISPNET_TRAIN_CONFIG,
    DatasetSpec,
    evaluate_dispnet,
    load_dispnet,
    save_dispnet_weights,
    train_dispnet,
)

__all__ = [
    "DEFAULT_LOSS_WEIGHTS",
    "DISPNET_TRAIN_CONFIG",
    "DatasetSpec",
    "Correlation1D",
    "DispNetConfig",
    "DispNetCorr1D",
    "DispNetOutput",
    "coarse_to_fine_schedule",
    "correlation_1d",
    "downsample_disparity",
    "evaluate_dispnet",
    "load_dispnet",
    "multiscale_loss",
    "save_dispnet_weights",
    "train_dispnet",
    "weights_at",
]
