"""A small, explicit, resumable training loop (not a framework).

``train(model, loss_fn, dataset, config=TrainConfig(...))`` runs epochs of random crops in a
seeded order, steps an optimiser on ``loss_fn(model, batch)``, validates with a user
``evaluate_fn``, logs to CSV (and TensorBoard if installed), and writes atomic checkpoints that
let a killed run continue exactly where it stopped. Under ``torchrun`` the same call trains with
DDP (see :mod:`crfstereo.training.distributed`).

Determinism: the sample order of epoch ``e`` is ``randperm`` from a generator seeded with
``seed + e``; the crop window of sample ``i`` in epoch ``e`` comes from a generator seeded with a
hash of ``(seed, epoch, i)``. Neither depends on the global RNG or on how many batches were
already drawn, so a resumed run skips the batches it has applied and draws the same crops.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from crfstereo.data.sample import StereoSample, collate_samples
from crfstereo.errors import InputError
from crfstereo.training.checkpoint import (
    capture_rng_state,
    copy_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
    unwrap_model,
)
from crfstereo.training.config import OPTIMIZERS, TrainConfig, build_optimizer, check_resumable
from crfstereo.training.distributed import (
    DistributedContext,
    ResumableDistributedSampler,
    all_gather_objects,
    all_reduce_mean,
    barrier,
    broadcast_object,
    cleanup_distributed,
    init_distributed,
    wrap_model,
)
from crfstereo.training.logging import TrainingLogger

__all__ = ["OPTIMIZERS", "StepInfo", "TrainConfig", "TrainResult", "build_optimizer", "train"]


@dataclass(frozen=True)
class StepInfo:
    """What a ``callback`` sees after each optimiser step."""

    epoch: int
    step_in_epoch: int
    global_step: int
    loss: torch.Tensor
    values: dict[str, Any]


@dataclass
class TrainResult:
    """The trained (unwrapped) model and what happened."""

    model: nn.Module
    log: list[dict[str, Any]]
    global_step: int
    epochs_completed: int
    best_metric: float | None
    best_epoch: int | None
    output_dir: Path
    stopped_early: bool = False
    validation: dict[str, float] = field(default_factory=dict)


LossFunction = Callable[[nn.Module, dict[str, Any]], "torch.Tensor | tuple[torch.Tensor, dict]"]
EvaluateFunction = Callable[[nn.Module, Any], dict[str, float]]


def train(
    model: nn.Module,
    loss_fn: LossFunction,
    train_dataset: Dataset,
    *,
    config: TrainConfig,
    val_dataset: Any = None,
    evaluate_fn: EvaluateFunction | None = None,
    resume: bool | str | os.PathLike[str] = False,
    progress: bool = True,
    parameter_groups: Sequence[dict[str, Any]] | None = None,
    callback: Callable[[StepInfo], None] | None = None,
    metadata: dict[str, Any] | None = None,
) -> TrainResult:
    """Train ``model`` on random crops of ``train_dataset``.

    Args:
        model: the network; moved to the training device. Its parameters are optimised (only those
            with ``requires_grad``) unless ``parameter_groups`` is given.
        loss_fn: ``loss_fn(model, batch) -> loss`` or ``-> (loss, {name: value})``, where ``batch``
            is :func:`crfstereo.data.collate_samples` of the crops with tensors on the device
            (``left``, ``right``: ``(B, 3, h, w)``, ``disparity``: ``(B, 1, h, w)``,
            ``valid_mask``...), plus ``global_step``: the number of steps taken before this one
            (for step-dependent losses). ``model`` may be the DDP wrapper: call it, and reach inner
            attributes through :func:`crfstereo.training.unwrap_model`. The loss should be a mean
            over the batch so that DDP's gradient averaging equals a bigger batch.
        train_dataset: a map-style dataset of :class:`~crfstereo.data.StereoSample`.
        config: the :class:`TrainConfig`.
        val_dataset: passed to ``evaluate_fn``.
        evaluate_fn: ``evaluate_fn(model, val_dataset) -> {metric: value}`` (lower is better for
            ``config.monitor``), run on rank 0 under ``torch.no_grad()`` and ``model.eval()``.
        resume: ``True`` continues from ``output_dir/checkpoint.pt`` when it exists (else starts
            afresh); a path resumes from that file. ``False`` refuses an ``output_dir`` that
            already holds a checkpoint.
        progress: show tqdm progress bars (rank 0 only).
        parameter_groups: optimiser parameter groups (e.g. a different ``lr`` for the CRF).
        callback: called after every optimiser step with a :class:`StepInfo` (raise to stop).
        metadata: extra checkpoint entries, e.g. ``{"model_config": asdict(model_config)}``.

    Returns:
        A :class:`TrainResult`; files in ``config.output_dir``.
    """
    output_dir = Path(config.output_dir)
    checkpoint_path = output_dir / "checkpoint.pt"
    context = init_distributed(device=config.device)
    try:
        return _train(
            model,
            loss_fn,
            train_dataset,
            config=config,
            val_dataset=val_dataset,
            evaluate_fn=evaluate_fn,
            resume=resume,
            progress=progress,
            parameter_groups=parameter_groups,
            callback=callback,
            metadata=metadata or {},
            context=context,
            output_dir=output_dir,
            checkpoint_path=checkpoint_path,
        )
    finally:
        cleanup_distributed(context)


def _train(
    model: nn.Module,
    loss_fn: LossFunction,
    train_dataset: Dataset,
    *,
    config: TrainConfig,
    val_dataset: Any,
    evaluate_fn: EvaluateFunction | None,
    resume: bool | str | os.PathLike[str],
    progress: bool,
    parameter_groups: Sequence[dict[str, Any]] | None,
    callback: Callable[[StepInfo], None] | None,
    metadata: dict[str, Any],
    context: DistributedContext,
    output_dir: Path,
    checkpoint_path: Path,
) -> TrainResult:
    model = unwrap_model(model).to(context.device)
    model.train()
    optimizer = _optimizer(model, config, parameter_groups)
    state = _initial_state(config, context, resume, checkpoint_path)
    if state["checkpoint"] is not None:
        model.load_state_dict(state["checkpoint"]["model"])
        optimizer.load_state_dict(state["checkpoint"]["optimizer"])
    else:
        _seed_everything(config.seed + context.rank)
    run = _Run(
        model=model,
        wrapped=wrap_model(model, context),
        optimizer=optimizer,
        config=config,
        context=context,
        output_dir=output_dir,
        metadata=metadata,
        logger=TrainingLogger(
            output_dir, rows=state["log"], tensorboard=config.tensorboard, enabled=context.is_main
        ),
        position=_Position.from_state(state),
    )
    cropped, sampler, loader, steps_per_epoch = _training_data(train_dataset, config, context)
    position = run.position
    try:
        while position.epoch < config.epochs and not position.stopped_early:
            sampler.set_epoch(position.epoch)
            cropped.set_epoch(position.epoch)
            sampler.set_start(position.step_in_epoch * config.batch_size)
            run.train_epoch(loader, loss_fn, steps_per_epoch, progress, callback)
            if position.stopped_early and position.step_in_epoch < steps_per_epoch:
                run.write(["checkpoint.pt"])
                break
            run.end_epoch(evaluate_fn, val_dataset)
    finally:
        run.logger.close()
    return TrainResult(
        model=model,
        log=list(run.logger.rows),
        global_step=position.global_step,
        epochs_completed=position.epoch,
        best_metric=position.best_metric,
        best_epoch=position.best_epoch,
        output_dir=output_dir,
        stopped_early=position.stopped_early,
        validation=position.validation,
    )


def _optimizer(
    model: nn.Module, config: TrainConfig, parameter_groups: Sequence[dict[str, Any]] | None
) -> torch.optim.Optimizer:
    """The optimiser over ``parameter_groups``, else the model's trainable parameters; every
    group remembers its ``initial_lr`` for the step schedule."""
    if parameter_groups is None:
        parameters: Any = [parameter for parameter in model.parameters() if parameter.requires_grad]
        if not parameters:
            raise InputError(
                "expected a model with trainable parameters, got none with requires_grad; fix by "
                "unfreezing some or passing parameter_groups"
            )
    else:
        parameters = [dict(group) for group in parameter_groups]
    optimizer = build_optimizer(parameters, config)
    for group in optimizer.param_groups:
        group.setdefault("initial_lr", group["lr"])
    return optimizer


def _unreadable_pairs(dataset: Any, depth: int = 0) -> dict[str, str]:
    """``{sample name: reason}`` of the pairs a reader indexed with a file missing
    (:attr:`crfstereo.data.PairDataset.problems`), found through the usual wrappers
    (``ConcatDataset.datasets``, ``Subset.dataset``, ``MixtureDataset.parts``, ...)."""
    problems = getattr(dataset, "problems", None)
    if isinstance(problems, dict):
        return dict(problems)
    found: dict[str, str] = {}
    if depth > 8:
        return found
    children = list(getattr(dataset, "datasets", None) or getattr(dataset, "parts", None) or [])
    inner = getattr(dataset, "dataset", None)
    if inner is not None:
        children.append(inner)
    for child in children:
        found.update(_unreadable_pairs(child, depth + 1))
    return found


def _training_data(train_dataset: Dataset, config: TrainConfig, context: DistributedContext):
    """``(cropped dataset, sampler, loader, steps per epoch)`` of this rank."""
    unreadable = _unreadable_pairs(train_dataset)
    if unreadable:
        listed = "; ".join(f"{name}: {reason}" for name, reason in list(unreadable.items())[:5])
        more = f" (and {len(unreadable) - 5} more)" if len(unreadable) > 5 else ""
        raise InputError(
            f"expected every training pair readable, got {len(unreadable)} with a file missing: "
            f"{listed}{more}; fix by restoring the files or leaving those pairs out (a split "
            "file), before a long run stops at the first of them"
        )
    cropped = _CroppedDataset(train_dataset, crop=config.crop, seed=config.seed)
    sampler = ResumableDistributedSampler(
        cropped, num_replicas=context.world_size, rank=context.rank, seed=config.seed
    )
    steps_per_epoch = sampler.num_samples // config.batch_size
    if steps_per_epoch == 0:
        raise InputError(
            f"expected at least batch_size * world_size = "
            f"{config.batch_size * context.world_size} training samples, got "
            f"{len(train_dataset)}; fix by lowering batch_size or adding data"
        )
    loader = DataLoader(
        cropped,
        batch_size=config.batch_size,
        sampler=sampler,
        collate_fn=collate_samples,
        drop_last=True,
        num_workers=config.num_workers,
        # A private generator: creating a loader iterator must not consume the global torch RNG,
        # or a resumed run (which creates one more iterator) would diverge.
        generator=torch.Generator().manual_seed(config.seed),
        pin_memory=context.device.type == "cuda",
    )
    return cropped, sampler, loader, steps_per_epoch


@dataclass
class _Position:
    """Where a run is, and what it has seen: what a checkpoint restores."""

    epoch: int
    step_in_epoch: int
    global_step: int
    loss_sum: float
    loss_count: int
    best_metric: float | None
    best_epoch: int | None
    validation: dict[str, float] = field(default_factory=dict)
    stopped_early: bool = False

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> _Position:
        names = ("epoch", "step_in_epoch", "global_step", "loss_sum", "loss_count")
        return cls(**{name: state[name] for name in (*names, "best_metric", "best_epoch")})


@dataclass
class _Run:
    """The parts of one training run and its named steps: an epoch of optimiser steps, the
    epoch's end (loss row, validation, checkpoints), and checkpoint writing."""

    model: nn.Module
    wrapped: nn.Module
    optimizer: torch.optim.Optimizer
    config: TrainConfig
    context: DistributedContext
    output_dir: Path
    metadata: dict[str, Any]
    logger: TrainingLogger
    position: _Position

    def snapshot(self) -> dict[str, Any]:
        # Every rank contributes its RNG state and loss accumulator; rank 0 writes them all.
        position = self.position
        per_rank = all_gather_objects(
            {
                "rng": capture_rng_state(),
                "loss_sum": position.loss_sum,
                "loss_count": position.loss_count,
            },
            self.context,
        )
        return {
            **self.metadata,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "config": self.config.to_dict(),
            "epoch": position.epoch,
            "step_in_epoch": position.step_in_epoch,
            "global_step": position.global_step,
            "world_size": self.context.world_size,
            "ranks": per_rank,
            "log": self.logger.rows,
            "best_metric": position.best_metric,
            "best_epoch": position.best_epoch,
        }

    def write(self, names: Sequence[str]) -> None:
        checkpoint = self.snapshot()
        if self.context.is_main:
            save_checkpoint(self.output_dir / names[0], checkpoint)
            for name in names[1:]:  # last.pt, best.pt: the same bytes, linked
                copy_checkpoint(self.output_dir / names[0], self.output_dir / name)
        barrier(self.context)

    def train_epoch(
        self,
        loader: DataLoader,
        loss_fn: LossFunction,
        steps_per_epoch: int,
        progress: bool,
        callback: Callable[[StepInfo], None] | None,
    ) -> None:
        """Optimiser steps until the epoch ends or ``max_steps`` is reached."""
        config, position = self.config, self.position
        bar = tqdm(
            total=steps_per_epoch,
            initial=position.step_in_epoch,
            desc=f"epoch {position.epoch + 1}/{config.epochs}",
            disable=not (progress and self.context.is_main),
            leave=False,
        )
        for batch in loader:
            if position.step_in_epoch >= steps_per_epoch:
                break
            if config.max_steps is not None and position.global_step >= config.max_steps:
                position.stopped_early = True  # resumed a run that had already reached max_steps
                break
            loss, mean_loss, values = self.step(loss_fn, _to_device(batch, self.context.device))
            bar.update(1)
            if position.global_step % config.log_every == 0:
                self.log_step(mean_loss, values)
                bar.set_postfix(loss=f"{mean_loss:.4g}")
            if position.global_step % config.checkpoint_every == 0:
                self.write(["checkpoint.pt"])
            if callback is not None:
                callback(
                    StepInfo(
                        position.epoch,
                        position.step_in_epoch,
                        position.global_step,
                        loss.detach(),
                        values,
                    )
                )
            if config.max_steps is not None and position.global_step >= config.max_steps:
                position.stopped_early = True
                break
        bar.close()

    def step(self, loss_fn: LossFunction, batch: dict[str, Any]):
        """One optimiser step at the scheduled learning rate: ``(loss, its mean over ranks,
        logged values)``."""
        config, position, optimizer = self.config, self.position, self.optimizer
        factor = config.lr_gamma ** sum(m <= position.global_step for m in config.lr_milestones)
        for group in optimizer.param_groups:
            group["lr"] = group["initial_lr"] * factor
        optimizer.zero_grad(set_to_none=True)
        batch = {**batch, "global_step": position.global_step}
        loss, values = _split_loss(loss_fn(self.wrapped, batch))
        # The mean over ranks: every rank sees the same value, so all stop together.
        mean_loss = float(all_reduce_mean(loss.to(torch.float64), self.context))
        if not math.isfinite(mean_loss):
            raise FloatingPointError(
                f"loss is {mean_loss} at epoch {position.epoch}, step {position.step_in_epoch}; "
                "lower learning_rate or set gradient_clip"
            )
        loss.backward()
        if config.gradient_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), config.gradient_clip)
        optimizer.step()
        position.step_in_epoch += 1
        position.global_step += 1
        position.loss_sum += mean_loss
        position.loss_count += 1
        return loss, mean_loss, values

    def log_step(self, mean_loss: float, values: dict[str, Any]) -> None:
        # Loss and logged values are averaged over ranks, so every rank logs the same.
        position = self.position
        value_names = list(values)
        logged = torch.tensor(
            [_as_float(values[name]) for name in value_names], dtype=torch.float64
        )
        if value_names:
            logged = all_reduce_mean(logged.to(self.context.device), self.context)
        row = {
            "epoch": position.epoch,
            "step": position.global_step,
            "split": "train",
            "loss": mean_loss,
        }
        row["learning_rate"] = self.optimizer.param_groups[0]["lr"]
        row.update(dict(zip(value_names, logged.tolist(), strict=True)))
        self.logger.log(row)

    def end_epoch(self, evaluate_fn: EvaluateFunction | None, val_dataset: Any) -> None:
        """The epoch's mean loss, its validation when due (``best.pt`` when it is the best so
        far), and the epoch-end checkpoints."""
        config, position, context = self.config, self.position, self.context
        epoch_loss = position.loss_sum / max(position.loss_count, 1)  # already a mean over ranks
        self.logger.log(
            {
                "epoch": position.epoch,
                "step": position.global_step,
                "split": "train",
                "epoch_loss": epoch_loss,
            }
        )
        names = ["checkpoint.pt", "last.pt"]
        if evaluate_fn is not None and (
            (position.epoch + 1) % config.validate_every == 0 or position.epoch + 1 == config.epochs
        ):
            validation = broadcast_object(
                _evaluate(self.model, evaluate_fn, val_dataset) if context.is_main else None,
                context,
            )
            position.validation = validation
            self.logger.log(
                {
                    "epoch": position.epoch,
                    "step": position.global_step,
                    "split": "val",
                    **validation,
                }
            )
            monitored = _monitored(validation, config.monitor)
            if monitored is not None and (
                position.best_metric is None or monitored < position.best_metric
            ):
                position.best_metric, position.best_epoch = monitored, position.epoch
                names.append("best.pt")
        position.epoch += 1
        position.step_in_epoch = 0
        position.loss_sum, position.loss_count = 0.0, 0
        self.write(names)


