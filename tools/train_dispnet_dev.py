"""Train DispNetCorr1D on synthetic pairs plus the dev training pairs of ../shared/data.

Training pairs (never the validation pairs of docs/results.md): ``--synthetic`` synthetic pairs
(seed 400, 320x640, disparities up to ``--synthetic-max-disparity``; generated once and kept in
memory, since generating one costs about 0.5 s) plus KITTI 2015, KITTI 2012 and FlyingThings3D
split "train". Validation, every epoch, on centre crops (``--val-crop``) of the KITTI 2015,
KITTI 2012 and FlyingThings3D "val" pairs and two synthetic pairs of another seed; the epoch
with the best validation bad3 is written as ``--output/dispnet.safetensors``.

    python tools/train_dispnet_dev.py --output runs/dispnet-train --width 0.5 --epochs 12
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from crfstereo.data import build_dataset
from crfstereo.dispnet import DispNetConfig
from crfstereo.dispnet.train import (
    DISPNET_TRAIN_CONFIG,
    load_dispnet,
    save_dispnet_weights,
    train_dispnet,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_crf_dev import DATA, _CentreCropped  # noqa: E402


class _InMemory(torch.utils.data.Dataset):
    def __init__(self, dataset) -> None:
        self.samples = [dataset[index] for index in range(len(dataset))]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index):
        return self.samples[index]


def _real(split: str) -> list:
    return [
        build_dataset("kitti2015", DATA / "kitti2015", split=split),
        build_dataset("kitti2012", DATA / "kitti2012", split=split),
        build_dataset("flyingthings3d", DATA / "flyingthings3d", split=split),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default="runs/dispnet-train")
    parser.add_argument("--width", type=float, default=0.5, help="channel multiplier")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--synthetic", type=int, default=600)
    parser.add_argument("--synthetic-max-disparity", type=int, default=128)
    parser.add_argument("--crop", type=int, nargs=2, default=(256, 512))
    parser.add_argument("--val-crop", type=int, nargs=2, default=(320, 640))
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--initial", help="start from these weights (checkpoint or safetensors)")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    synthetic = _InMemory(
        build_dataset(
            "synthetic",
            None,
            num_samples=args.synthetic,
            height=320,
            width=640,
            max_disparity=args.synthetic_max_disparity,
            seed=400,
        )
    )
    print(f"{len(synthetic)} synthetic pairs in {time.perf_counter() - start:.0f} s", flush=True)
    val = _CentreCropped(
        torch.utils.data.ConcatDataset(
            _real("val")
            + [
                build_dataset(
                    "synthetic",
                    None,
                    num_samples=2,
                    height=320,
                    width=640,
                    max_disparity=args.synthetic_max_disparity,
                    seed=500,
                )
            ]
        ),
        *args.val_crop,
    )
    from dataclasses import replace

    config = replace(
        DISPNET_TRAIN_CONFIG,
        epochs=args.epochs,
        batch_size=args.batch_size,
        crop=tuple(args.crop),
        learning_rate=args.lr,
        output_dir=args.output,
        checkpoint_every=100,
    )
    result = train_dispnet(
        config,
        train_datasets=[synthetic, *_real("train")],
        val_datasets=val,
        model_config=DispNetConfig(width_multiplier=args.width),
        initial_weights=args.initial,
        resume=args.resume,
    )
    finish_run(result, Path(args.output), "tools/train_dispnet_dev.py", start)


def finish_run(result, output: Path, script: str, start: float) -> None:
    """Write the best epoch (else the last) as ``output/dispnet.safetensors`` and print the
    run's summary: command, steps, best epoch and bad3, last validation, wall time."""
    best = output / ("best.pt" if (output / "best.pt").is_file() else "last.pt")
    path = save_dispnet_weights(load_dispnet(best), output / "dispnet.safetensors")
    summary = {
        "command": f"python {script} " + " ".join(sys.argv[1:]),
        "steps": result.global_step,
        "best_epoch": result.best_epoch,
        "best_bad3": result.best_metric,
        "last_validation": result.validation,
        "wall_s": time.perf_counter() - start,
        "model": str(path),
    }
    print(json.dumps(summary, indent=2, default=str))


if __name__ == "__main__":
    main()
