"""The long DispNetCorr1D run on streamed synthetic scenes, pseudo-labelled and dev training pairs.

Each training item is drawn by :class:`crfstereo.data.MixtureDataset` (deterministic in its
index, so the loop's exact resume holds) from the parts of ``tools/train_crf_scale.py``:

- streamed synthetic pairs (``--synthetic-weight``, half ``objects`` and half ``road`` layout,
  two seed streams, nothing pre-generated, textures procedural and photographic, two cameras'
  exposure, gamma, noise and blur), rendered at ``--synthetic-size`` (the crop by default: a
  scene costs 0.2-0.6 s to render alone, 2-3 s while two runs share the 2 cores, so they are
  rendered no larger than needed and scaled up only),
- pseudo-labelled real pairs (``--pseudo ROOT``, the output of ``crfstereo pseudo-label``),
- the dev training pairs with ground truth (KITTI 2015 / 2012 and FlyingThings3D split
  ``train``); never a validation pair.

Every item is then augmented (:class:`crfstereo.data.AugmentedStereo`: a random window of the
crop's size over a common scale ``U(0.8, 1.2)``, raised where the image is too small; colour
changes shared by both views plus a small part of each view's own). The loss is the
multi-scale L1 loss with a coarse-to-fine schedule over the run
(:func:`crfstereo.dispnet.coarse_to_fine_schedule`), or with ``--schedule fine`` the final
weights throughout (:data:`crfstereo.dispnet.DEFAULT_LOSS_WEIGHTS`, for fine-tuning a trained
network given by ``--initial``); Adam, learning rate ``--lr``, halved at 60 % and 80 % of the
steps.

Validation every epoch (``--epoch-steps`` steps) on centre crops (``--val-crop``) of each dev
validation set (KITTI 2015, KITTI 2012, FlyingThings3D, Middlebury 2005 Dolls) and on the fixed
synthetic set of ``train_crf_scale.py`` (its own seeds): per-set ``bad1``/``bad3``/``epe``
columns in ``OUT/log.csv`` and their means over the real sets as ``bad1``/``bad3``/``epe``
(``best.pt`` keeps the lowest mean ``bad3``). Rerunning the same command resumes from
``OUT/checkpoint.pt``; at the end ``OUT/dispnet.safetensors`` holds the best epoch.

    python tools/train_dispnet_scale.py --output ~/crfstereo-runs/dispnet-scale \\
        --width 0.5 --pseudo ~/crfstereo-runs/pseudo/kitti \\
        --pseudo ~/crfstereo-runs/pseudo/other \\
        --photo-root ../shared/data/unlabeled/kitti/left \\
        --photo-root ../shared/data/unlabeled/other/left --threads 1
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_crf_scale import REAL_SETS, _validation_sets, training_parts  # noqa: E402
from train_dispnet_dev import finish_run  # noqa: E402

from crfstereo.data import AugmentedStereo, MixtureDataset  # noqa: E402
from crfstereo.dispnet import (  # noqa: E402
    DISPNET_TRAIN_CONFIG,
    DispNetConfig,
    coarse_to_fine_schedule,
    evaluate_dispnet,
    train_dispnet,
)


def evaluate_sets(model, sets) -> dict[str, float]:
    """Per-set ``bad1``/``bad3``/``epe`` (whole crops, no post-processing) and their means over
    the real sets."""
    metrics: dict[str, float] = {}
    for name, dataset in sets.items():
        scores = evaluate_dispnet(model, dataset)
        for key in ("bad1", "bad3", "epe"):
            metrics[f"{name}_{key}"] = scores[key]
    for key in ("bad1", "bad3", "epe"):  # the loop monitors "bad3" (DISPNET_TRAIN_CONFIG)
        metrics[key] = sum(metrics[f"{name}_{key}"] for name in REAL_SETS) / len(REAL_SETS)
    return metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", required=True)
    parser.add_argument("--width", type=float, default=0.5, help="channel multiplier")
    parser.add_argument("--initial", help="start from these weights (checkpoint or safetensors)")
    parser.add_argument("--pseudo", action="append", default=[], help="pseudo-label folder(s)")
    parser.add_argument("--synthetic-weight", type=float, default=0.5)
    parser.add_argument("--pseudo-weight", type=float, default=0.3)
    parser.add_argument("--dev-weight", type=float, default=0.2)
    parser.add_argument("--synthetic-disparity", type=int, default=160)
    parser.add_argument("--synthetic-size", type=int, nargs=2, default=(256, 512))
    parser.add_argument("--textures", choices=("procedural", "photo", "mixed"), default="mixed")
    parser.add_argument("--photo-root", action="append", help="photo folder(s) for textures")
    parser.add_argument("--view-differences", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--max-blur-sigma", type=float, default=0.8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--synthetic-seed", type=int, default=2000)
    parser.add_argument("--val-seed", type=int, default=900)
    parser.add_argument("--val-synthetic", type=int, default=8)
    parser.add_argument("--epoch-steps", type=int, default=250)
    parser.add_argument("--epochs", type=int, default=80)
    parser.add_argument("--crop", type=int, nargs=2, default=(256, 512))
    parser.add_argument("--val-crop", type=int, nargs=2, default=(256, 512))
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument(
        "--schedule",
        choices=("coarse-to-fine", "fine"),
        default="coarse-to-fine",
        help="loss weights: moved from coarse to fine over the run, or the final (fine) "
        "weights throughout, for fine-tuning a trained network with --initial",
    )
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    output = Path(args.output).expanduser()
    total_steps = args.epochs * args.epoch_steps
    # the synthetic streams at --synthetic-size; the validation set at --val-crop, as in the
    # CRF run (the same seeds, so the same scenes)
    parts, weights = training_parts(args, tuple(args.synthetic_size))
    mixture = MixtureDataset(parts, weights, length=args.epoch_steps * args.batch_size,
                             seed=args.seed)  # fmt: skip
    train_data = AugmentedStereo(mixture, crop=tuple(args.crop), seed=args.seed)
    val_sets = _validation_sets(args)
    config = replace(
        DISPNET_TRAIN_CONFIG,
        epochs=args.epochs,
        batch_size=args.batch_size,
        crop=tuple(args.crop),
        learning_rate=args.lr,
        lr_milestones=(int(0.6 * total_steps), int(0.8 * total_steps)),
        lr_gamma=0.5,
        seed=args.seed,
        checkpoint_every=50,
        log_every=1,
        output_dir=str(output),
    )
    print(f"parts: {[len(part) for part in parts]}, weights {weights}", flush=True)
    result = train_dispnet(
        config,
        train_datasets=train_data,
        val_datasets=val_sets,
        model_config=None if args.initial else DispNetConfig(width_multiplier=args.width),
        loss_schedule=(
            coarse_to_fine_schedule(total_steps) if args.schedule == "coarse-to-fine" else None
        ),
        initial_weights=args.initial,
        resume=(output / "checkpoint.pt").is_file(),
        evaluate_fn=evaluate_sets,
    )
    finish_run(result, output, "tools/train_dispnet_scale.py", start)


if __name__ == "__main__":
    main()
