"""The long CRF-stage run on streamed synthetic scenes, pseudo-labelled and dev training pairs.

MC-CNN (``mccnn-fast-kitti2012``) is frozen; the CRF starts from the calibrated settings
(``crf-default.json``; ``--compatibility toeplitz`` swaps in the label-difference prior of
half-width 8, which is the paper's banded initialisation exactly, so step 0 is the calibrated
CRF with either prior). Each training item is drawn by :class:`crfstereo.data.MixtureDataset`
(deterministic in its index, so the loop's exact resume holds) from:

- streamed synthetic pairs (``--synthetic-weight``, half of it for the ``objects`` layout and
  half for the ``road`` layout; two seed streams, nothing pre-generated; ``--textures``
  procedural, photo or mixed, photographs from scikit-image and ``--photo-root`` folders; two
  cameras' exposure, gamma, noise and blur unless ``--no-view-differences``),
- pseudo-labelled real pairs (``--pseudo ROOT``, the output of ``crfstereo pseudo-label``,
  read with the ``folder`` reader; ``--pseudo-weight``),
- the dev training pairs with ground truth (KITTI 2015 / 2012 and FlyingThings3D split
  ``train``; ``--dev-weight``); never a validation pair.

``--photometric-weight W`` (default 0: the run is exactly the one without it) adds, on each
pseudo-labelled real pair, ``W`` times the self-supervised photometric loss
(:func:`crfstereo.losses.photometric_loss`: SSIM + L1, ``--photometric-alpha``, of the left view
rebuilt from the right by the CRF's expected disparity, ``--photometric-radius``) on the pixels
of its left-right mask ``ROOT/lr_mask/NAME.png`` (``crfstereo pseudo-label --lr-mask-tolerance
PX``), to the supervised loss on its labelled pixels; the CRF and, in the joint stage, MC-CNN
get its gradient. ``log.csv`` then has ``supervised`` and ``photometric`` columns (NaN on steps
whose pair has no mask: the synthetic and dev pairs).

Validation every epoch (``--epoch-steps`` steps) on 256x512 centre crops of each dev validation
set (KITTI 2015, KITTI 2012, FlyingThings3D, Middlebury 2005 Dolls) and on a fixed synthetic set
of its own seed (``--val-seed``): per-set ``bad1``/``bad3`` columns in ``log.csv``, and their
mean over the real sets as ``bad1``/``bad3`` (``best.pt`` keeps the lowest ``bad1``).
The validation of the starting CRF is written once to ``initial_validation.json``.
Rerunning the same command resumes from ``OUT/crf/checkpoint.pt`` (or, in the joint stage,
``--joint-epochs``: MC-CNN and the CRF end to end, MC-CNN at ``--cnn-lr``, from
``OUT/joint/checkpoint.pt``).

    python tools/train_crf_scale.py --output ~/crfstereo-runs/crf-scale-toeplitz \\
        --compatibility toeplitz --pseudo ~/crfstereo-runs/pseudo/kitti \\
        --photo-root ../shared/data/unlabeled/kitti/left \\
        --photo-root ../shared/data/unlabeled/other/left \\
        --threads 2
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_crf_dev import DATA, SPLITS, _CentreCropped, _real  # noqa: E402  (the dev tools' parts)

from crfstereo.crf import UNMATCHED  # noqa: E402
from crfstereo.data import MixtureDataset, build_dataset  # noqa: E402
from crfstereo.pipeline import load_crf_config
from crfstereo.training import TrainConfig
from crfstereo.training.crf import (
    CRFTrainingConfig,
    StereoCRFNet,
    evaluate_stereo_crf,
    save_stereo_crf,
    train_stereo_crf,
)
from crfstereo.training.pseudo_labels import LEFT_RIGHT_MASK_DIR

LABELS = 228
STREAM = 10**9  # the synthetic stream's length: item j of it is drawn from seed (seed, j)


def _synthetic(args, *, num_samples: int, seed: int, layout: str):
    options = {"layout": layout, "textures": args.textures}
    if args.photo_root:
        options["photo_roots"] = [str(Path(root).expanduser()) for root in args.photo_root]
    if args.view_differences:
        options["view_differences"] = True
        options["max_blur_sigma"] = args.max_blur_sigma
    return build_dataset(
        "synthetic",
        None,
        num_samples=num_samples,
        height=args.crop[0],
        width=args.crop[1],
        max_disparity=args.synthetic_disparity,
        seed=seed,
        **options,
    )


def _at_least(dataset, height: int, width: int):
    """The pairs of a file-backed reader whose images are at least ``height`` x ``width``."""
    from PIL import Image

    keep = []
    for index, pair in enumerate(dataset.pairs):
        with Image.open(pair.left) as image:
            if image.width >= width and image.height >= height:
                keep.append(index)
    print(f"{dataset.root}: {len(keep)} of {len(dataset.pairs)} pairs fit the crop", flush=True)
    return torch.utils.data.Subset(dataset, keep)


def _validation_sets(args) -> dict[str, torch.utils.data.Dataset]:
    height, width = args.val_crop
    real = {
        "kitti2015": build_dataset("kitti2015", DATA / "kitti2015", split="val"),
        "kitti2012": build_dataset("kitti2012", DATA / "kitti2012", split="val"),
        "flyingthings3d": build_dataset("flyingthings3d", DATA / "flyingthings3d", split="val"),
        "middlebury2005": build_dataset(
            "middlebury2005",
            DATA / "middlebury2005-third",
            split=SPLITS / "middlebury2005-val.txt",
        ),
    }
    sets = {name: _CentreCropped(dataset, height, width) for name, dataset in real.items()}
    half = args.val_synthetic // 2
    sets["synthetic"] = torch.utils.data.ConcatDataset(
        [
            _synthetic(args, num_samples=half, seed=args.val_seed, layout="objects"),
            _synthetic(args, num_samples=half, seed=args.val_seed + 1, layout="road"),
        ]
    )
    return sets


def training_parts(args, synthetic_size: tuple[int, int] | None = None):
    """``(parts, weights)`` of the training mixture: the two synthetic streams (half of
    ``--synthetic-weight`` each, rendered at ``synthetic_size``, default ``--crop``), the
    pseudo-labelled folders (their pairs at least ``--crop`` in size) and the dev training
    pairs."""
    stream_args = argparse.Namespace(**{**vars(args), "crop": synthetic_size or args.crop})
    parts, weights = [], []
    for offset, layout in enumerate(("objects", "road")):  # two streams, half the weight each
        seed = args.synthetic_seed + offset
        length = getattr(args, "synthetic_pairs", None) or STREAM
        parts.append(_synthetic(stream_args, num_samples=length, seed=seed, layout=layout))
        weights.append(args.synthetic_weight / 2)
    if args.pseudo:
        # the photometric loss reads each pair's left-right mask with it
        photometric = getattr(args, "photometric_weight", 0.0) != 0
        options = {"left_right_mask_dir": LEFT_RIGHT_MASK_DIR} if photometric else {}
        pseudo = [
            _at_least(build_dataset("folder", Path(root).expanduser(), **options), *args.crop)
            for root in args.pseudo
        ]
        parts.append(torch.utils.data.ConcatDataset(pseudo))
        weights.append(args.pseudo_weight)
    parts.append(torch.utils.data.ConcatDataset(_real("train")))
    weights.append(args.dev_weight)
    return parts, weights


REAL_SETS = ("kitti2015", "kitti2012", "flyingthings3d", "middlebury2005")


def evaluate_sets(model, sets) -> dict[str, float]:
    """Per-set ``bad1``/``bad3`` of the CRF's argmax and their means over the real sets."""
    metrics: dict[str, float] = {}
    for name, dataset in sets.items():
        scores = evaluate_stereo_crf(model, dataset)
        metrics[f"{name}_bad1"] = scores["bad1"]
        metrics[f"{name}_bad3"] = scores["bad3"]
    for key in ("bad1", "bad3"):
        metrics[key] = sum(metrics[f"{name}_{key}"] for name in REAL_SETS) / len(REAL_SETS)
    return metrics


