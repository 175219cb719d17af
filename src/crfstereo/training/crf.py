"""End-to-end training of MC-CNN + dense CRF (the paper's contribution; DESIGN.md section 3).

Stage 1 trains the CRF alone with MC-CNN frozen (Adagrad, learning rate 0.1, the paper's 30
epochs); stage 2 trains both jointly (the paper's 50 more epochs), the CNN at its own, smaller
learning rate. Both stages run :func:`crfstereo.training.train` (random crops, validation of the
1-px and 3-px errors every epoch, atomic resumable checkpoints, CSV logs, DDP under
``torchrun``), each in its own sub-folder of ``output_dir`` (``crf/`` and ``joint/``); stage 2
starts from stage 1's final weights. The loss is CE or PL on the CRF's marginals plus
``alpha * H(Q)`` (:mod:`crfstereo.losses`), and, with ``photometric_weight > 0``, that weight
times the self-supervised photometric loss (:func:`crfstereo.losses.photometric_loss`, SSIM +
L1 of the left view rebuilt from the right by the CRF's expected disparity) on the pixels of each
pair's ``left_right_mask`` (pairs without one add no such term).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from crfstereo.cost.weights import STEREO_CRF_FORMAT as FORMAT
from crfstereo.cost.weights import is_stereo_crf_file
from crfstereo.crf.mean_field import MeanFieldConfig, MeanFieldCRF
from crfstereo.errors import InputError
from crfstereo.losses import disparity_distribution_loss_from_logits, photometric_loss
from crfstereo.readout import argmax_disparity, local_expectation
from crfstereo.training.loop import TrainConfig, TrainResult, train

__all__ = [
    "StereoCRFNet",
    "CRFTrainingConfig",
    "train_stereo_crf",
    "evaluate_stereo_crf",
    "expected_disparity",
    "save_stereo_crf",
    "load_stereo_crf",
    "is_stereo_crf_file",
]


class StereoCRFNet(nn.Module):
    """MC-CNN and the dense CRF as one network.

    ``forward(left, right) -> (logits, match_mask)``: ``(B, 3, H, W)`` pair in ``[0, 1]`` ->
    CRF logits ``(B, D, H, W)`` (a **score**: ``log_softmax`` gives ``log Q``) and the mask of
    the labels they range over (the match mask; every label with the CRF's ``unmatched="mean"``,
    so the loss then supervises the pixels whose match leaves the right image too).

    Args:
        network: the MC-CNN descriptor network (:class:`crfstereo.cost.MCCNNFast`).
        crf_config: the CRF's settings.
        num_labels: ``D``, the disparity labels the CRF is built for.
    """

    def __init__(self, network: nn.Module, crf_config: MeanFieldConfig, num_labels: int) -> None:
        super().__init__()
        from crfstereo.cost import MCCNNCost

        self.network = network
        self.cost = MCCNNCost(network, border_fix=True)
        self.crf = MeanFieldCRF(crf_config, num_labels=num_labels)
        self.num_labels = num_labels

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        volume = self.cost(left, right, self.num_labels)
        result = self.crf(volume.similarity, left, volume.match_mask)
        return result.logits, self.crf.label_mask(volume.match_mask)


@dataclass(frozen=True)
class CRFTrainingConfig:
    """Settings of :func:`train_stereo_crf` (saved with the weights).

    Attributes:
        weights: the MC-CNN to start from (registered name or path).
        num_labels: ``D``.
        crf: initial CRF settings (e.g. from ``crfstereo calibrate``).
        loss: ``"pl"``, ``"ce"`` or ``"tolerance"`` (3 px band); ``entropy_weight``: alpha of
            ``H(Q)`` (paper 0.1).
        crf_epochs, joint_epochs: the two stages (paper: 30 and 50; 0 skips a stage).
        crf_learning_rate: Adagrad learning rate of the CRF parameters (paper 0.1).
        crf_learning_rates: optional per-parameter rates overriding ``crf_learning_rate``, keyed
            by the first component of the CRF parameter's name (``unary_scale``,
            ``appearance_weight``, ``smoothness_weight``, ``compatibility``): the parameters
            live on very different scales (weights ~20, compatibility ~1).
        cnn_learning_rate: learning rate of MC-CNN in the joint stage.
        joint_optimizer: the joint stage's optimiser (a name of
            :data:`crfstereo.training.config.OPTIMIZERS`); ``None`` (default): ``loop``'s, as
            in the CRF stage. Adagrad's step shrinks as its squared gradients add up; Adam's
            does not, so a long joint stage keeps moving.
        joint_crf_rate_scale: the CRF's rates times this in the joint stage (1: as in the CRF
            stage); Adam moves each parameter by about its rate every step, Adagrad by its
            rate on the first step only, so the same rates are not the same speed.
        supervise_occluded: also supervise the pixels a reader marks occluded (``False`` in
            ``nonoccluded_mask``), as the benchmarks score them; ``False`` (default): the paper's
            loss, on non-occluded pixels only. Pixels whose match lies outside the right image
            stay out either way (no label can be right there).
        photometric_weight: weight of the photometric loss on the pixels of a pair's
            ``StereoSample.left_right_mask`` (0: none, and the loss is exactly the supervised
            one); it is added to the supervised loss on the pair's labelled pixels, and a pair
            with a mask but no labels trains on it alone.
        photometric_alpha: SSIM's share of the photometric error (Godard et al.: 0.85).
        photometric_radius: the expected disparity the right view is warped by: ``None``, the
            mean of ``Q`` over all labels (the soft-argmax); ``k``, its mean over the labels
            within ``k`` of the argmax (:func:`crfstereo.readout.local_expectation`).
        loop: the loop settings shared by both stages (crop, batch, seed, output_dir, ...).
    """

    weights: str = "mccnn-fast-kitti2012"
    num_labels: int = 228
    crf: MeanFieldConfig = field(default_factory=MeanFieldConfig)
    loss: str = "pl"
    entropy_weight: float = 0.1
    crf_epochs: int = 30
    joint_epochs: int = 50
    crf_learning_rate: float = 0.1
    crf_learning_rates: dict[str, float] | None = None
    cnn_learning_rate: float = 1e-3
    joint_optimizer: str | None = None
    joint_crf_rate_scale: float = 1.0
    supervise_occluded: bool = False
    photometric_weight: float = 0.0
    photometric_alpha: float = 0.85
    photometric_radius: int | None = None
    loop: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            epochs=1,
            batch_size=1,
            crop=(256, 512),
            optimizer="adagrad",
            learning_rate=0.1,
            checkpoint_every=50,
            monitor="bad3",
            output_dir="runs/crf",
        )
    )

    def __post_init__(self) -> None:
        from crfstereo.training.config import OPTIMIZERS

        if self.joint_optimizer is not None and self.joint_optimizer not in OPTIMIZERS:
            raise InputError(
                f"expected joint_optimizer in {OPTIMIZERS} or None (the loop's), got "
                f"{self.joint_optimizer!r}"
            )
        if not (math.isfinite(self.joint_crf_rate_scale) and self.joint_crf_rate_scale > 0):
            raise InputError(
                f"expected a finite joint_crf_rate_scale > 0, got {self.joint_crf_rate_scale}"
            )
        if not (math.isfinite(self.photometric_weight) and self.photometric_weight >= 0):
            raise InputError(
                f"expected a finite photometric_weight >= 0 (0 = none), got "
                f"{self.photometric_weight}"
            )
        if not 0 <= self.photometric_alpha <= 1:
            raise InputError(f"expected photometric_alpha in [0, 1], got {self.photometric_alpha}")
        if self.photometric_radius is not None and self.photometric_radius < 0:
            raise InputError(
                f"expected photometric_radius >= 0 labels or None (all labels), got "
                f"{self.photometric_radius}"
            )


def expected_disparity(
    logits: torch.Tensor, match_mask: torch.Tensor, *, radius: int | None = None
) -> torch.Tensor:
    """The CRF's expected disparity ``(B, 1, H, W)``, differentiable in ``logits``.

    The mean label of ``Q = softmax(logits)`` over the matched labels: with ``radius=None``
    over every label (the soft-argmax ``sum_l l Q(l) / sum_l Q(l)``, the same values as
    :func:`crfstereo.readout.local_expectation`'s all-label window, computed without its
    gathers), else ``local_expectation`` over the labels within ``radius`` of the argmax. A
    pixel with no matched label gets the middle label.

    Args:
        logits: ``(B, D, H, W)`` CRF logits (a score).
        match_mask: bool, broadcastable to ``(B, D, H, W)``.
        radius: ``None`` or the window's half-width ``k >= 0`` in labels.
    """
    probability = torch.softmax(logits, dim=1)
    if radius is None:
        # local_expectation's window over all D labels, without its (B, D, H, W) index gathers:
        # 0.21x its forward + backward time at 228 x 256 x 512 (benchmarks/
        # bench_expected_disparity.py); the test checks both give the same values.
        labels = torch.arange(logits.shape[1], dtype=logits.dtype, device=logits.device)
        weight = probability * match_mask
        total = weight.sum(dim=1, keepdim=True)
        mean = (weight * labels.view(1, -1, 1, 1)).sum(dim=1, keepdim=True)
        middle = float((logits.shape[1] - 1) // 2)
        usable = total > 0
        return torch.where(usable, mean / torch.where(usable, total, 1.0), middle)
    centre = argmax_disparity(logits.detach(), match_mask)
    return local_expectation(centre, probability, match_mask, radius=radius)


def _loss_fn(config: CRFTrainingConfig):
    photometric = config.photometric_weight != 0

    def loss_fn(model: nn.Module, batch: dict[str, Any]):
        unlabeled = photometric and batch.get("left_right_mask") is not None
        if batch["disparity"] is None and not unlabeled:
            raise InputError(
                f"expected training pairs with ground truth, got {batch['name']}; choose a "
                "split with disparity maps"
            )
        logits, match_mask = model(batch["left"], batch["right"])
        if not photometric:
            return _supervised_loss(config, batch, logits, match_mask)
        supervised = None
        if batch["disparity"] is not None:
            supervised = _supervised_loss(config, batch, logits, match_mask)
        if batch.get("left_right_mask") is None:  # no mask: the supervised term alone
            return supervised, {"supervised": supervised.detach(), "photometric": math.nan}
        disparity = expected_disparity(logits, match_mask, radius=config.photometric_radius)
        term = photometric_loss(
            batch["left"],
            batch["right"],
            disparity,
            batch["left_right_mask"],
            alpha=config.photometric_alpha,
        )
        total = config.photometric_weight * term
        if supervised is not None:
            total = supervised + total
        values = {
            "supervised": math.nan if supervised is None else supervised.detach(),
            "photometric": term.detach(),
        }
        return total, values

    return loss_fn


def _supervised_loss(config: CRFTrainingConfig, batch: dict[str, Any], logits, match_mask):
    """CE / PL / tolerance (+ entropy) on the pair's labelled pixels: the non-occluded ones
    unless ``config.supervise_occluded``."""
    mask = batch["valid_mask"]
    if not config.supervise_occluded and batch.get("nonoccluded_mask") is not None:
        mask = mask & batch["nonoccluded_mask"]  # the paper excludes occluded pixels
    return disparity_distribution_loss_from_logits(
        logits,
        batch["disparity"],
        mask,
        kind=config.loss,
        entropy_weight=config.entropy_weight,
        match_mask=match_mask,
    )


def evaluate_stereo_crf(model: nn.Module, dataset, *, max_pairs: int | None = None):
    """Mean over pairs of ``bad1`` and ``bad3`` (percent) of the CRF's argmax, whole images."""
    from crfstereo.evaluation import validate_model

    def predict(network, left, right):
        logits, mask = network(left, right)
        return argmax_disparity(logits, mask)

    mean = validate_model(model, predict, dataset, max_pairs=max_pairs)
    return {"bad3": mean.bad3, "bad1": mean.bad1}


