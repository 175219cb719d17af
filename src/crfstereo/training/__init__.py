"""Reusable training machinery: a resumable loop, atomic checkpoints, DDP with torchrun.

See ``docs/training.md``.
"""

from crfstereo.training.checkpoint import (
    capture_rng_state,
    copy_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
    unwrap_model,
)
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
    "capture_rng_state",
    "cleanup_distributed",
    "copy_checkpoint",
    "init_distributed",
    "load_checkpoint",
    "restore_rng_state",
    "save_checkpoint",
    "train",
    "unwrap_model",
    "wrap_model",
]
