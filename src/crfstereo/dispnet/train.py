"""Training DispNetCorr1D with :func:`crfstereo.training.train`, and loading the result.

``train_dispnet`` is what ``crfstereo train-dispnet`` calls: datasets by registry name
(:func:`crfstereo.data.build_dataset`) or as dataset objects, random crops, multi-scale L1 loss,
validation (``bad1``, ``bad3``, ``epe``, ``d1`` on whole images), checkpoints, resume and DDP
(launch the calling script with ``torchrun``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import ConcatDataset, Dataset

from crfstereo.dispnet.loss import DEFAULT_LOSS_WEIGHTS, LossSchedule, multiscale_loss, weights_at
from crfstereo.dispnet.model import DispNetConfig, DispNetCorr1D
from crfstereo.errors import InputError
from crfstereo.training import TrainConfig, TrainResult, load_checkpoint, train

__all__ = [
    "DatasetSpec",
    "evaluate_dispnet",
    "load_dispnet",
    "save_dispnet_weights",
    "train_dispnet",
]

#: Our defaults, modelled on Mayer et al.'s setting (Adam, learning rate 1e-4, 384x768 crops);
#: batch size, epochs and checkpoint interval are ours.
DISPNET_TRAIN_CONFIG = TrainConfig(
    epochs=100,
    batch_size=4,
    crop=(384, 768),
    learning_rate=1e-4,
    optimizer="adam",
    checkpoint_every=500,
    monitor="bad3",
    output_dir="runs/dispnet",
)


@dataclass(frozen=True)
class DatasetSpec:
    """A dataset by registry name: ``build_dataset(name, root, **options)``."""

    name: str
    root: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def build(self) -> Dataset:
        from crfstereo.data import build_dataset

        return build_dataset(self.name, self.root, **dict(self.options))


def _dataset(datasets: Dataset | DatasetSpec | Sequence[Dataset | DatasetSpec]) -> Dataset:
    if isinstance(datasets, Dataset | DatasetSpec):
        datasets = [datasets]
    parts = [item.build() if isinstance(item, DatasetSpec) else item for item in datasets]
    if not parts:
        raise InputError("expected at least one training dataset, got none")
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)


def evaluate_dispnet(
    model: torch.nn.Module, dataset: Dataset, *, max_pairs: int | None = None
) -> dict[str, float]:
    """Mean over pairs of ``bad3``, ``bad1``, ``d1``, ``epe`` (:mod:`crfstereo.metrics`), whole
    images; pairs without ground truth are skipped."""
    from crfstereo.evaluation import validate_model

    mean = validate_model(model, lambda network, left, right: network(left, right), dataset,
                          max_pairs=max_pairs)  # fmt: skip
    return {"bad3": mean.bad3, "bad1": mean.bad1, "d1": mean.d1, "epe": mean.epe}


def train_dispnet(
    config: TrainConfig = DISPNET_TRAIN_CONFIG,
    *,
    train_datasets: Dataset | DatasetSpec | Sequence[Dataset | DatasetSpec],
    val_datasets: Dataset | DatasetSpec | Sequence[Dataset | DatasetSpec] | None = None,
    model_config: DispNetConfig | None = None,
    loss_weights: Sequence[float] = DEFAULT_LOSS_WEIGHTS,
    loss_schedule: LossSchedule | None = None,
    initial_weights: str | os.PathLike[str] | None = None,
    resume: bool | str | os.PathLike[str] = False,
    progress: bool = True,
    max_val_pairs: int | None = None,
    evaluate_fn: Callable[[torch.nn.Module, Any], dict[str, float]] | None = None,
) -> TrainResult:
    """Train a :class:`DispNetCorr1D` and return the :class:`~crfstereo.training.TrainResult`.

    Args:
        config: loop settings (:data:`DISPNET_TRAIN_CONFIG` by default; set ``output_dir``).
        train_datasets: datasets or :class:`DatasetSpec` (concatenated); every sample needs
            ground truth and must be at least ``config.crop`` in size.
        val_datasets: validated every ``config.validate_every`` epochs on whole images.
        model_config: the network (default: the paper's, ``DispNetConfig()``).
        loss_weights: per-scale weights, pr1 first.
        loss_schedule: ``(first_step, weights)`` phases that replace ``loss_weights`` by global
            step (:func:`~crfstereo.dispnet.loss.weights_at`; e.g.
            :func:`~crfstereo.dispnet.loss.coarse_to_fine_schedule`); a resumed run takes the
            phase of its step.
        initial_weights: fine-tune from a checkpoint or safetensors file of :func:`load_dispnet`.
        resume: see :func:`crfstereo.training.train`.
        progress: progress bars.
        max_val_pairs: validate on at most this many pairs.
        evaluate_fn: replaces :func:`evaluate_dispnet`: ``evaluate_fn(model, val_datasets)``
            with ``val_datasets`` as given (for example a dict of per-set datasets), returning
            ``{metric: value}`` with ``config.monitor`` among them.

    The checkpoints in ``config.output_dir`` carry ``"model_config"``, so
    ``load_dispnet(output_dir / "best.pt")`` rebuilds the network.
    """
    if initial_weights is not None:
        model = load_dispnet(initial_weights)
        if model_config is not None and model.config != model_config:
            raise InputError(
                f"expected initial weights of config {model_config}, got {model.config}; fix by "
                "leaving model_config unset when fine-tuning"
            )
    else:
        torch.manual_seed(config.seed)
        model = DispNetCorr1D(model_config)
    weights = tuple(float(weight) for weight in loss_weights)
    if loss_schedule is not None:
        weights_at(loss_schedule, 0)  # checks the phases before the first step

    def loss_fn(network: torch.nn.Module, batch: dict[str, Any]):
        if batch["disparity"] is None:
            raise InputError(
                f"expected training pairs with ground truth, got {batch['name']} without; fix by "
                "choosing a training split that has disparity maps"
            )
        output = network(batch["left"], batch["right"])
        step_weights = (
            weights if loss_schedule is None else weights_at(loss_schedule, batch["global_step"])
        )
        return multiscale_loss(
            output, batch["disparity"], batch["valid_mask"], weights=step_weights
        )

    if evaluate_fn is not None:
        val_dataset = val_datasets
    else:
        val_dataset = None if val_datasets is None else _dataset(val_datasets)
        evaluate_fn = (
            None
            if val_dataset is None
            else lambda network, data: evaluate_dispnet(network, data, max_pairs=max_val_pairs)
        )
    return train(
        model,
        loss_fn,
        _dataset(train_datasets),
        config=config,
        val_dataset=val_dataset,
        evaluate_fn=evaluate_fn,
        resume=resume,
        progress=progress,
        metadata={"model_config": model.config.to_dict(), "model_class": "DispNetCorr1D"},
    )


def save_dispnet_weights(
    model: DispNetCorr1D,
    path: str | os.PathLike[str],
    *,
    metadata: Mapping[str, str] = (),
    dtype: torch.dtype = torch.float32,
) -> Path:
    """Write the weights as safetensors with the config (JSON) in the file's metadata.

    ``dtype=torch.float16`` halves the file (the shipped network); :func:`load_dispnet` always
    returns float32 parameters.
    """
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = model.state_dict()
    tensors = {key: value.detach().cpu().to(dtype).contiguous() for key, value in state.items()}
    header = {"model_class": "DispNetCorr1D", "model_config": json.dumps(model.config.to_dict())}
    header.update(dict(metadata))
    save_file(tensors, str(path), metadata=header)
    return path


def load_dispnet(
    path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
) -> DispNetCorr1D:
    """A :class:`DispNetCorr1D` (in eval mode) from a training checkpoint or a safetensors file."""
    path = Path(path)
    if path.suffix == ".safetensors":
        if not path.is_file():
            raise InputError(f"expected a DispNet weights file at '{path}', got no such file")
        from safetensors import safe_open

        with safe_open(str(path), framework="pt", device=str(map_location)) as handle:
            header = handle.metadata() or {}
            state = {key: handle.get_tensor(key).float() for key in handle.keys()}  # noqa: SIM118
        if "model_config" not in header:
            raise InputError(
                f"expected 'model_config' in the metadata of '{path}', got keys {sorted(header)}; "
                "fix by writing it with crfstereo.dispnet.save_dispnet_weights"
            )
        config = DispNetConfig.from_dict(json.loads(header["model_config"]))
    else:
        checkpoint = load_checkpoint(path, map_location=map_location)
        if "model_config" not in checkpoint:
            raise InputError(
                f"expected a DispNet checkpoint with 'model_config' in '{path}', got keys "
                f"{sorted(checkpoint)}; fix by using a checkpoint written by train_dispnet"
            )
        config = DispNetConfig.from_dict(checkpoint["model_config"])
        state = checkpoint["model"]
    model = DispNetCorr1D(config)
    model.load_state_dict(state)
    return model.to(map_location).eval()