def train_stereo_crf(
    config: CRFTrainingConfig,
    train_dataset,
    *,
    val_dataset=None,
    resume: bool = False,
    progress: bool = True,
    max_val_pairs: int | None = None,
    evaluate_fn=None,
) -> tuple[StereoCRFNet, list[TrainResult]]:
    """Run stage 1 (CRF only) then stage 2 (joint); returns the model and each stage's result.

    A resumed call (``resume=True``) continues the stage that was interrupted; a finished stage
    is not trained again (its checkpoint is loaded). ``evaluate_fn(model, val_dataset) ->
    {metric: value}`` replaces the default validation (:func:`evaluate_stereo_crf`: mean
    ``bad1``/``bad3`` over ``val_dataset``), e.g. to log each validation set apart.
    """
    from crfstereo.cost import load_mccnn

    model = StereoCRFNet(load_mccnn(config.weights), config.crf, config.num_labels)
    output = Path(config.loop.output_dir)
    loss_fn = _loss_fn(config)
    evaluate = evaluate_fn
    if val_dataset is not None and evaluate is None:

        def evaluate(network, data):
            return evaluate_stereo_crf(network, data, max_pairs=max_val_pairs)

    results = []
    stages = [("crf", config.crf_epochs, False), ("joint", config.joint_epochs, True)]
    for name, epochs, joint in stages:
        if epochs == 0:
            continue
        for parameter in model.network.parameters():
            parameter.requires_grad_(joint)
        groups = _crf_parameter_groups(model.crf, config)
        loop = replace(config.loop, epochs=epochs, output_dir=str(output / name))
        if joint:
            for group in groups:
                group["lr"] *= config.joint_crf_rate_scale
            groups.append(
                {"params": list(model.network.parameters()), "lr": config.cnn_learning_rate}
            )
            loop = replace(loop, optimizer=config.joint_optimizer or loop.optimizer)
        result = train(
            model,
            loss_fn,
            train_dataset,
            config=loop,
            val_dataset=val_dataset,
            evaluate_fn=evaluate,
            resume=resume,
            progress=progress,
            parameter_groups=groups,
            metadata={"crf_training_config": _config_dict(config)},
        )
        model = result.model
        results.append(result)
    return model, results