PHOTO_ROOTS = ("../shared/data/unlabeled/kitti/left", "../shared/data/unlabeled/other/left")


def run_defaults(photo_roots=PHOTO_ROOTS) -> argparse.Namespace:
    """This tool's options at their defaults, with the photographs the runs texture from: what
    the diagnostic tools rebuild the runs' synthetic and validation sets with."""
    roots = [option for root in photo_roots for option in ("--photo-root", str(root))]
    return build_parser().parse_args(["--output", "-", *roots])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", required=True)
    parser.add_argument("--compatibility", choices=("toeplitz", "full"), default="toeplitz")
    parser.add_argument("--max-offset", type=int, default=8, help="Toeplitz band half-width")
    parser.add_argument(
        "--unmatched",
        choices=UNMATCHED,
        default="mask",
        help="labels whose match leaves the right image: masked (the paper) or kept with the "
        "pixel's mean unary, so the pairwise terms decide them and the loss supervises them",
    )
    parser.add_argument("--pseudo", action="append", default=[], help="pseudo-label folder(s)")
    parser.add_argument("--synthetic-weight", type=float, default=0.4)
    parser.add_argument("--pseudo-weight", type=float, default=0.35)
    parser.add_argument("--dev-weight", type=float, default=0.25)
    parser.add_argument("--synthetic-disparity", type=int, default=192)
    parser.add_argument("--textures", choices=("procedural", "photo", "mixed"), default="mixed")
    parser.add_argument("--photo-root", action="append", help="photo folder(s) for textures")
    parser.add_argument("--view-differences", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--max-blur-sigma", type=float, default=0.8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--synthetic-seed", type=int, default=1000)
    parser.add_argument(
        "--synthetic-pairs",
        type=int,
        default=None,
        help="pairs per synthetic stream (default: 10^9, a new scene each draw); with "
        "--synthetic-seed 900 and 4, the validation scenes themselves (a capacity test only)",
    )
    parser.add_argument("--val-seed", type=int, default=900)
    parser.add_argument("--val-synthetic", type=int, default=8)
    parser.add_argument("--epoch-steps", type=int, default=100)
    parser.add_argument("--epochs", type=int, default=40, help="CRF-stage epochs")
    parser.add_argument(
        "--joint-epochs", type=int, default=0, help="then MC-CNN + CRF end to end (stage 2)"
    )
    parser.add_argument("--cnn-lr", type=float, default=2e-4, help="MC-CNN's rate, joint stage")
    parser.add_argument(
        "--joint-optimizer",
        choices=("adagrad", "adam"),
        default=None,
        help="the joint stage's optimiser (default: Adagrad, as the CRF stage)",
    )
    parser.add_argument(
        "--joint-crf-rate-scale",
        type=float,
        default=1.0,
        help="the CRF's rates (--lr, --weight-lr, --scale-lr) times this in the joint stage",
    )
    parser.add_argument("--milestones", type=int, nargs="*", default=[2500, 3500])
    parser.add_argument("--gamma", type=float, default=0.3)
    parser.add_argument("--crop", type=int, nargs=2, default=(256, 512))
    parser.add_argument("--val-crop", type=int, nargs=2, default=(256, 512))
    parser.add_argument("--loss", choices=("pl", "ce", "tolerance"), default="pl")
    parser.add_argument(
        "--supervise-occluded",
        action="store_true",
        help="also supervise the synthetic pairs' occluded pixels (default: non-occluded only)",
    )
    parser.add_argument("--lr", type=float, default=0.02, help="compatibility learning rate")
    parser.add_argument("--weight-lr", type=float, default=0.5, help="kernel weights' rate")
    parser.add_argument("--scale-lr", type=float, default=0.1, help="unary scale's rate")
    parser.add_argument(
        "--photometric-weight",
        type=float,
        default=0.0,
        help="weight W of the photometric loss on the pseudo-labelled pairs' left-right masks "
        "(ROOT/lr_mask, crfstereo pseudo-label --lr-mask-tolerance); 0 (default): none",
    )
    parser.add_argument(
        "--photometric-alpha", type=float, default=0.85, help="SSIM's share against L1"
    )
    parser.add_argument(
        "--photometric-radius",
        type=int,
        default=None,
        help="warp by Q's mean over the labels within K of its argmax (default: all labels)",
    )
    parser.add_argument("--threads", type=int, default=None)
    return parser


