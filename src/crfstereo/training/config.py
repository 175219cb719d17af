"""The training loop's settings (:class:`TrainConfig`, saved in every checkpoint) and the
optimiser they name (:func:`build_optimizer`); :mod:`crfstereo.training.loop` runs them."""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from crfstereo._config import JSONConfig
from crfstereo.errors import InputError

__all__ = ["OPTIMIZERS", "TrainConfig", "build_optimizer", "check_resumable"]

OPTIMIZERS = ("adagrad", "sgd", "adam")

# The learning-rate schedule: it is a function of the global step alone, so a resumed run may
# change it (decay a run that has plateaued); check_resumable warns when it does.
_SCHEDULE_FIELDS = frozenset({"lr_milestones", "lr_gamma"})
# Fields that may change between a run and its resumption; all others must match the checkpoint.
_RESUMABLE_CHANGES = _SCHEDULE_FIELDS | frozenset(
    {
        "epochs",
        "max_steps",
        "checkpoint_every",
        "validate_every",
        "log_every",
        "output_dir",
        "num_workers",
        "device",
        "tensorboard",
    }
)


@dataclass(frozen=True)
class TrainConfig(JSONConfig):
    """Everything the loop needs; saved inside every checkpoint.

    Attributes:
        epochs: number of passes over the training set.
        batch_size: samples per optimiser step **per process** (the effective batch under DDP is
            ``batch_size * world_size``).
        crop: ``(height, width)`` of the random training crops, or ``None`` for whole samples.
        learning_rate: base learning rate (parameter groups may set their own ``lr``).
        optimizer: ``"adagrad"``, ``"sgd"`` or ``"adam"``.
        momentum: SGD momentum (ignored by the others).
        weight_decay: L2 penalty passed to the optimiser.
        betas: Adam's ``(beta1, beta2)``.
        lr_milestones: global steps at which the learning rate is multiplied by ``lr_gamma``.
        lr_gamma: factor applied at each milestone.
        gradient_clip: clip the global gradient norm to this value, or ``None``.
        seed: seeds the model-side RNGs at the start, the data order and the crops.
        checkpoint_every: write ``checkpoint.pt`` every this many optimiser steps (and always at
            the end of an epoch).
        validate_every: run ``evaluate_fn`` every this many epochs (and after the last).
        log_every: log a training row every this many steps.
        output_dir: folder of ``checkpoint.pt``, ``last.pt``, ``best.pt`` and ``log.csv``.
        num_workers: DataLoader worker processes.
        device: ``"cpu"``, ``"cuda"`` or ``None`` (CUDA when available).
        max_steps: stop (with a checkpoint) after this many optimiser steps in total; ``None``
            trains all epochs.
        monitor: validation metric that selects ``best.pt`` (lower is better); ``None`` takes the
            first metric ``evaluate_fn`` returns.
        tensorboard: also write TensorBoard events when ``tensorboard`` is installed.
    """

    epochs: int = 10
    batch_size: int = 4
    crop: tuple[int, int] | None = (256, 512)
    learning_rate: float = 1e-3
    optimizer: str = "adam"
    momentum: float = 0.9
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    lr_milestones: tuple[int, ...] = ()
    lr_gamma: float = 0.5
    gradient_clip: float | None = None
    seed: int = 0
    checkpoint_every: int = 1000
    validate_every: int = 1
    log_every: int = 10
    output_dir: str = "runs/train"
    num_workers: int = 0
    device: str | None = None
    max_steps: int | None = None
    monitor: str | None = None
    tensorboard: bool = True

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise InputError(
                f"expected optimizer one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}; fix "
                "by choosing one of those"
            )
        for name in ("epochs", "batch_size", "checkpoint_every", "validate_every", "log_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise InputError(f"expected {name} to be a positive integer, got {value!r}")
        if self.crop is not None and (
            len(self.crop) != 2 or any(not isinstance(size, int) or size < 1 for size in self.crop)
        ):
            raise InputError(
                f"expected crop as (height, width) positive integers or None, got {self.crop!r}"
            )
        if not self.learning_rate > 0:
            raise InputError(f"expected a positive learning_rate, got {self.learning_rate!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise InputError(f"expected max_steps >= 1 or None, got {self.max_steps!r}")


def build_optimizer(parameters: Iterable[Any], config: TrainConfig) -> torch.optim.Optimizer:
    """The optimiser named by ``config.optimizer`` over ``parameters`` (tensors or groups)."""
    if config.optimizer == "adagrad":
        return torch.optim.Adagrad(
            parameters, lr=config.learning_rate, weight_decay=config.weight_decay
        )
    if config.optimizer == "sgd":
        return torch.optim.SGD(
            parameters,
            lr=config.learning_rate,
            momentum=config.momentum,
            weight_decay=config.weight_decay,
        )
    return torch.optim.Adam(
        parameters, lr=config.learning_rate, betas=config.betas, weight_decay=config.weight_decay
    )


def check_resumable(config: TrainConfig, saved: dict[str, Any], *, path: Path, step: int) -> None:
    """Refuse resuming checkpoint ``path`` (its config ``saved``, at global step ``step``) with
    ``config`` when a field outside :data:`_RESUMABLE_CHANGES` differs; warn when the
    learning-rate schedule does (it applies from ``step`` on)."""
    saved = TrainConfig.from_dict(saved).to_dict()
    current = config.to_dict()

    def differences(keys) -> str:
        return ", ".join(f"{key}: {saved[key]!r} -> {current[key]!r}" for key in sorted(keys))

    changed = [key for key in current if current[key] != saved[key]]
    refused = [key for key in changed if key not in _RESUMABLE_CHANGES]
    if refused:
        raise InputError(
            f"expected the same training config as checkpoint '{path}', got changes "
            f"({differences(refused)}); fix by restoring those values or starting a new output_dir"
        )
    rescheduled = [key for key in changed if key in _SCHEDULE_FIELDS]
    if rescheduled:
        warnings.warn(
            f"resuming '{path}' with a new learning-rate schedule ({differences(rescheduled)}): "
            f"the rate from step {step} on follows the new one",
            stacklevel=4,
        )