def _crf_parameter_groups(crf: nn.Module, config: CRFTrainingConfig) -> list[dict[str, Any]]:
    rates = dict(config.crf_learning_rates or {})
    names = {name.split(".", 1)[0] for name, _ in crf.named_parameters()}
    unknown = sorted(set(rates) - names)
    if unknown:
        raise InputError(f"expected crf_learning_rates keys among {sorted(names)}, got {unknown}")
    groups: dict[float, list[nn.Parameter]] = {}
    for name, parameter in crf.named_parameters():
        rate = rates.get(name.split(".", 1)[0], config.crf_learning_rate)
        groups.setdefault(rate, []).append(parameter)
    return [{"params": params, "lr": rate} for rate, params in groups.items()]


def _config_dict(config: CRFTrainingConfig) -> dict[str, Any]:
    values = asdict(config)
    return json.loads(json.dumps(values))


def save_stereo_crf(path: str | Path, model: StereoCRFNet, *, origin: str = "") -> Path:
    """Write the fine-tuned MC-CNN and the CRF to one safetensors file (with both configs)."""
    path = Path(path)
    tensors = {
        f"network.{key}": value.detach().cpu().contiguous()
        for key, value in model.network.state_dict().items()
    }
    tensors.update(
        {
            f"crf.{key}": value.detach().cpu().contiguous()
            for key, value in model.crf.state_dict().items()
        }
    )
    metadata = {
        "format": FORMAT,
        "mccnn_config": json.dumps(asdict(model.network.config)),
        "crf_config": json.dumps(model.crf.config.to_dict()),
        "num_labels": str(model.num_labels),
        "origin": origin,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    save_file(tensors, str(temporary), metadata=metadata)
    temporary.replace(path)
    return path


def load_stereo_crf(path: str | Path) -> StereoCRFNet:
    """Inverse of :func:`save_stereo_crf`."""
    from safetensors import safe_open

    from crfstereo.cost import MCCNNConfig, MCCNNFast

    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
        tensors = load_file(str(path))
    except Exception as error:  # safetensors raises several types for a bad file
        raise InputError(
            f"cannot read '{path}' as a crfstereo MC-CNN + CRF file: {error}"
        ) from error
    if metadata.get("format") != FORMAT:
        raise InputError(
            f"'{path}' is not an MC-CNN + CRF file (format {metadata.get('format')!r}, expected "
            f"{FORMAT!r}); MC-CNN-only weights go to --weights of the wta/sgm pipelines"
        )
    network = MCCNNFast(MCCNNConfig(**json.loads(metadata["mccnn_config"])))
    crf_config = MeanFieldConfig(**json.loads(metadata["crf_config"]))
    model = StereoCRFNet(network, crf_config, int(metadata["num_labels"]))
    model.network.load_state_dict(
        {k[len("network.") :]: v for k, v in tensors.items() if k.startswith("network.")}
    )
    model.crf.load_state_dict(
        {k[len("crf.") :]: v for k, v in tensors.items() if k.startswith("crf.")}
    )
    return model
