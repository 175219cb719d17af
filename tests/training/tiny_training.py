"""A tiny model, data set and loss shared by the training tests (and the torchrun worker)."""

from __future__ import annotations

import torch
from torch import nn

from crfstereo.data.sample import StereoSample


class TinyStereoNet(nn.Module):
    """Two convolutions from the stacked pair to a disparity map; optional dropout uses the RNG."""

    def __init__(self, *, dropout: float = 0.0) -> None:
        super().__init__()
        self.features = nn.Conv2d(6, 4, 3, padding=1)
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Conv2d(4, 1, 3, padding=1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        hidden = torch.relu(self.features(torch.cat([left, right], dim=1)))
        return self.head(self.dropout(hidden))


def tiny_samples(count: int, *, height: int = 10, width: int = 12, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    samples = []
    for index in range(count):
        left = torch.rand(3, height, width, generator=generator)
        right = torch.rand(3, height, width, generator=generator)
        disparity = 4 * torch.rand(1, height, width, generator=generator)
        valid = torch.rand(1, height, width, generator=generator) > 0.2
        disparity = torch.where(valid, disparity, torch.zeros(()))
        samples.append(StereoSample(left, right, disparity, valid, f"tiny/{index}"))
    return samples


def tiny_loss(model, batch):
    prediction = model(batch["left"], batch["right"])
    valid = batch["valid_mask"]
    error = torch.where(valid, (prediction - batch["disparity"]).abs(), torch.zeros(()))
    # Mean over samples of each sample's masked mean, so DDP averaging equals a bigger batch.
    per_sample = error.sum((1, 2, 3)) / valid.sum((1, 2, 3)).clamp(min=1)
    loss = per_sample.mean()
    return loss, {"valid_pixels": valid.sum()}


def tiny_evaluate(model, samples):
    errors = []
    for sample in samples:
        prediction = model(sample.left[None], sample.right[None])[0]
        errors.append((prediction - sample.disparity).abs()[sample.valid_mask].mean())
    return {"epe": float(torch.stack(errors).mean())}