def main() -> None:
    args = build_parser().parse_args()
    if args.threads:
        from crfstereo.runtime import set_num_threads

        set_num_threads(args.threads)
    output = Path(args.output).expanduser()
    parts, weights = training_parts(args)
    train_data = MixtureDataset(parts, weights, length=args.epoch_steps, seed=args.seed)
    val_sets = _validation_sets(args)
    crf = load_crf_config(None)
    if args.compatibility == "toeplitz":
        crf = replace(crf, compatibility="toeplitz", max_offset=args.max_offset)
    crf = replace(crf, unmatched=args.unmatched)
    config = CRFTrainingConfig(
        weights="mccnn-fast-kitti2012",
        num_labels=LABELS,
        crf=crf,
        loss=args.loss,
        crf_epochs=args.epochs,
        joint_epochs=args.joint_epochs,
        cnn_learning_rate=args.cnn_lr,
        joint_optimizer=args.joint_optimizer,
        joint_crf_rate_scale=args.joint_crf_rate_scale,
        supervise_occluded=args.supervise_occluded,
        photometric_weight=args.photometric_weight,
        photometric_alpha=args.photometric_alpha,
        photometric_radius=args.photometric_radius,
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
            seed=args.seed,
            checkpoint_every=20,
            log_every=1,
            lr_milestones=tuple(args.milestones),
            lr_gamma=args.gamma,
            monitor="bad1",
            output_dir=str(output),
        ),
    )
    assert isinstance(config.loop, TrainConfig)
    print(f"parts: {[len(part) for part in parts]}, weights {weights}", flush=True)
    initial_path = output / "initial_validation.json"
    if not initial_path.is_file():
        from crfstereo.cost import load_mccnn

        with torch.no_grad():
            start = StereoCRFNet(load_mccnn(config.weights), config.crf, LABELS)
            initial = evaluate_sets(start, val_sets)
        output.mkdir(parents=True, exist_ok=True)
        initial_path.write_text(json.dumps(initial, indent=1))
    print(f"validation of the starting CRF: {initial_path.read_text()}", flush=True)
    resume = (output / "crf" / "checkpoint.pt").is_file()  # a joint stage resumes from joint/
    model, results = train_stereo_crf(
        config,
        train_data,
        val_dataset=val_sets,
        resume=resume,
        evaluate_fn=evaluate_sets,
    )
    best = output / ("joint" if args.joint_epochs else "crf") / "best.pt"
    if best.is_file():  # ship the epoch with the best validation bad1, not the last
        model.load_state_dict(torch.load(best, map_location="cpu", weights_only=False)["model"])
    path = save_stereo_crf(output / "model.safetensors", model, origin="train_crf_scale")
    summary = {
        "command": "python tools/train_crf_scale.py " + " ".join(sys.argv[1:]),
        "steps": [result.global_step for result in results],
        "best": [(result.best_epoch, result.best_metric) for result in results],
        "model": str(path),
    }
    print(json.dumps(summary, indent=2, default=str))


if __name__ == "__main__":
    main()
