"""Run by test_distributed.py under ``torchrun --nproc_per_node=2``.

In one launch (one process group, started by :func:`init_distributed` from the torchrun
variables): an uninterrupted run in ``<output>/full``, a run stopped after 5 steps in
``<output>/stopped``, and its resumption. Each rank saves its final parameters and log to
``<output>/<phase>_rank<r>.pt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tiny_training import TinyStereoNet, tiny_loss, tiny_samples

from crfstereo.training import TrainConfig, cleanup_distributed, init_distributed, train


def _config(output_dir: Path, max_steps: int | None) -> TrainConfig:
    return TrainConfig(
        epochs=2,
        batch_size=2,
        crop=(8, 8),
        learning_rate=0.01,
        optimizer="adam",
        seed=5,
        checkpoint_every=3,
        log_every=1,
        output_dir=str(output_dir),
        device="cpu",
        max_steps=max_steps,
    )


def main() -> None:
    output = Path(sys.argv[1])
    context = init_distributed(device="cpu")
    assert context.world_size == 2 and context.backend == "gloo", context
    phases = [
        ("full", "full", None, False),
        ("stopped", "stopped", 5, False),
        ("resumed", "stopped", None, True),
    ]
    for phase, folder, max_steps, resume in phases:
        torch.manual_seed(context.rank + 100)
        model = TinyStereoNet()  # different initial weights per rank: DDP must broadcast rank 0's
        result = train(
            model,
            tiny_loss,
            tiny_samples(16),
            config=_config(output / folder, max_steps),
            resume=resume,
            progress=False,
        )
        torch.save(
            {"model": result.model.state_dict(), "log": result.log},
            output / f"{phase}_rank{context.rank}.pt",
        )
    cleanup_distributed(context)


if __name__ == "__main__":
    main()