def _initial_state(
    config: TrainConfig,
    context: DistributedContext,
    resume: bool | str | os.PathLike[str],
    checkpoint_path: Path,
) -> dict[str, Any]:
    fresh = {
        "checkpoint": None,
        "epoch": 0,
        "step_in_epoch": 0,
        "global_step": 0,
        "loss_sum": 0.0,
        "loss_count": 0,
        "log": [],
        "best_metric": None,
        "best_epoch": None,
    }
    if resume is False:
        if checkpoint_path.exists():
            raise InputError(
                f"expected an empty output_dir, got an existing checkpoint '{checkpoint_path}'; "
                "fix by passing resume=True to continue it or choosing another output_dir"
            )
        return fresh
    path = checkpoint_path if resume is True else Path(resume)
    if resume is True and not path.exists():
        return fresh
    # On the CPU: RNG states must stay CPU tensors; load_state_dict moves the rest to the device.
    checkpoint = load_checkpoint(path, map_location="cpu")
    check_resumable(config, checkpoint["config"], path=path, step=checkpoint["global_step"])
    ranks = checkpoint["ranks"]
    if checkpoint["world_size"] != context.world_size:
        warnings.warn(
            f"resuming a {checkpoint['world_size']}-process run on {context.world_size} "
            "processes: the data split and RNG streams differ from the original run",
            stacklevel=3,
        )
    own = ranks[context.rank % len(ranks)]
    restore_rng_state(own["rng"])
    return {
        "checkpoint": checkpoint,
        "epoch": checkpoint["epoch"],
        "step_in_epoch": checkpoint["step_in_epoch"],
        "global_step": checkpoint["global_step"],
        "loss_sum": own["loss_sum"],
        "loss_count": own["loss_count"],
        "log": checkpoint["log"],
        "best_metric": checkpoint["best_metric"],
        "best_epoch": checkpoint["best_epoch"],
    }


