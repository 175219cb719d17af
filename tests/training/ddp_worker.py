"""Run by test_distributed.py under ``torchrun``: trains the tiny model and saves each rank's
parameters to ``<output>/rank<r>.pt``."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
from tiny_training import TinyStereoNet, tiny_loss, tiny_samples

from crfstereo.training import TrainConfig, train


def main() -> None:
    output, batch_size, max_steps, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    config = TrainConfig(
        epochs=2,
        batch_size=batch_size,
        crop=(8, 8),
        learning_rate=0.01,
        optimizer="adam",
        seed=5,
        checkpoint_every=3,
        log_every=1,
        output_dir=output,
        device="cpu",
        max_steps=None if max_steps == "none" else int(max_steps),
    )
    torch.manual_seed(int(os.environ.get("RANK", "0")) + 100)
    model = TinyStereoNet()  # different initial weights per rank: DDP must broadcast rank 0's
    result = train(
        model, tiny_loss, tiny_samples(16), config=config, resume=resume == "resume", progress=False
    )
    rank = int(os.environ.get("RANK", "0"))
    torch.save(
        {"model": result.model.state_dict(), "log": result.log}, Path(output) / f"rank{rank}.pt"
    )


if __name__ == "__main__":
    main()
