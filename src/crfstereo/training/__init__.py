"""Reusable training machinery: a resumable loop, atomic checkpoints, DDP with torchrun.

See ``docs/training.md``.
"""

from crfstereo.training import checkpoint as _checkpoint
from crfstereo.training.checkpoint import *  # noqa: F403
from crfstereo.training.distributed import (
    DistributedContext,
    ResumableDistributedSampler,
    cleanup_distributed,
    init_distributed,
    wrap_model,
)
from crfstereo.training.logging import TrainingLogger
from crfstereo.training.loop import (
    OPTIMIZERS,
    StepInfo,
    TrainConfig,
    TrainResult,
    build_optimizer,
    train,
)

__all__ = [
    "OPTIMIZERS",
    "DistributedContext",
    "ResumableDistributedSampler",
    "StepInfo",
    "TrainConfig",
    "TrainResult",
    "TrainingLogger",
    "build_optimizer",
    "cleanup_distributed",
    "init_distributed",
    "train",
    "wrap_model",
]
__all__ += _checkpoint.__all__