def _evaluate(model: nn.Module, evaluate_fn: EvaluateFunction, dataset: Any) -> dict[str, float]:
    model.eval()
    try:
        with torch.no_grad():
            metrics = evaluate_fn(model, dataset)
    finally:
        model.train()
    if not isinstance(metrics, dict):
        raise InputError(
            f"expected evaluate_fn to return a dict of metrics, got {type(metrics).__name__}"
        )
    return {key: _as_float(value) for key, value in metrics.items()}


def _monitored(metrics: dict[str, float], name: str | None) -> float | None:
    if not metrics:
        return None
    if name is None:
        name = next(iter(metrics))
    if name not in metrics:
        raise InputError(
            f"expected the monitored metric {name!r} among the validation metrics, got "
            f"{sorted(metrics)}; fix by setting TrainConfig.monitor to one of them"
        )
    value = metrics[name]
    return value if math.isfinite(value) else None


def _split_loss(output: Any) -> tuple[torch.Tensor, dict[str, Any]]:
    if isinstance(output, tuple):
        loss, values = output
    else:
        loss, values = output, {}
    if not isinstance(loss, torch.Tensor) or loss.numel() != 1:
        raise InputError(
            f"expected loss_fn to return a scalar tensor (or (scalar, dict)), got {type(loss)}"
        )
    return loss.reshape(()), dict(values)


