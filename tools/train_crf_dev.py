"""Train the CRF (MC-CNN frozen) on the dev training pairs of ../shared/data plus synthetic pairs.

Training pairs (never the validation pairs of docs/results.md): KITTI 2015 and 2012 split
"train", FlyingThings3D split "train", with ``--middlebury`` the Middlebury 2003/2005 training
scenes of ``splits/``, each visited ``--repeat-real`` times per epoch, and ``--synthetic``
synthetic pairs (seed 200). Validation,
every epoch, on centre crops (``--val-crop``) of the KITTI 2015, KITTI 2012 and FlyingThings3D
"val" pairs and two synthetic pairs of another seed; ``best.pt`` keeps the best validation bad3.
MC-CNN is ``mccnn-fast-kitti2012`` for every pair, D = 228. Starts from the calibrated CRF
(``crf-default.json``) with a label-difference (Toeplitz) compatibility, which is the paper's
banded initialisation exactly, so step 0 is the calibrated CRF.

    python tools/train_crf_dev.py --output runs/crf-train --epochs 12 --threads 1
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import torch

from crfstereo.data import build_dataset
from crfstereo.data.transforms import center_crop
from crfstereo.pipeline import load_crf_config
from crfstereo.training import TrainConfig
from crfstereo.training.crf import CRFTrainingConfig, save_stereo_crf, train_stereo_crf

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)
LABELS = 228


class _CentreCropped(torch.utils.data.Dataset):
    def __init__(self, dataset, height: int, width: int) -> None:
        self.dataset, self.height, self.width = dataset, height, width

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index):
        sample = self.dataset[index]
        height = min(self.height, sample.left.shape[1])
        width = min(self.width, sample.left.shape[2])
        return center_crop(sample, height, width)


SPLITS = Path(__file__).resolve().parents[1] / "splits"


def _real(split: str) -> list:
    return [
        build_dataset("kitti2015", DATA / "kitti2015", split=split),
        build_dataset("kitti2012", DATA / "kitti2012", split=split),
        build_dataset("flyingthings3d", DATA / "flyingthings3d", split=split),
    ]


def _middlebury_train() -> list:
    """The Middlebury training scenes of ``splits/`` (teddy; Art, Books), never the val ones."""
    return [
        build_dataset(
            "middlebury2003",
            DATA / "middlebury2003-quarter",
            split=SPLITS / "middlebury2003-train.txt",
        ),
        build_dataset(
            "middlebury2005",
            DATA / "middlebury2005-third",
            split=SPLITS / "middlebury2005-train.txt",
        ),
    ]


def _synthetic(count: int, seed: int):
    return build_dataset(
        "synthetic", None, num_samples=count, height=256, width=512, max_disparity=160, seed=seed
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default="runs/crf-train")
    parser.add_argument("--epochs", type=int, default=12, help="stage 1 (CRF only) epochs")
    parser.add_argument("--joint-epochs", type=int, default=0, help="stage 2 (joint) epochs")
    parser.add_argument("--cnn-lr", type=float, default=1e-4, help="MC-CNN rate in stage 2")
    parser.add_argument("--synthetic", type=int, default=21, help="synthetic training pairs")
    parser.add_argument(
        "--middlebury", action="store_true", help="add the Middlebury training scenes of splits/"
    )
    parser.add_argument(
        "--repeat-real",
        type=int,
        default=1,
        help="visits of each real training pair per epoch (each visit draws its own crop)",
    )
    parser.add_argument("--crop", type=int, nargs=2, default=(160, 320), help="train crop H W")
    parser.add_argument("--val-crop", type=int, nargs=2, default=(256, 512), help="val crop H W")
    parser.add_argument("--compatibility", choices=("toeplitz", "full"), default="toeplitz")
    parser.add_argument("--max-offset", type=int, default=8, help="Toeplitz band half-width")
    parser.add_argument("--loss", choices=("pl", "ce", "tolerance"), default="pl")
    parser.add_argument("--lr", type=float, default=0.01, help="compatibility learning rate")
    parser.add_argument("--weight-lr", type=float, default=0.2, help="kernel weights' rate")
    parser.add_argument("--scale-lr", type=float, default=0.05, help="unary scale's rate")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.repeat_real < 1 or args.synthetic < 0:
        parser.error("expected --repeat-real >= 1 and --synthetic >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    real = _real("train") + (_middlebury_train() if args.middlebury else [])
    train_data = torch.utils.data.ConcatDataset(
        real * args.repeat_real + ([_synthetic(args.synthetic, seed=200)] if args.synthetic else [])
    )
    val_data = _CentreCropped(
        torch.utils.data.ConcatDataset(_real("val") + [_synthetic(2, seed=300)]), *args.val_crop
    )
    crf = replace(
        load_crf_config(None), compatibility=args.compatibility, max_offset=args.max_offset
    )
    config = CRFTrainingConfig(
        weights="mccnn-fast-kitti2012",
        num_labels=LABELS,
        crf=crf,
        loss=args.loss,
        crf_epochs=args.epochs,
        joint_epochs=args.joint_epochs,
        cnn_learning_rate=args.cnn_lr,
        crf_learning_rate=args.lr,
        crf_learning_rates={
            "appearance_weight": args.weight_lr,
            "smoothness_weight": args.weight_lr,
            "unary_scale": args.scale_lr,
        },
        loop=replace(
            CRFTrainingConfig().loop,
            crop=tuple(args.crop),
            batch_size=1,
            checkpoint_every=10,
            log_every=1,
            output_dir=args.output,
        ),
    )
    assert isinstance(config.loop, TrainConfig)
    print(f"train pairs: {len(train_data)}, val pairs: {len(val_data)}", flush=True)
    initial = None
    if not args.resume:
        from crfstereo.cost import load_mccnn
        from crfstereo.training.crf import StereoCRFNet, evaluate_stereo_crf

        with torch.no_grad():
            start = StereoCRFNet(load_mccnn(config.weights), config.crf, LABELS)
            initial = evaluate_stereo_crf(start, val_data)
        print(f"validation before training (calibrated CRF): {initial}", flush=True)
    model, results = train_stereo_crf(config, train_data, val_dataset=val_data, resume=args.resume)
    best = Path(args.output) / ("joint" if args.joint_epochs else "crf") / "best.pt"
    if best.is_file():  # ship the epoch with the best validation bad3, not the last
        model.load_state_dict(torch.load(best, map_location="cpu", weights_only=False)["model"])
    path = save_stereo_crf(Path(args.output) / "model.safetensors", model, origin="train_crf_dev")
    summary = {
        "command": "python tools/train_crf_dev.py " + " ".join(sys.argv[1:]),
        "initial_validation": initial,
        "steps": [result.global_step for result in results],
        "best": [(result.best_epoch, result.best_metric) for result in results],
        "last_validation": [result.validation for result in results],
        "model": str(path),
    }
    print(json.dumps(summary, indent=2, default=str))


if __name__ == "__main__":
    main()
