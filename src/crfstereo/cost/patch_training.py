"""MC-CNN fast patch training (Zbontar & LeCun 2016, DESIGN.md section 4).

For a left pixel ``p`` with known, non-occluded disparity ``d``, the left patch around ``p`` is
paired with a *positive* right patch around ``p - d + o_pos`` and a *negative* one around
``p - d + o_neg``; the network's descriptors (valid convolutions: a 9x9 patch gives one
descriptor) are compared by cosine similarity and the hinge loss
``max(0, s_neg - s_pos + margin)`` (margin 0.2) is minimised by SGD with momentum.

Offsets and augmentation come from presets per dataset kind:

- ``"kitti"``: ``o_pos ~ U(-1, 1)``, ``|o_neg| ~ U(4, 10)``; rotation +-7 deg, horizontal scale
  ``[0.9, 1]``, shear +-0.1, brightness +-0.7, contrast ``x[1/1.3, 1.3]``, right-patch extra
  brightness +-0.3 (the options stored in the original KITTI 2012 fast network);
- ``"middlebury"``: ``o_pos ~ U(-0.5, 0.5)``, ``|o_neg| ~ U(1.5, 6)``, no augmentation.

Patches are read with bilinear sampling from each pair's normalised grey images
(:func:`~crfstereo.cost.mccnn.normalize_grey`), so sub-pixel offsets and the affine augmentation
need no rounding. Sampling is deterministic: step ``k`` draws its batch from a generator seeded
with ``(seed, k)``, so a resumed run (``resume=True``) continues exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.nn import functional as F

from crfstereo.cost.mccnn import MCCNNConfig, MCCNNFast, normalize_grey
from crfstereo.cost.weights import save_mccnn
from crfstereo.errors import InputError

__all__ = [
    "AUGMENTATION_PRESETS",
    "OFFSET_PRESETS",
    "PatchBatch",
    "PatchTrainingConfig",
    "hinge_loss",
    "prepare_pairs",
    "sample_patch_batch",
    "train_mccnn",
]

# (positive |offset| bound, negative |offset| low, high) per dataset kind.
OFFSET_PRESETS: dict[str, tuple[float, float, float]] = {
    "kitti": (1.0, 4.0, 10.0),
    "middlebury": (0.5, 1.5, 6.0),
}
# rotate (deg), hscale (min), hshear, brightness, contrast, right-patch brightness.
AUGMENTATION_PRESETS: dict[str, dict[str, float]] = {
    "kitti": {
        "rotate": 7.0,
        "hscale": 0.9,
        "hshear": 0.1,
        "brightness": 0.7,
        "contrast": 1.3,
        "d_brightness": 0.3,
    },
    "middlebury": {
        "rotate": 0.0,
        "hscale": 1.0,
        "hshear": 0.0,
        "brightness": 0.0,
        "contrast": 1.0,
        "d_brightness": 0.0,
    },
}


@dataclass(frozen=True)
class PatchTrainingConfig:
    """Patch training of the fast network; saved in every checkpoint.

    Args:
        network: architecture of the trained network.
        dataset_kind: ``"kitti"`` or ``"middlebury"``: offset and augmentation presets.
        augment: apply the dataset kind's augmentation.
        margin: hinge margin ``m``.
        learning_rate, momentum: SGD (0.002, 0.9 as the original).
        batch_pairs: positive/negative pairs per step (64: a batch of 128 as the original).
        epochs: passes (14); ``steps_per_epoch`` steps each.
        steps_per_epoch: optimiser steps per epoch (the original epoch is every GT pixel once;
            here it is a budget).
        lr_drop_epoch: 0-based epoch from which the learning rate is divided by 10 (11: the
            original's "from epoch 12").
        seed: sampling seed and initial weights.
        checkpoint_every: steps between atomic checkpoints (and one at each epoch end).
    """

    network: MCCNNConfig = dataclasses.field(default_factory=MCCNNConfig)
    dataset_kind: str = "kitti"
    augment: bool = True
    margin: float = 0.2
    learning_rate: float = 0.002
    momentum: float = 0.9
    batch_pairs: int = 64
    epochs: int = 14
    steps_per_epoch: int = 1000
    lr_drop_epoch: int = 11
    seed: int = 0
    checkpoint_every: int = 500

    def __post_init__(self) -> None:
        if self.dataset_kind not in OFFSET_PRESETS:
            raise InputError(
                f"expected dataset_kind one of {sorted(OFFSET_PRESETS)}, got "
                f"{self.dataset_kind!r}; fix the dataset kind"
            )
        for name in ("batch_pairs", "epochs", "steps_per_epoch", "checkpoint_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise InputError(f"expected a positive integer {name}, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["network"] = self.network.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PatchTrainingConfig:
        values = dict(values)
        values["network"] = MCCNNConfig.from_dict(values["network"])
        return cls(**values)


@dataclass
class _Pair:
    left: torch.Tensor  # (1, 1, H, W) normalised grey
    right: torch.Tensor  # (1, 1, H, W)
    pixels: torch.Tensor  # (N, 3) rows (y, x, d) with known, visible, in-image matches
    name: str


@dataclass
class PatchBatch:
    """One training batch: (N, 1, P, P) left, positive-right and negative-right patches."""

    left: torch.Tensor
    positive: torch.Tensor
    negative: torch.Tensor


def prepare_pairs(datasets: Sequence[Any], *, patch_size: int) -> list[_Pair]:
    """Normalised grey images and candidate pixels of every pair with ground truth.

    Args:
        datasets: map-style datasets (or lists) of :class:`~crfstereo.data.StereoSample`; pairs
            without ground truth are skipped. Non-occluded pixels are used where the reader gives
            ``nonoccluded_mask``, else every valid pixel.
        patch_size: side of the training patch (border pixels are excluded).

    Raises:
        InputError: no pair with ground truth.
    """
    pairs = []
    half = patch_size // 2
    for dataset in datasets:
        for index in range(len(dataset)):
            sample = dataset[index]
            if sample.disparity is None:
                continue
            mask = sample.valid_mask[0]
            if sample.nonoccluded_mask is not None:
                mask = mask & sample.nonoccluded_mask[0]
            disparity = sample.disparity[0]
            H, W = disparity.shape
            ys, xs = torch.nonzero(mask, as_tuple=True)
            ds = disparity[ys, xs]
            # Keep pixels whose left and right patches (with the largest offset) stay inside.
            inside = (
                (ys >= half)
                & (ys < H - half)
                & (xs >= half)
                & (xs < W - half)
                & (xs - ds - 10 >= half)
                & (xs - ds + 10 < W - half)
            )
            if not inside.any():
                continue
            pixels = torch.stack([ys[inside].float(), xs[inside].float(), ds[inside]], dim=1)
            pairs.append(
                _Pair(
                    normalize_grey(sample.left[None]),
                    normalize_grey(sample.right[None]),
                    pixels,
                    sample.name,
                )
            )
    if not pairs:
        raise InputError(
            "expected at least one training pair with ground-truth disparity, got none; fix by "
            "passing datasets with ground truth (KITTI, Middlebury, FlyingThings3D, synthetic)"
        )
    return pairs


def _patch_grids(
    centres: torch.Tensor,
    size: int,
    height: int,
    width: int,
    *,
    angle: torch.Tensor,
    hscale: torch.Tensor,
    shear: torch.Tensor,
) -> torch.Tensor:
    """Sampling grids (N, P, P, 2) in grid_sample's [-1, 1] coordinates around (x, y) centres."""
    half = size // 2
    offsets = torch.arange(size, dtype=torch.float32) - half
    v, u = torch.meshgrid(offsets, offsets, indexing="ij")  # (P, P) row and column offsets
    cos, sin = torch.cos(angle)[:, None, None], torch.sin(angle)[:, None, None]
    u_scaled = (u[None] + shear[:, None, None] * v[None]) * hscale[:, None, None]
    x = centres[:, 0, None, None] + cos * u_scaled - sin * v[None]
    y = centres[:, 1, None, None] + sin * u_scaled + cos * v[None]
    grid_x = (2 * x + 1) / width - 1  # align_corners=False pixel centres
    grid_y = (2 * y + 1) / height - 1
    return torch.stack([grid_x, grid_y], dim=-1)


def sample_patch_batch(
    pairs: Sequence[_Pair], config: PatchTrainingConfig, generator: torch.Generator
) -> PatchBatch:
    """Draw ``config.batch_pairs`` (left, positive, negative) patch triples."""
    count = config.batch_pairs
    size = config.network.patch_size
    positive_bound, negative_low, negative_high = OFFSET_PRESETS[config.dataset_kind]
    aug = AUGMENTATION_PRESETS[config.dataset_kind] if config.augment else None

    def uniform(low: float, high: float) -> torch.Tensor:
        return low + (high - low) * torch.rand(count, generator=generator)

    pair_index = torch.randint(len(pairs), (count,), generator=generator)
    angle = hscale = shear = brightness = contrast = right_brightness = None
    if aug is not None:
        angle = uniform(-aug["rotate"], aug["rotate"]) * math.pi / 180
        hscale = uniform(aug["hscale"], 1.0)
        shear = uniform(-aug["hshear"], aug["hshear"])
        brightness = uniform(-aug["brightness"], aug["brightness"])
        contrast = torch.exp(uniform(-math.log(aug["contrast"]), math.log(aug["contrast"])))
        right_brightness = brightness + uniform(-aug["d_brightness"], aug["d_brightness"])
    else:
        angle, shear = torch.zeros(count), torch.zeros(count)
        hscale = torch.ones(count)
    positive_offset = uniform(-positive_bound, positive_bound)
    sign = torch.where(torch.rand(count, generator=generator) < 0.5, -1.0, 1.0)
    negative_offset = sign * uniform(negative_low, negative_high)

    lefts, positives, negatives = [], [], []
    for index in range(count):
        pair = pairs[int(pair_index[index])]
        row = int(torch.randint(pair.pixels.shape[0], (1,), generator=generator))
        y, x, d = pair.pixels[row]
        _, _, H, W = pair.left.shape
        centres = torch.stack(
            [
                torch.stack([x, y]),
                torch.stack([x - d + positive_offset[index], y]),
                torch.stack([x - d + negative_offset[index], y]),
            ]
        )  # (3, 2) left, positive, negative (x, y)
        transform = {
            "angle": angle[index].expand(3),
            "hscale": hscale[index].expand(3),
            "shear": shear[index].expand(3),
        }
        grids = _patch_grids(centres, size, H, W, **transform)
        left = F.grid_sample(pair.left, grids[:1], align_corners=False)
        right = F.grid_sample(pair.right.expand(2, -1, -1, -1), grids[1:], align_corners=False)
        if aug is not None:
            left = left * contrast[index] + brightness[index]
            right = right * contrast[index] + right_brightness[index]
        lefts.append(left)
        positives.append(right[:1])
        negatives.append(right[1:])
    return PatchBatch(torch.cat(lefts), torch.cat(positives), torch.cat(negatives))


def hinge_loss(
    left: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, *, margin: float = 0.2
) -> torch.Tensor:
    """Mean of ``max(0, <l, n> - <l, p> + margin)`` over (N, F, ...) unit descriptors."""
    positive_similarity = (left * positive).sum(dim=1)
    negative_similarity = (left * negative).sum(dim=1)
    return torch.clamp(negative_similarity - positive_similarity + margin, min=0).mean()


def _learning_rate(config: PatchTrainingConfig, epoch: int) -> float:
    return config.learning_rate / (10 if epoch >= config.lr_drop_epoch else 1)


def train_mccnn(
    datasets: Sequence[Any],
    *,
    config: PatchTrainingConfig | None = None,
    output: str | Path = "mccnn-trained.safetensors",
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    device: str | torch.device = "cpu",
    origin: dict[str, Any] | None = None,
    max_steps: int | None = None,
    initial_weights: str | Path | None = None,
) -> tuple[MCCNNFast, str]:
    """Train an MC-CNN fast network on patches of ``datasets``; write it as safetensors.

    Args:
        datasets: datasets (or lists) of :class:`~crfstereo.data.StereoSample` with ground truth;
            any mix of readers.
        config: :class:`PatchTrainingConfig` (default: the KITTI recipe).
        output: the trained network, in the format of :func:`~crfstereo.cost.save_mccnn`
            (ready for the registry: its sha256 is returned).
        checkpoint_dir: folder of ``checkpoint.pt`` (atomic, every ``checkpoint_every`` steps and
            at each epoch end); default: beside ``output``.
        resume: continue from ``checkpoint_dir/checkpoint.pt`` (its config wins).
        progress: tqdm progress bar.
        device: training device.
        origin: extra provenance stored in the file's metadata.
        max_steps: stop after this many steps in total (a checkpoint is written), for tests
            and time-boxed runs.
        initial_weights: fine-tune this network (a registered name or a path, e.g.
            ``"mccnn-fast-kitti2012"``) instead of starting from random weights; its
            architecture replaces ``config.network``. Ignored when resuming.

    Returns:
        ``(network, sha256)``.
    """
    from tqdm.auto import tqdm

    from crfstereo.training.checkpoint import load_checkpoint, save_checkpoint

    config = config or PatchTrainingConfig()
    output = Path(output)
    checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir else output.parent
    checkpoint_path = checkpoint_dir / f"{output.stem}.checkpoint.pt"
    start_step = 0
    torch.manual_seed(config.seed)
    start = None
    if initial_weights is not None:
        from crfstereo.cost.weights import load_mccnn

        start = load_mccnn(initial_weights)
        config = dataclasses.replace(config, network=start.config)
    network = MCCNNFast(config.network)
    if start is not None:
        network.load_state_dict(start.state_dict())
    optimizer = torch.optim.SGD(
        network.parameters(), lr=config.learning_rate, momentum=config.momentum
    )
    if resume and checkpoint_path.is_file():
        state = load_checkpoint(checkpoint_path)
        config = PatchTrainingConfig.from_dict(state["config"])
        network = MCCNNFast(config.network)
        optimizer = torch.optim.SGD(
            network.parameters(), lr=config.learning_rate, momentum=config.momentum
        )
        network.load_state_dict(state["network"])
        optimizer.load_state_dict(state["optimizer"])
        start_step = int(state["step"])
    network.to(device).train()
    pairs = prepare_pairs(datasets, patch_size=config.network.patch_size)
    total_steps = config.epochs * config.steps_per_epoch
    last_step = total_steps if max_steps is None else min(total_steps, max_steps)

    def checkpoint(step: int) -> None:
        save_checkpoint(
            checkpoint_path,
            {
                "config": config.to_dict(),
                "network": network.state_dict(),
                "optimizer": optimizer.state_dict(),
                "step": step,
            },
        )

    bar = tqdm(total=total_steps, initial=start_step, disable=not progress, desc="train-mccnn")
    running = None
    for step in range(start_step, last_step):
        epoch = step // config.steps_per_epoch
        for group in optimizer.param_groups:
            group["lr"] = _learning_rate(config, epoch)
        generator = torch.Generator().manual_seed(config.seed * 1_000_003 + step)
        batch = sample_patch_batch(pairs, config, generator)
        descriptors = network(
            torch.cat([batch.left, batch.positive, batch.negative]).to(device),
            padding=0,
            normalize_input=False,
        )  # (3N, F, 1, 1)
        left, positive, negative = descriptors.chunk(3)
        loss = hinge_loss(left, positive, negative, margin=config.margin)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        value = loss.item()
        running = value if running is None else 0.98 * running + 0.02 * value
        bar.update(1)
        bar.set_postfix(loss=f"{running:.4f}", epoch=epoch)
        done = step + 1
        if done % config.checkpoint_every == 0 or done % config.steps_per_epoch == 0:
            checkpoint(done)
    bar.close()
    checkpoint(last_step)
    network.eval()
    provenance = {
        "trained_with": "crfstereo.cost.patch_training.train_mccnn",
        "training_config": config.to_dict(),
        "steps": last_step,
        "initial_weights": None if initial_weights is None else str(initial_weights),
        "pairs": [pair.name for pair in pairs],
        **(origin or {}),
    }
    digest = save_mccnn(network.cpu(), output, origin=provenance)
    return network, digest