def _as_float(value: Any) -> float:
    return float(value.detach()) if isinstance(value, torch.Tensor) else float(value)


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    non_blocking = device.type == "cuda"
    return {
        key: value.to(device, non_blocking=non_blocking)
        if isinstance(value, torch.Tensor)
        else value
        for key, value in batch.items()
    }


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (user code may draw from the global RNG)
    torch.manual_seed(seed)


def _mix_seed(*values: int) -> int:
    """A deterministic 63-bit seed from integers (splitmix64-style mixing)."""
    state = 0x9E3779B97F4A7C15
    for value in values:
        state = (state ^ (value & 0xFFFFFFFFFFFFFFFF)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        state ^= state >> 31
    return state & 0x7FFFFFFFFFFFFFFF


class _CroppedDataset(Dataset):
    """``dataset[i]`` cropped at a window drawn from a generator seeded by ``(seed, epoch, i)``."""

    def __init__(self, dataset: Dataset, *, crop: tuple[int, int] | None, seed: int) -> None:
        self.dataset = dataset
        self.crop = crop
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        inner = getattr(self.dataset, "set_epoch", None)
        if callable(inner):  # e.g. MixtureDataset: new draws every epoch
            inner(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> StereoSample:
        sample = self.dataset[index]
        if self.crop is None:
            return sample
        generator = torch.Generator().manual_seed(_mix_seed(self.seed, self.epoch, index))
        height, width = self.crop
        return _random_crop(sample, height, width, generator)


def _random_crop(
    sample: StereoSample, height: int, width: int, generator: torch.Generator
) -> StereoSample:
    try:
        from crfstereo.data.transforms import random_crop
    except ImportError:
        return _private_random_crop(sample, height, width, generator)
    return random_crop(sample, height, width, generator=generator)


def _private_random_crop(
    sample: StereoSample, height: int, width: int, generator: torch.Generator
) -> StereoSample:
    """Fallback used while ``crfstereo.data.transforms`` does not exist."""
    _, full_height, full_width = sample.left.shape
    if full_height < height or full_width < width:
        raise InputError(
            f"expected samples of at least the crop size {height}x{width}, got "
            f"{full_height}x{full_width} for '{sample.name}'; fix by lowering TrainConfig.crop"
        )
    top = int(torch.randint(0, full_height - height + 1, (1,), generator=generator))
    left = int(torch.randint(0, full_width - width + 1, (1,), generator=generator))
    window = (..., slice(top, top + height), slice(left, left + width))

    def cut(tensor: torch.Tensor | None) -> torch.Tensor | None:
        return None if tensor is None else tensor[window].contiguous()

    return dataclasses.replace(
        sample,
        left=cut(sample.left),
        right=cut(sample.right),
        disparity=cut(sample.disparity),
        valid_mask=cut(sample.valid_mask),
        nonoccluded_mask=cut(sample.nonoccluded_mask),
        left_right_mask=cut(sample.left_right_mask),
    )
