"""``crfstereo calibrate``, ``train``, ``train-mccnn``, ``train-dispnet`` and ``pseudo-label``: the
CRF's calibration, the trainers, and pseudo-labelled training data."""

from __future__ import annotations

import argparse
from pathlib import Path

from crfstereo.cli import _options
from crfstereo.cli._options import positive_float, positive_int, size

__all__ = ["COMMANDS"]


def _cmd_calibrate(args: argparse.Namespace) -> int:
    """Nelder-Mead calibration of the CRF widths and kernel weights on training pairs

    Minimises an error of the CRF's argmax, refined by a sub-pixel read-out, over N training pairs
    (the paper: 20, on the 3-pixel error) over theta_alpha, theta_beta, theta_gamma, w1, w2. Every
    evaluation is logged to --log; running again with the same log (and objective) resumes.
    """
    from dataclasses import replace

    from crfstereo.calibration import run_calibration
    from crfstereo.pipeline import load_crf_config

    base = load_crf_config(args.crf_config)
    if args.iterations is not None:
        base = replace(base, num_iterations=args.iterations)
    if args.unary_scale is not None:
        base = replace(base, unary_scale=args.unary_scale)
    result = run_calibration(
        _options.training_datasets(args, args.split),
        base_config=base,
        log_path=args.log,
        **_options.passed(
            args,
            "weights num_pairs max_disparity crop max_evaluations output calibrate_unary_scale "
            "objective subpixel",
        ),
    )
    config = result.config
    print(
        f"{args.objective} {result.initial_objective:.3g} -> {result.objective:.3g} after "
        f"{result.num_evaluations} evaluations: theta_alpha {config.theta_alpha:.3g}, "
        f"theta_beta {config.theta_beta:.3g}, theta_gamma {config.theta_gamma:.3g}, "
        f"w1 {config.appearance_weight:.3g}, w2 {config.smoothness_weight:.3g}, "
        f"s {config.unary_scale:.3g}"
    )
    print(f"wrote {args.output}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    """train MC-CNN + CRF end to end (CRF-only stage, then joint)

    Stage 1 trains the CRF with MC-CNN frozen (Adagrad, lr 0.1), stage 2 both jointly; random crops,
    validation every epoch, atomic resumable checkpoints in --output/{crf,joint}, CSV logs; writes
    --output/model.safetensors. Launch with torchrun for DDP.
    """
    from dataclasses import replace

    from crfstereo.pipeline import load_crf_config
    from crfstereo.training.crf import CRFTrainingConfig, save_stereo_crf, train_stereo_crf

    defaults = CRFTrainingConfig()
    loop = replace(
        defaults.loop,
        output_dir=args.output,
        **_options.passed(args, "crop batch_size seed max_steps checkpoint_every"),
    )
    config = CRFTrainingConfig(
        weights=args.weights,
        num_labels=args.max_disparity or defaults.num_labels,
        crf=load_crf_config(args.crf_config),
        loop=loop,
        **_options.passed(
            args, "loss entropy_weight crf_epochs joint_epochs crf_learning_rate cnn_learning_rate"
        ),
    )
    train_data = _options.training_datasets(args, args.split)
    val_data = None
    if args.val_split and args.dataset:
        from crfstereo.data import build_dataset

        val_data = build_dataset(args.dataset, args.root, split=args.val_split)
    model, results = train_stereo_crf(
        config, train_data, val_dataset=val_data, resume=args.resume, max_val_pairs=args.val_pairs
    )
    path = save_stereo_crf(Path(args.output) / "model.safetensors", model, origin="crfstereo train")
    for result in results:
        print(f"{result.output_dir}: {result.global_step} steps, validation {result.validation}")
    print(f"wrote {path}")
    return 0


def _cmd_train_dispnet(args: argparse.Namespace) -> int:
    """train DispNetCorr1D (multi-scale L1) on crops of a dataset

    Adam, random crops, validation every epoch, atomic resumable checkpoints in --output; writes
    --output/dispnet.safetensors (the dispnet pipeline's --weights). Launch with torchrun for DDP.
    """
    from dataclasses import replace

    from crfstereo.dispnet import DispNetConfig
    from crfstereo.dispnet.train import (
        DISPNET_TRAIN_CONFIG,
        load_dispnet,
        save_dispnet_weights,
        train_dispnet,
    )

    config = replace(
        DISPNET_TRAIN_CONFIG,
        output_dir=args.output,
        **_options.passed(
            args, "epochs batch_size crop learning_rate seed max_steps checkpoint_every"
        ),
    )
    val_data = None
    if args.val_split and args.dataset:
        from crfstereo.data import build_dataset

        val_data = build_dataset(args.dataset, args.root, split=args.val_split)
    result = train_dispnet(
        config,
        train_datasets=_options.training_datasets(args, args.split),
        val_datasets=val_data,
        model_config=DispNetConfig(width_multiplier=args.width),
        resume=args.resume,
        max_val_pairs=args.val_pairs,
    )
    best = Path(args.output) / (
        "best.pt" if (Path(args.output) / "best.pt").is_file() else "last.pt"
    )
    path = save_dispnet_weights(load_dispnet(best), Path(args.output) / "dispnet.safetensors")
    print(f"{result.global_step} steps, validation {result.validation}; wrote {path}")
    return 0


def _cmd_train_mccnn(args: argparse.Namespace) -> int:
    """train the MC-CNN fast network on patches (hinge loss, the original recipe)

    Hinge loss (margin 0.2) on cosine similarities of positive/negative patch pairs, the original
    offsets and augmentation per dataset kind, SGD 0.002 momentum 0.9, lr / 10 from epoch 12; atomic
    checkpoints beside --output, --resume. Writes a safetensors file for --weights.
    """
    from crfstereo.cost.mccnn import MCCNNConfig
    from crfstereo.cost.patch_training import PatchTrainingConfig, train_mccnn
    from crfstereo.runtime.devices import resolve_device

    config = PatchTrainingConfig(
        network=MCCNNConfig(num_layers=args.layers),
        dataset_kind=args.kind,
        augment=not args.no_augment,
        lr_drop_epoch=min(11, args.epochs - 1),
        **_options.passed(args, "epochs steps_per_epoch seed checkpoint_every learning_rate"),
    )
    network, sha256 = train_mccnn(
        [_options.training_datasets(args, args.split)],
        config=config,
        output=args.output,
        resume=args.resume,
        device=resolve_device(args.device),
        max_steps=args.max_steps,
        initial_weights=args.initial_weights,
    )
    print(f"wrote {args.output} (sha256 {sha256}); use it with --weights {args.output}")
    return 0


def _cmd_pseudo_label(args: argparse.Namespace) -> int:
    """confident disparities of pairs without ground truth, as a training set

    Runs MC-CNN-SGM (or the CRF's -Q through SGM) on both views of every pair of a dataset and keeps
    a left pixel's disparity only where the left-right check, the SGM cost margin and the 5x5 median
    agree (thresholds below; chosen from the precision/density curves in docs/training.md). Writes
    OUT/disparity/NAME.png (KITTI 16-bit, value / 256, 0 = no label; NAME is the pair's name with
    '/' as '_') and links (or copies) OUT/left/NAME and OUT/right/NAME, so that --dataset folder
    --root OUT reads the result as training data. With --lr-mask-tolerance it also writes
    OUT/lr_mask/NAME.png, the pixels that pass the left-right check alone. Pairs already labelled
    (and masked, when asked) are skipped (a rerun continues); unreadable pairs are reported at
    the end (exit status 1).
    """
    from crfstereo.data import build_dataset
    from crfstereo.runtime.devices import resolve_device
    from crfstereo.training.pseudo_labels import PseudoLabelConfig, pseudo_label_dataset

    config = PseudoLabelConfig(
        **_options.passed(
            args,
            "pipeline weights preset max_disparity lr_tolerance min_margin max_median_deviation "
            "left_right_mask_tolerance device",
        )
    )
    resolve_device(args.device)  # fail on an unusable --device before reading the dataset
    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)
    report = pseudo_label_dataset(dataset, args.output_dir, config=config)
    _options.print_failures(report.failed, "failed pair")
    print(report.summary())
    return 0 if report.ok else 1


# --- parsers ---------------------------------------------------------------------------------


def add_pseudo_label(commands) -> None:
    pseudo_label = _options.add_command(commands, "pseudo-label", _cmd_pseudo_label)
    pseudo_label.add_argument("--dataset", required=True, help="dataset name, e.g. folder")
    pseudo_label.add_argument("--root", required=True, help="dataset root folder")
    pseudo_label.add_argument("--split", help="split name (train, val, all) or a split file")
    pseudo_label.add_argument("--output-dir", required=True, help="output folder OUT")
    pseudo_label.add_argument(
        "--max-disparity",
        type=positive_int,
        help="number of disparity labels D (default: each pair's own, else 228)",
    )
    pseudo_label.add_argument(
        "--pipeline",
        choices=("sgm", "crf-sgm"),
        default="sgm",
        help="sgm (MC-CNN-SGM, default) or crf-sgm (the dense CRF's -Q through SGM)",
    )
    pseudo_label.add_argument("--weights", help="MC-CNN (+ CRF) weights: a name or a path")
    pseudo_label.add_argument("--preset", help="SGM parameter set (default: the weights')")
    pseudo_label.add_argument(
        "--lr-tolerance",
        type=positive_float,
        default=0.2,
        help="largest left-right disagreement in pixels (default %(default)s)",
    )
    pseudo_label.add_argument(
        "--min-margin",
        type=float,
        default=0.75,
        help="smallest margin of the SGM cost between its best and second-best minimum "
        "(default %(default)s; 0 turns it off)",
    )
    pseudo_label.add_argument(
        "--max-median-deviation",
        type=float,
        default=0.1,
        help="largest |d - median 5x5 (d)| in pixels (default %(default)s; inf turns it off)",
    )
    pseudo_label.add_argument(
        "--lr-mask-tolerance",
        dest="left_right_mask_tolerance",
        type=positive_float,
        metavar="PX",
        help="also write OUT/lr_mask/NAME.png (255 = passes the left-right check alone at PX "
        "pixels, no other measure; the photometric loss's mask); on a folder labelled "
        "before, only the masks are added (default: no masks)",
    )
    _options.add_device_option(pseudo_label)


def add_calibrate(commands) -> None:
    calibrate = _options.add_command(commands, "calibrate", _cmd_calibrate)
    _options.add_training_data_options(calibrate, split=None, validation=False)
    calibrate.add_argument("--num-pairs", type=positive_int, default=20)
    calibrate.add_argument("--weights", default="mccnn-fast-kitti2012", help="MC-CNN weights")
    calibrate.add_argument("--crf-config", help="start from this CRF config JSON")
    calibrate.add_argument("--crop", type=size, help="centre crop HEIGHTxWIDTH per pair")
    calibrate.add_argument("--iterations", type=positive_int, help="mean-field iterations")
    calibrate.add_argument("--unary-scale", type=positive_float, help="s in U = -s * similarity")
    calibrate.add_argument("--max-evaluations", type=positive_int, default=200)
    calibrate.add_argument(
        "--calibrate-unary-scale", action="store_true", help="also search s (a sixth value)"
    )
    calibrate.add_argument(
        "--objective",
        choices=("bad3", "bad1", "bad1+bad3", "epe"),
        default="bad1+bad3",
        help="what to minimise, means over the pairs (default %(default)s: bad3 alone, the "
        "paper's, lets the 1-pixel error grow)",
    )
    calibrate.add_argument(
        "--subpixel",
        choices=("cost-parabola", "parabola", "expectation", "q-parabola", "none"),
        default="cost-parabola",
        help="sub-pixel read-out of the scored disparities (default %(default)s)",
    )
    calibrate.add_argument("--log", default="calibration.jsonl", help="evaluation log (resume)")
    calibrate.add_argument("--output", default="crf.json", help="calibrated CRF config JSON")


def add_train(commands) -> None:
    train = _options.add_command(commands, "train", _cmd_train)
    _options.add_training_data_options(train, split="train", validation=True)
    train.add_argument("--weights", default="mccnn-fast-kitti2012", help="MC-CNN to start from")
    train.add_argument("--crf-config", help="initial CRF config JSON (e.g. from calibrate)")
    train.add_argument("--loss", choices=("pl", "ce", "tolerance"), default="pl")
    train.add_argument("--entropy-weight", type=float, default=0.1)
    train.add_argument("--crf-epochs", type=int, default=30)
    train.add_argument("--joint-epochs", type=int, default=50)
    train.add_argument("--crf-learning-rate", type=positive_float, default=0.1)
    train.add_argument("--cnn-learning-rate", type=positive_float, default=1e-3)
    train.add_argument("--crop", type=size, default=(256, 512), help="HEIGHTxWIDTH crops")
    train.add_argument("--batch-size", type=positive_int, default=1)
    train.add_argument("--max-steps", type=positive_int, help="stop after N steps per stage")
    train.add_argument("--checkpoint-every", type=positive_int, default=50)
    train.add_argument("--output", default="runs/crf", help="output folder")
    train.add_argument("--resume", action="store_true", help="continue an interrupted run")


def add_train_mccnn(commands) -> None:
    train_mccnn = _options.add_command(commands, "train-mccnn", _cmd_train_mccnn)
    _options.add_training_data_options(train_mccnn, split=None, validation=False)
    train_mccnn.add_argument(
        "--kind", choices=("kitti", "middlebury"), default="kitti", help="offsets/augmentation"
    )
    train_mccnn.add_argument("--layers", type=positive_int, default=4, help="4 KITTI, 5 Mb")
    train_mccnn.add_argument("--no-augment", action="store_true")
    train_mccnn.add_argument("--epochs", type=positive_int, default=14)
    train_mccnn.add_argument("--steps-per-epoch", type=positive_int, default=1000)
    train_mccnn.add_argument("--checkpoint-every", type=positive_int, default=500)
    train_mccnn.add_argument("--max-steps", type=positive_int)
    _options.add_device_option(train_mccnn)
    train_mccnn.add_argument("--output", default="mccnn-trained.safetensors")
    train_mccnn.add_argument("--resume", action="store_true")
    train_mccnn.add_argument(
        "--initial-weights",
        metavar="WEIGHTS",
        help="fine-tune this network (a registered name, e.g. mccnn-fast-kitti2012, or a path) "
        "instead of random weights; its architecture replaces --layers",
    )
    train_mccnn.add_argument(
        "--learning-rate",
        type=positive_float,
        default=0.002,
        help="SGD learning rate (default %(default)s, the original's; lower it to fine-tune)",
    )


def add_train_dispnet(commands) -> None:
    train_dispnet = _options.add_command(commands, "train-dispnet", _cmd_train_dispnet)
    _options.add_training_data_options(train_dispnet, split="train", validation=True)
    train_dispnet.add_argument(
        "--width", type=positive_float, default=1.0, help="channel multiplier (1.0 = the paper's)"
    )
    train_dispnet.add_argument("--epochs", type=positive_int, default=100)
    train_dispnet.add_argument("--batch-size", type=positive_int, default=4)
    train_dispnet.add_argument("--crop", type=size, default=(384, 768))
    train_dispnet.add_argument("--learning-rate", type=positive_float, default=1e-4)
    train_dispnet.add_argument("--max-steps", type=positive_int)
    train_dispnet.add_argument("--checkpoint-every", type=positive_int, default=500)
    train_dispnet.add_argument("--output", default="runs/dispnet", help="output folder")
    train_dispnet.add_argument("--resume", action="store_true")


#: The commands of this family: name -> the function adding its subparser.
COMMANDS = {
    "pseudo-label": add_pseudo_label,
    "calibrate": add_calibrate,
    "train": add_train,
    "train-mccnn": add_train_mccnn,
    "train-dispnet": add_train_dispnet,
}
