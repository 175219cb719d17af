"""The ``crfstereo`` command line: argument parsing only; every command calls a library function.

User errors (bad files, bad options, wrong dataset layout) print one line ``crfstereo: error: …``
and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from crfstereo.errors import InputError

__all__ = ["main", "build_parser"]


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected HEIGHTxWIDTH, e.g. 256x512, got {text}"
        ) from None
    if height <= 0 or width <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive HEIGHTxWIDTH, got {text}")
    return height, width


def _datasets(args: argparse.Namespace, split: str | None):
    """The ``--dataset``/``--root`` dataset (``split`` applied), plus ``--synthetic N`` pairs."""
    from torch.utils.data import ConcatDataset

    from crfstereo.data import build_dataset

    parts = []
    if args.dataset:
        options = {"split": split} if split else {}
        parts.append(build_dataset(args.dataset, args.root, **options))
    if getattr(args, "synthetic", 0):
        parts.append(
            build_dataset(
                "synthetic",
                None,
                num_samples=args.synthetic,
                max_disparity=args.max_disparity or 64,
                seed=args.seed,
            )
        )
    if not parts:
        raise InputError("expected --dataset NAME --root DIR and/or --synthetic N")
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)


def _print_json(payload: object) -> None:
    print(json.dumps(payload, indent=2, sort_keys=False))


# --- commands --------------------------------------------------------------------------------


def _cmd_score(args: argparse.Namespace) -> int:
    from crfstereo.evaluation import score_files

    scores = score_files(
        args.prediction, args.ground_truth, gt_scale=args.gt_scale, max_disparity=None
    )
    if args.json:
        _print_json(scores)
    else:
        print(
            "bad1 {bad1:.2f} %  bad2 {bad2:.2f} %  bad3 {bad3:.2f} %  D1 {d1:.2f} %  "
            "EPE {epe:.3f} px  density {density:.2f} %".format(**scores)
        )
    return 0


def _print_failures(failures, what: str) -> None:
    for failure in failures:
        print(f"crfstereo: {what} {failure.name}: {failure.reason}", file=sys.stderr)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from crfstereo.data import build_dataset
    from crfstereo.evaluation import evaluate_predictions

    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)
    report = evaluate_predictions(dataset, args.predictions)
    for row in report["pairs"]:
        print(
            f"{row['name']}: bad1 {row['bad1']:.2f} %  bad3 {row['bad3']:.2f} %  "
            f"D1 {row['d1']:.2f} %  EPE {row['epe']:.3f} px"
        )
    failed = report["failed"]
    for failure in failed:
        print(f"crfstereo: skipped pair {failure['name']}: {failure['reason']}", file=sys.stderr)
    mean = report["mean_over_images"]
    if mean is not None:
        print(
            f"mean over {len(report['pairs'])} images: bad1 {mean['bad1']:.2f} %  "
            f"bad3 {mean['bad3']:.2f} %  D1 {mean['d1']:.2f} %  EPE {mean['epe']:.3f} px"
            + (f"  ({len(failed)} failed, not counted)" if failed else "")
        )
    else:
        print(f"no pair could be scored ({len(failed)} failed)")
    for region, values in report.get("eth3d_mean_over_images", {}).items():
        print(
            f"ETH3D {region}: "
            + "  ".join(f"{key} {value:.2f}" for key, value in values.items() if key != "avgerr")
            + f"  avgerr {values['avgerr']:.3f} px"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 1 if failed else 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from crfstereo.predict import PredictConfig

    config = PredictConfig(
        pipeline=args.pipeline,
        max_disparity=args.max_disparity,
        weights=args.weights,
        preset=args.preset,
        post=args.post,
        device=args.device,
    )
    if args.dataset is not None:
        return _predict_dataset(args, config)
    batch_only = _given(
        ("--output-dir", args.output_dir),
        ("--root", args.root),
        ("--split", args.split),
        ("--format", args.format),
        ("--shard", args.shard),
    )
    if batch_only:
        raise InputError(
            f"{', '.join(batch_only)} need(s) --dataset NAME; for one pair pass LEFT RIGHT "
            "--output OUT.pfm"
        )
    if args.left is None or args.right is None or args.output is None:
        raise InputError(
            "expected LEFT RIGHT --output OUT.pfm|png for one pair, or --dataset NAME --root DIR "
            "--output-dir OUT for a whole dataset; see crfstereo predict --help"
        )
    from crfstereo.predict import DEFAULT_MAX_DISPARITY, predict_files

    for option, value, expected in (
        ("--depth", args.depth, "DEPTH.pfm|png"),
        ("--point-cloud", args.point_cloud, "CLOUD.ply"),
    ):
        if value is not None and "." not in value:
            raise InputError(
                f"{option} for one pair needs a file name, {expected}, got {value!r} (a bare "
                f"{option} or a format belongs to --dataset)"
            )
    disparity = predict_files(
        args.left,
        args.right,
        args.output,
        config=config,
        color_path=args.color,
        calibration=_calibration_option(args),
        depth_path=args.depth,
        point_cloud_path=args.point_cloud,
    )
    print(
        f"wrote {args.output} ({disparity.shape[1]}x{disparity.shape[0]}, pipeline "
        f"{args.pipeline}, disparity {disparity.min():.2f}..{disparity.max():.2f} px, "
        f"{args.max_disparity or DEFAULT_MAX_DISPARITY} labels)"
    )
    for path in (args.depth, args.point_cloud):
        if path is not None:
            print(f"wrote {path}")
    return 0


def _calibration_option(args: argparse.Namespace):
    """``--calib FILE`` (a path, read by predict_files), ``--focal/--baseline[/--cx/--cy/
    --doffs]`` (a StereoCalibration) or None."""
    plain = _given(
        ("--focal", args.focal),
        ("--baseline", args.baseline),
        ("--cx", args.cx),
        ("--cy", args.cy),
        ("--doffs", args.doffs),
    )
    if args.calib is not None:
        if plain:
            raise InputError(
                f"give either --calib FILE or {', '.join(plain)}, not both; the file holds "
                "every value"
            )
        return args.calib
    if not plain:
        return None
    if args.focal is None or args.baseline is None:
        raise InputError(
            f"plain calibration values need --focal PX and --baseline M, got only "
            f"{', '.join(plain)}"
        )
    from crfstereo.io import StereoCalibration

    return StereoCalibration(
        focal_length=args.focal,
        baseline=args.baseline,
        cx=args.cx,
        cy=args.cy,
        doffs=args.doffs or 0.0,
    )


def _given(*options: tuple[str, object]) -> list[str]:
    """The names of the ``(name, value)`` options that were given (value not None)."""
    return [name for name, value in options if value is not None]


def _predict_dataset(args: argparse.Namespace, config) -> int:
    import signal

    from crfstereo.data import build_dataset
    from crfstereo.devices import resolve_device
    from crfstereo.predict import parse_shard, predict_dataset

    single = _given(
        ("LEFT", args.left),
        ("RIGHT", args.right),
        ("--output", args.output),
        ("--color", args.color),
    )
    if single:
        raise InputError(
            f"{', '.join(single)} belong(s) to one-pair prediction; with --dataset the maps go to "
            "--output-dir OUT (drop the others)"
        )
    calibration = _given(
        ("--calib", args.calib),
        ("--focal", args.focal),
        ("--baseline", args.baseline),
        ("--cx", args.cx),
        ("--cy", args.cy),
        ("--doffs", args.doffs),
    )
    if calibration:
        raise InputError(
            f"{', '.join(calibration)} belong(s) to one-pair prediction; with --dataset each "
            "pair's calibration comes from the dataset (Middlebury 2014 / ETH3D calib.txt, "
            "KITTI calib_cam_to_cam/ or calib/)"
        )
    depth_format = args.depth
    if depth_format is not None:
        depth_format = depth_format.rsplit(".", 1)[-1].lower()  # "depth.png" -> "png"
    if args.point_cloud is not None and args.point_cloud.rsplit(".", 1)[-1].lower() != "ply":
        raise InputError(
            f"with --dataset, --point-cloud takes no file name (the clouds go to "
            f"--output-dir/cloud*/NAME.ply), got {args.point_cloud!r}"
        )
    if args.output_dir is None:
        raise InputError("--dataset needs --output-dir OUT, the folder the maps go to")
    shard = parse_shard(args.shard) if args.shard is not None else None
    resolve_device(args.device)  # fail on an unusable --device before reading the dataset
    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)

    def stop(signum, frame):  # SIGTERM (timeout, torchrun, schedulers): unwind, drop temp files
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        report = predict_dataset(
            dataset,
            args.output_dir,
            config=config,
            output_format=args.format or "auto",
            shard=shard,
            depth_format=depth_format,
            point_cloud=args.point_cloud is not None,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    _print_failures(report.failed, "failed pair")
    print(report.summary())
    return 0 if report.ok else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from crfstereo.demo import DemoConfig, run_demo

    config = DemoConfig(
        output=Path(args.output),
        pipeline=args.pipeline,
        weights=args.weights,
        compare=tuple(name for name in args.compare.split(",") if name),
    )
    rows = run_demo(config)
    print(
        "Middlebury 2014 Motorcycle (skimage.data.stereo_motorcycle), 70 labels, "
        f"weights {config.weights}:"
    )
    print(
        f"{'pipeline':<10} {'bad1 %':>8} {'bad3 %':>8} {'EPE px':>8} {'seconds':>8} "
        f"{'warm-up s':>10}"
    )
    for row in rows:
        print(
            f"{row['pipeline']:<10} {row['bad1']:>8.2f} {row['bad3']:>8.2f} "
            f"{row['epe']:>8.3f} {row['seconds']:>8.1f} {row['warm_up_seconds']:>10.1f}"
        )
    print(
        "seconds: the full pair after a first call on a 32x160 crop (warm-up s: building the "
        "pipeline and that call, compilation included)"
    )
    print(
        f"wrote disparity.pfm, disparity.png, error.png, cloud.ply ({rows[0]['pipeline']}) and "
        f"disparity-NAME.png of the others to {args.output}/"
    )
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.target == "crf":
        from crfstereo.crf.benchmark import benchmark_crf

        result = benchmark_crf(
            height=args.height,
            width=args.width,
            num_labels=args.labels,
            num_iterations=args.iterations,
            image=args.image,
            repeats=args.repeats,
            backward=not args.no_backward,
            compare_pydensecrf=not args.no_peer,
            reuse_memory=args.reuse_memory,
            config=args.config,
            engine=args.engine,
            bilateral_filter=args.bilateral_filter,
            unary_layout=args.unary_layout,
            lattice_buffers=args.lattice_buffers,
            device=args.device,
            threads=args.threads,  # crfstereo --threads N reaches the benchmark's children
        )
    elif args.target == "sgm":
        from crfstereo.sgm.benchmark import benchmark_sgm

        result = benchmark_sgm(
            height=args.height,
            width=args.width,
            num_disparities=args.disparities,
            directions=args.directions,
            repeats=args.repeats,
            compare_libsgm=not args.no_peer,
            competing_processes=args.competing_load,
            engine=args.engine,
        )
    else:
        from crfstereo.benchmarking import benchmark_pipeline

        result = benchmark_pipeline(
            args.pipeline,
            args.left,
            args.right,
            max_disparity=args.max_disparity,
            weights=args.weights,
            preset=args.preset,
            post=args.post,
            repeats=args.repeats,
            competing_processes=args.competing_load,
            device=args.device,
            engine=args.engine,
        )
    if args.json:
        _print_json(result)
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


def _cmd_table(args: argparse.Namespace) -> int:
    from crfstereo.data import build_dataset
    from crfstereo.devices import resolve_device
    from crfstereo.table import run_table

    resolve_device(args.device)  # fail on an unusable --device before reading the dataset
    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)
    pipelines = args.pipelines.split(",") if args.pipelines else None
    result = run_table(
        dataset,
        output=args.output,
        pipelines=pipelines,
        max_disparity=args.max_disparity,
        device=args.device,
        weights=args.weights,
        preset=args.preset,
        subpixel=args.subpixel,
        dispnet_weights=args.dispnet_weights,
    )
    print((Path(args.output) / "table.md").read_text(), end="")
    _print_failures(result.failed, "skipped pair")
    print(
        f"wrote table.md, table.csv, table.json, report.html to {args.output}/ "
        f"({len(result.pairs)} pairs"
        + (f", {len(result.failed)} failed and not counted)" if result.failed else ")")
    )
    return 1 if result.failed else 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from crfstereo.plots import crf_figures, plot_training_curves

    if args.weights is None and args.log is None and args.labels is None:
        raise InputError("expected --weights FILE, --log CSV or --labels N; see --help")
    written = []
    if args.weights is not None:
        from crfstereo.cost.weights import list_weights, resolve_weights
        from crfstereo.training.crf import is_stereo_crf_file, load_stereo_crf

        path = resolve_weights(args.weights)  # a registered name or a path
        if not is_stereo_crf_file(path):
            raise InputError(
                "expected a trained MC-CNN + CRF file (crfstereo train's model.safetensors, or "
                f"one of {', '.join(list_weights('mccnn+crf'))}) for --weights, got "
                f"'{args.weights}'"
            )
        written += crf_figures(load_stereo_crf(path).crf, args.output, label="learned")
    elif args.labels is not None:
        from crfstereo.crf import MeanFieldCRF
        from crfstereo.pipeline import load_crf_config

        crf = MeanFieldCRF(load_crf_config(args.crf_config), num_labels=args.labels)
        written += crf_figures(crf, args.output, label="initial")
    if args.log is not None:
        written.append(plot_training_curves(args.log, Path(args.output) / "training_curves.png"))
    for path in written:
        print(f"wrote {path}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from crfstereo.calibration import run_calibration
    from crfstereo.pipeline import load_crf_config

    base = load_crf_config(args.crf_config)
    if args.iterations is not None:
        base = replace(base, num_iterations=args.iterations)
    if args.unary_scale is not None:
        base = replace(base, unary_scale=args.unary_scale)
    result = run_calibration(
        _datasets(args, args.split),
        weights=args.weights,
        base_config=base,
        num_pairs=args.num_pairs,
        max_disparity=args.max_disparity,
        crop=args.crop,
        max_evaluations=args.max_evaluations,
        log_path=args.log,
        output=args.output,
        calibrate_unary_scale=args.calibrate_unary_scale,
        objective=args.objective,
        subpixel=args.subpixel,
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
    from dataclasses import replace

    from crfstereo.pipeline import load_crf_config
    from crfstereo.training.crf import CRFTrainingConfig, save_stereo_crf, train_stereo_crf

    defaults = CRFTrainingConfig()
    loop = replace(
        defaults.loop,
        crop=args.crop,
        batch_size=args.batch_size,
        seed=args.seed,
        output_dir=args.output,
        max_steps=args.max_steps,
        checkpoint_every=args.checkpoint_every,
    )
    config = CRFTrainingConfig(
        weights=args.weights,
        num_labels=args.max_disparity or defaults.num_labels,
        crf=load_crf_config(args.crf_config),
        loss=args.loss,
        entropy_weight=args.entropy_weight,
        crf_epochs=args.crf_epochs,
        joint_epochs=args.joint_epochs,
        crf_learning_rate=args.crf_learning_rate,
        cnn_learning_rate=args.cnn_learning_rate,
        loop=loop,
    )
    train_data = _datasets(args, args.split)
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
        epochs=args.epochs,
        batch_size=args.batch_size,
        crop=args.crop,
        learning_rate=args.learning_rate,
        seed=args.seed,
        output_dir=args.output,
        max_steps=args.max_steps,
        checkpoint_every=args.checkpoint_every,
    )
    val_data = None
    if args.val_split and args.dataset:
        from crfstereo.data import build_dataset

        val_data = build_dataset(args.dataset, args.root, split=args.val_split)
    result = train_dispnet(
        config,
        train_datasets=_datasets(args, args.split),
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
    from crfstereo.cost.mccnn import MCCNNConfig
    from crfstereo.cost.patch_training import PatchTrainingConfig, train_mccnn
    from crfstereo.devices import resolve_device

    config = PatchTrainingConfig(
        network=MCCNNConfig(num_layers=args.layers),
        dataset_kind=args.kind,
        augment=not args.no_augment,
        epochs=args.epochs,
        steps_per_epoch=args.steps_per_epoch,
        lr_drop_epoch=min(11, args.epochs - 1),
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
    )
    network, sha256 = train_mccnn(
        [_datasets(args, args.split)],
        config=config,
        output=args.output,
        resume=args.resume,
        device=resolve_device(args.device),
        max_steps=args.max_steps,
    )
    print(f"wrote {args.output} (sha256 {sha256}); use it with --weights {args.output}")
    return 0


def _cmd_pseudo_label(args: argparse.Namespace) -> int:
    from crfstereo.data import build_dataset
    from crfstereo.devices import resolve_device
    from crfstereo.training.pseudo_labels import PseudoLabelConfig, pseudo_label_dataset

    config = PseudoLabelConfig(
        pipeline=args.pipeline,
        weights=args.weights,
        preset=args.preset,
        max_disparity=args.max_disparity,
        lr_tolerance=args.lr_tolerance,
        min_margin=args.min_margin,
        max_median_deviation=args.max_median_deviation,
        device=args.device,
    )
    resolve_device(args.device)  # fail on an unusable --device before reading the dataset
    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)
    report = pseudo_label_dataset(dataset, args.output_dir, config=config)
    _print_failures(report.failed, "failed pair")
    print(report.summary())
    return 0 if report.ok else 1


# --- parser ----------------------------------------------------------------------------------


def _add_training_data_options(
    parser: argparse.ArgumentParser, *, split: str | None, validation: bool
) -> None:
    """``--dataset --root --split --synthetic --max-disparity --seed`` (+ validation options)."""
    parser.add_argument("--dataset", help="dataset name, e.g. kitti2015")
    parser.add_argument("--root", help="dataset root folder")
    parser.add_argument(
        "--split", default=split, help=f"training split (default {split or 'all'}) or a file"
    )
    parser.add_argument("--synthetic", type=int, default=0, help="add N synthetic pairs")
    parser.add_argument(
        "--max-disparity", type=_positive_int, help="labels D (synthetic pairs: their range)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed (also of synthetic pairs)")
    if validation:
        parser.add_argument("--val-split", default="val", help="validation split (default val)")
        parser.add_argument("--val-pairs", type=_positive_int, help="validate on at most N")


def _add_device_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--device",
        default="auto",
        help="torch device: auto (default: cuda when available, else cpu), cpu, cuda, cuda:N, mps",
    )


def build_parser() -> argparse.ArgumentParser:
    from crfstereo import __version__
    from crfstereo.runtime import LATTICE_BUFFER_CHOICES

    parser = argparse.ArgumentParser(
        prog="crfstereo",
        description="Deep stereo matching with dense CRF priors: MC-CNN cost, dense CRF, SGM.",
    )
    parser.add_argument("--version", action="version", version=f"crfstereo {__version__}")
    parser.add_argument(
        "--threads",
        type=_positive_int,
        help="CPU threads for torch and the compiled kernels (default: the cores this process "
        "may use, from its CPU affinity)",
    )
    parser.add_argument(
        "--lattice-buffers",
        choices=LATTICE_BUFFER_CHOICES,
        default="auto",
        help="precision of the CRF appearance lattice's buffers in the pipelines (and bench "
        "crf --config shipped): auto (default) = float16 in inference where the compiled CPU "
        "kernels run them, else what the CRF config names; float32 = the configs' own "
        "(the published tables' setting). Sums are float32 either way (docs/crf.md)",
    )
    parser.add_argument(
        "--reuse-memory",
        action="store_true",
        help="keep freed memory in the process for reuse (Linux/glibc): no page faults for "
        "repeated large tensors, faster CRF and batch runs, higher peak memory "
        "(see docs/crf.md)",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    score = commands.add_parser(
        "score",
        help="score one predicted disparity map against ground truth",
        description="Score a disparity map. Formats: PFM; 16-bit PNG = KITTI (value/256, 0 = "
        "invalid); 8-bit PNG divided by --gt-scale. Zero or non-finite GT is invalid.",
    )
    score.add_argument("--prediction", required=True, help="predicted disparity (PFM or PNG)")
    score.add_argument("--ground-truth", required=True, help="ground-truth disparity")
    score.add_argument(
        "--gt-scale", type=_positive_float, help="divisor for 8-bit PNG disparities (e.g. 4)"
    )
    score.add_argument(
        "--json", action="store_true", help="print bad1, bad2, bad3, d1, epe, density as JSON"
    )
    score.set_defaults(handler=_cmd_score)

    evaluate = commands.add_parser(
        "evaluate",
        help="score a folder of predictions over a dataset",
        description="Score DIR/NAME.(pfm|png) predictions (NAME = the pair's name, its name with "
        "'/' as '_', or its last component; also DIR/disp_0/, KITTI's layout) over every pair of "
        "a dataset. Pairs that cannot be scored (unreadable, no or a wrong-size prediction) are "
        "listed at the end and left out of the means; the exit status is then 1.",
    )
    evaluate.add_argument("--dataset", required=True, help="dataset name, e.g. kitti2015")
    evaluate.add_argument("--root", required=True, help="dataset root folder")
    evaluate.add_argument("--predictions", required=True, help="folder of predicted maps")
    evaluate.add_argument("--split", help="split name (train, val, all) or a split file")
    evaluate.add_argument("--json", metavar="OUT", help="write per-pair and mean scores here")
    evaluate.set_defaults(handler=_cmd_evaluate)

    predict = commands.add_parser(
        "predict",
        help="disparity maps: one rectified pair, or every pair of a dataset",
        description="One pair: LEFT RIGHT --output OUT.pfm|png writes a left-referenced disparity "
        "map (x_right = x_left - d), PFM float32 or KITTI 16-bit PNG by the suffix. A dataset: "
        "--dataset NAME --root DIR --output-dir OUT writes one map per pair (KITTI: "
        "OUT/disp_0/000000_10.png, the submission layout; others: OUT/NAME.pfm with '/' as "
        "'_'), skips maps already there (a rerun continues), writes each map under a temporary "
        "name first, reports unreadable pairs at the end (exit status 1) and shares the pairs "
        "between processes with --shard I/N or under torchrun (RANK/WORLD_SIZE; --device "
        "cuda then uses cuda:LOCAL_RANK). --depth and --point-cloud add depth in metres and a "
        "coloured PLY point cloud of the left camera, from --calib or --focal/--baseline (one "
        "pair) or the dataset's calibration (Middlebury 2014, ETH3D, KITTI with its calib "
        "folder).",
    )
    predict.add_argument("left", nargs="?", help="left image (one pair)")
    predict.add_argument("right", nargs="?", help="right image (one pair)")
    predict.add_argument("--output", help="OUT.pfm or OUT.png (one pair)")
    predict.add_argument("--dataset", help="predict every pair of this dataset, e.g. kitti2015")
    predict.add_argument("--root", help="dataset root folder (with --dataset)")
    predict.add_argument("--split", help="split name (train, val, all) or a split file")
    predict.add_argument("--output-dir", help="folder for the maps (with --dataset)")
    predict.add_argument(
        "--format",
        choices=("auto", "kitti", "pfm"),
        help="with --dataset: kitti (16-bit PNG, disp_0/000000_10.png; KITTI datasets only), "
        "pfm (float32), auto (default: kitti for KITTI, else pfm)",
    )
    predict.add_argument(
        "--shard",
        metavar="I/N",
        help="with --dataset: run the I-th of N shares of the name-sorted pairs (I from 0; "
        "default: torchrun's RANK/WORLD_SIZE, else all)",
    )
    predict.add_argument(
        "--max-disparity",
        type=_positive_int,
        help="number of disparity labels D, searching 0..D-1 (default 128 for one pair; with "
        "--dataset each pair's own: KITTI 228, FlyingThings3D 256, Middlebury its reader's "
        "(2014: ndisp), else 128)",
    )
    predict.add_argument(
        "--pipeline",
        default="sgm",
        help="pipeline name (default sgm, the best measured on the KITTI dev pairs; see "
        "docs/results.md): wta, sgm, crf, crf-sgm, dispnet, opencv-sgbm, census",
    )
    predict.add_argument("--weights", help="MC-CNN weights: a registered name or a path")
    predict.add_argument("--preset", help="SGM / post-processing parameter set")
    predict.add_argument(
        "--post",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="MC-CNN post-processing (default on; ignored by pipelines without it)",
    )
    predict.add_argument("--color", metavar="OUT.png", help="also write a colour-mapped PNG")
    predict.add_argument(
        "--depth",
        nargs="?",
        const="pfm",
        metavar="DEPTH.pfm|png",
        help="also write depth Z = f * B / (d + doffs) in metres: .pfm float (inf = no depth) "
        "or .png 16-bit millimetres (0 = none, also beyond 65.535 m); needs a calibration. With "
        "--dataset give pfm or png (bare --depth: pfm): OUT/depth_0/NAME.EXT for KITTI, "
        "OUT/depth/NAME.EXT otherwise",
    )
    predict.add_argument(
        "--point-cloud",
        nargs="?",
        const="ply",
        metavar="CLOUD.ply",
        help="also write the left camera's point cloud (binary PLY, x right, y down, z forward, "
        "metres, colours of the left image); needs a calibration. With --dataset a bare "
        "--point-cloud: OUT/cloud_0/NAME.ply for KITTI, OUT/cloud/NAME.ply otherwise",
    )
    predict.add_argument(
        "--calib",
        metavar="FILE",
        help="one pair: calibration file, Middlebury / ETH3D calib.txt (cam0, doffs, baseline "
        "in mm) or KITTI calib_cam_to_cam.txt / calib/NNNNNN.txt (colour pair P_rect_02/03, "
        "P2/P3); with --dataset the calibration comes from the dataset",
    )
    predict.add_argument(
        "--focal", type=_positive_float, metavar="PX", help="one pair: focal length in pixels"
    )
    predict.add_argument(
        "--baseline", type=_positive_float, metavar="M", help="one pair: baseline in metres"
    )
    predict.add_argument(
        "--cx",
        type=float,
        metavar="PX",
        help="with --focal: principal point column (default the image centre, (W - 1) / 2)",
    )
    predict.add_argument(
        "--cy",
        type=float,
        metavar="PX",
        help="with --focal: principal point row (default (H - 1) / 2)",
    )
    predict.add_argument(
        "--doffs",
        type=float,
        metavar="PX",
        help="with --focal: right minus left principal point column (default 0)",
    )
    _add_device_option(predict)
    predict.set_defaults(handler=_cmd_predict)

    pseudo_label = commands.add_parser(
        "pseudo-label",
        help="confident disparities of pairs without ground truth, as a training set",
        description="Runs MC-CNN-SGM (or the CRF's -Q through SGM) on both views of every pair "
        "of a dataset and keeps a left pixel's disparity only where the left-right check, the "
        "SGM cost margin and the 5x5 median agree (thresholds below; chosen from the "
        "precision/density curves in docs/training.md). Writes OUT/disparity/NAME.png (KITTI "
        "16-bit, value / 256, 0 = no label; NAME is the pair's name with '/' as '_') and links "
        "(or copies) OUT/left/NAME and OUT/right/NAME, so that --dataset folder --root OUT "
        "reads the result as training data. Pairs already labelled are skipped (a rerun "
        "continues); unreadable pairs are reported at the end (exit status 1).",
    )
    pseudo_label.add_argument("--dataset", required=True, help="dataset name, e.g. folder")
    pseudo_label.add_argument("--root", required=True, help="dataset root folder")
    pseudo_label.add_argument("--split", help="split name (train, val, all) or a split file")
    pseudo_label.add_argument("--output-dir", required=True, help="output folder OUT")
    pseudo_label.add_argument(
        "--max-disparity",
        type=_positive_int,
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
        type=_positive_float,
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
    _add_device_option(pseudo_label)
    pseudo_label.set_defaults(handler=_cmd_pseudo_label)

    demo = commands.add_parser(
        "demo", help="run the best pipeline on the embedded Middlebury Motorcycle pair"
    )
    demo.add_argument("--output", default="demo-output", help="output folder")
    demo.add_argument("--pipeline", help="main pipeline (default: the best available)")
    demo.add_argument(
        "--compare",
        default="wta,sgm,opencv-sgbm",
        help="comma-separated pipelines scored beside it (default %(default)s; those not "
        "installed are skipped)",
    )
    demo.add_argument(
        "--weights",
        default="crf-trained-kitti",
        help="weights of the MC-CNN pipelines (default crf-trained-kitti: the trained CRF and its "
        "MC-CNN)",
    )
    demo.set_defaults(handler=_cmd_demo)

    calibrate = commands.add_parser(
        "calibrate",
        help="Nelder-Mead calibration of the CRF widths and kernel weights on training pairs",
        description="Minimises an error of the CRF's argmax, refined by a sub-pixel read-out, "
        "over N training pairs (the paper: 20, on the 3-pixel error) over theta_alpha, "
        "theta_beta, theta_gamma, w1, w2. Every evaluation is logged to --log; running again "
        "with the same log (and objective) resumes.",
    )
    _add_training_data_options(calibrate, split=None, validation=False)
    calibrate.add_argument("--num-pairs", type=_positive_int, default=20)
    calibrate.add_argument("--weights", default="mccnn-fast-kitti2012", help="MC-CNN weights")
    calibrate.add_argument("--crf-config", help="start from this CRF config JSON")
    calibrate.add_argument("--crop", type=_size, help="centre crop HEIGHTxWIDTH per pair")
    calibrate.add_argument("--iterations", type=_positive_int, help="mean-field iterations")
    calibrate.add_argument("--unary-scale", type=_positive_float, help="s in U = -s * similarity")
    calibrate.add_argument("--max-evaluations", type=_positive_int, default=200)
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
    calibrate.set_defaults(handler=_cmd_calibrate)

    train = commands.add_parser(
        "train",
        help="train MC-CNN + CRF end to end (CRF-only stage, then joint)",
        description="Stage 1 trains the CRF with MC-CNN frozen (Adagrad, lr 0.1), stage 2 both "
        "jointly; random crops, validation every epoch, atomic resumable checkpoints in "
        "--output/{crf,joint}, CSV logs; writes --output/model.safetensors. Launch with torchrun "
        "for DDP.",
    )
    _add_training_data_options(train, split="train", validation=True)
    train.add_argument("--weights", default="mccnn-fast-kitti2012", help="MC-CNN to start from")
    train.add_argument("--crf-config", help="initial CRF config JSON (e.g. from calibrate)")
    train.add_argument("--loss", choices=("pl", "ce", "tolerance"), default="pl")
    train.add_argument("--entropy-weight", type=float, default=0.1)
    train.add_argument("--crf-epochs", type=int, default=30)
    train.add_argument("--joint-epochs", type=int, default=50)
    train.add_argument("--crf-learning-rate", type=_positive_float, default=0.1)
    train.add_argument("--cnn-learning-rate", type=_positive_float, default=1e-3)
    train.add_argument("--crop", type=_size, default=(256, 512), help="HEIGHTxWIDTH crops")
    train.add_argument("--batch-size", type=_positive_int, default=1)
    train.add_argument("--max-steps", type=_positive_int, help="stop after N steps per stage")
    train.add_argument("--checkpoint-every", type=_positive_int, default=50)
    train.add_argument("--output", default="runs/crf", help="output folder")
    train.add_argument("--resume", action="store_true", help="continue an interrupted run")
    train.set_defaults(handler=_cmd_train)

    train_mccnn = commands.add_parser(
        "train-mccnn",
        help="train the MC-CNN fast network on patches (hinge loss, the original recipe)",
        description="Hinge loss (margin 0.2) on cosine similarities of positive/negative patch "
        "pairs, the original offsets and augmentation per dataset kind, SGD 0.002 momentum 0.9, "
        "lr / 10 from epoch 12; atomic checkpoints beside --output, --resume. Writes a "
        "safetensors file for --weights.",
    )
    _add_training_data_options(train_mccnn, split=None, validation=False)
    train_mccnn.add_argument(
        "--kind", choices=("kitti", "middlebury"), default="kitti", help="offsets/augmentation"
    )
    train_mccnn.add_argument("--layers", type=_positive_int, default=4, help="4 KITTI, 5 Mb")
    train_mccnn.add_argument("--no-augment", action="store_true")
    train_mccnn.add_argument("--epochs", type=_positive_int, default=14)
    train_mccnn.add_argument("--steps-per-epoch", type=_positive_int, default=1000)
    train_mccnn.add_argument("--checkpoint-every", type=_positive_int, default=500)
    train_mccnn.add_argument("--max-steps", type=_positive_int)
    _add_device_option(train_mccnn)
    train_mccnn.add_argument("--output", default="mccnn-trained.safetensors")
    train_mccnn.add_argument("--resume", action="store_true")
    train_mccnn.set_defaults(handler=_cmd_train_mccnn)

    train_dispnet = commands.add_parser(
        "train-dispnet",
        help="train DispNetCorr1D (multi-scale L1) on crops of a dataset",
        description="Adam, random crops, validation every epoch, atomic resumable checkpoints in "
        "--output; writes --output/dispnet.safetensors (the dispnet pipeline's --weights). "
        "Launch with torchrun for DDP.",
    )
    _add_training_data_options(train_dispnet, split="train", validation=True)
    train_dispnet.add_argument(
        "--width", type=_positive_float, default=1.0, help="channel multiplier (1.0 = the paper's)"
    )
    train_dispnet.add_argument("--epochs", type=_positive_int, default=100)
    train_dispnet.add_argument("--batch-size", type=_positive_int, default=4)
    train_dispnet.add_argument("--crop", type=_size, default=(384, 768))
    train_dispnet.add_argument("--learning-rate", type=_positive_float, default=1e-4)
    train_dispnet.add_argument("--max-steps", type=_positive_int)
    train_dispnet.add_argument("--checkpoint-every", type=_positive_int, default=500)
    train_dispnet.add_argument("--output", default="runs/dispnet", help="output folder")
    train_dispnet.add_argument("--resume", action="store_true")
    train_dispnet.set_defaults(handler=_cmd_train_dispnet)

    table = commands.add_parser(
        "table",
        help="the paper's Table 1 on a dataset: every pipeline, with and without post-processing",
        description="Runs MC-CNN-SGM, MC-CNN-CRF, MC-CNN-CRF-SGM (with and without "
        "post-processing), DispNetCorr1D, OpenCV StereoSGBM and the census baseline (those "
        "installed) on the same pairs; writes table.md, table.csv, table.json, report.html. A "
        "pair that cannot be read or that a row refuses is left out of every row, listed at the "
        "end and in table.md/table.json; the exit status is then 1.",
    )
    table.add_argument("--dataset", required=True, help="dataset name, e.g. kitti2015, folder")
    table.add_argument("--root", help="dataset root folder (not needed for synthetic)")
    table.add_argument("--split", help="split name (train, val, all) or a split file")
    table.add_argument(
        "--max-disparity", type=_positive_int, help="labels per pair (default: the dataset's)"
    )
    table.add_argument("--output", default="table-output", help="output folder")
    table.add_argument(
        "--pipelines", help="comma-separated subset of pipeline names, e.g. sgm,crf,opencv-sgbm"
    )
    table.add_argument(
        "--weights", help="MC-CNN (or trained MC-CNN + CRF) weights of the MC-CNN pipelines"
    )
    table.add_argument(
        "--dispnet-weights", help="DispNetCorr1D weights file (default: the packaged network)"
    )
    table.add_argument("--preset", help="SGM / post-processing preset (default: by weights)")
    table.add_argument(
        "--subpixel",
        choices=("sgm-window", "cost-parabola", "parabola", "expectation", "q-parabola", "none"),
        help="sub-pixel read-out of the crf and crf-sgm rows (default: the pipelines' own; "
        "docs/crf.md 'Sub-pixel read-outs')",
    )
    _add_device_option(table)
    table.set_defaults(handler=_cmd_table)

    plot = commands.add_parser(
        "plot",
        help="figures of a CRF: compatibility heat map, kernel weights, training curves",
        description="Writes compatibility.png (mu as a heat map, the paper's Figure 2) and "
        "kernel_weights.png of a trained CRF (--weights) or of the initial CRF for N labels "
        "(--labels), and training_curves.png from a training run's log.csv (--log).",
    )
    plot.add_argument("--weights", help="a trained MC-CNN + CRF file (crfstereo train)")
    plot.add_argument("--labels", type=_positive_int, help="initial CRF with N labels instead")
    plot.add_argument("--crf-config", help="CRF config JSON for --labels (default: packaged)")
    plot.add_argument("--log", help="log.csv of a training run")
    plot.add_argument("--output", default="figures", help="output folder")
    plot.set_defaults(handler=_cmd_plot)

    bench = commands.add_parser(
        "bench", help="time the CRF, SGM or a whole pipeline and print the results"
    )
    bench_targets = bench.add_subparsers(dest="target", required=True, metavar="TARGET")
    bench_crf = bench_targets.add_parser(
        "crf",
        help="mean-field CRF vs pydensecrf2",
        description="Time mean-field inference (both kernels, seeded random unaries) against "
        "pydensecrf2 on the same inputs, each in a fresh process (peak memory = its max RSS); "
        "the forward includes building the lattice; correctness is checked after timing.",
    )
    bench_crf.add_argument("--height", type=_positive_int, default=375, help="image height")
    bench_crf.add_argument("--width", type=_positive_int, default=1242, help="image width")
    bench_crf.add_argument("--labels", type=_positive_int, default=228, help="labels D")
    bench_crf.add_argument(
        "--iterations", type=_positive_int, default=5, help="mean-field iterations"
    )
    bench_crf.add_argument(
        "--image",
        help="image driving the appearance kernel, resized (default: skimage's motorcycle)",
    )
    bench_crf.add_argument(
        "--config",
        choices=("paper", "shipped"),
        default="paper",
        help="widths and weights: the paper's, or the packaged calibrated CRF "
        "(weights/crf-default.json); pydensecrf2 gets the same",
    )
    bench_crf.add_argument(
        "--engine",
        choices=("auto", "numba", "torch"),
        default="auto",
        help="lattice engine (auto: compiled Numba kernels on the CPU, PyTorch on CUDA)",
    )
    bench_crf.add_argument(
        "--bilateral-filter",
        help="appearance filter name (default: the configuration's: permutohedral-onepass "
        "for paper; for shipped, permutohedral with the buffers of crfstereo "
        "--lattice-buffers, as the pipelines run it: permutohedral-fp16 on the CPU by default)",
    )
    bench_crf.add_argument(
        "--unary-layout",
        choices=("pixel-major", "label-major"),
        default="pixel-major",
        help="memory order of our (1, D, H, W) unary, made before timing: pixel-major (each "
        "pixel's labels side by side, as MC-CNN's cost reaches the CRF in the pipelines that "
        "compute both views' costs; default) or label-major (NCHW); pydensecrf2 always "
        "gets its own (D, H*W)",
    )
    bench_crf.add_argument("--device", default="cpu", help="cpu or cuda")
    bench_crf.add_argument(
        "--no-backward",
        action="store_true",
        help="time the forward only (the backward, sum(q * r) to the unary, takes longer)",
    )
    bench_sgm = bench_targets.add_parser("sgm", help="SGM vs libsgm")
    bench_sgm.add_argument("--height", type=_positive_int, default=375)
    bench_sgm.add_argument("--width", type=_positive_int, default=1242)
    bench_sgm.add_argument("--disparities", type=_positive_int, default=228)
    bench_sgm.add_argument("--directions", type=int, choices=(4, 8), default=8)
    bench_sgm.add_argument(
        "--engine",
        choices=("auto", "numba", "torch"),
        default="auto",
        help="SGM scan to time (default auto: numba on CPU); with numba, the torch scan's "
        "result is compared after the timing",
    )
    bench_pipeline = bench_targets.add_parser(
        "pipeline",
        help="per-stage seconds (cost, CRF, SGM, post-processing) and peak memory of one pair",
        description="Runs the pipeline once untimed (weights, compilation), then --repeats "
        "timed runs; prints the median seconds of every stage (with the CRF's own parts as "
        "crf/filter_build, crf/lattice, crf/separable, crf/softmax, crf/output) and the peak "
        "resident memory.",
    )
    bench_pipeline.add_argument("left", help="left image")
    bench_pipeline.add_argument("right", help="right image")
    bench_pipeline.add_argument("--pipeline", default="sgm", help="pipeline name (default sgm)")
    bench_pipeline.add_argument(
        "--max-disparity", type=_positive_int, required=True, help="number of labels D"
    )
    bench_pipeline.add_argument("--weights", help="MC-CNN weights: a registered name or a path")
    bench_pipeline.add_argument("--preset", help="SGM / post-processing parameter set")
    bench_pipeline.add_argument(
        "--post", action=argparse.BooleanOptionalAction, default=True, help="post-processing"
    )
    bench_pipeline.add_argument("--device", help="torch device (default: cuda if available)")
    bench_pipeline.add_argument(
        "--engine",
        choices=("auto", "numba", "torch"),
        help="engine of SGM and the compiled post-processing stages (default: the pipeline's, "
        "auto); torch times the PyTorch reference implementations",
    )
    for target in (bench_crf, bench_sgm, bench_pipeline):
        target.add_argument(
            "--repeats",
            type=_positive_int,
            default=1 if target is bench_pipeline else 3,
            help="timed runs; the median is reported",
        )
        if target is not bench_pipeline:
            target.add_argument("--no-peer", action="store_true", help="skip the external peer")
        if target is not bench_crf:
            target.add_argument(
                "--competing-load",
                type=_non_negative_int,
                default=0,
                metavar="N",
                help="run N CPU-bound busy-loop processes beside the timed runs (default 0)",
            )
        target.add_argument("--json", action="store_true", help="print JSON")
    bench.set_defaults(handler=_cmd_bench)
    return parser


# Commands that run no compiled kernel: they need not import Numba for the compilation notice.
_COMMANDS_WITHOUT_KERNELS = ("score", "evaluate", "plot")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from crfstereo.runtime import set_lattice_buffers, set_num_threads

    set_num_threads(args.threads)
    set_lattice_buffers(args.lattice_buffers)
    if args.command not in _COMMANDS_WITHOUT_KERNELS:
        from crfstereo.runtime import announce_first_compilation

        announce_first_compilation()  # one line before a cold cache's compilation wait
    if args.reuse_memory:
        from crfstereo.runtime import reuse_freed_memory

        if not reuse_freed_memory():
            print(
                "crfstereo: note: --reuse-memory needs Linux with glibc; ignored", file=sys.stderr
            )
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        # Ctrl-C: files are written atomically, so a rerun continues (predict --dataset).
        print("crfstereo: interrupted", file=sys.stderr)
        return 130
    except InputError as error:
        print(f"crfstereo: error: {error}", file=sys.stderr)
        return 2
    except (FileExistsError, NotADirectoryError) as error:
        # mkdir where a file is in the way (e.g. --output FILE/x.pfm, --output FILE for a folder)
        print(
            f"crfstereo: error: cannot create the folder '{error.filename}': a file of that name "
            "(or above it) is in the way; fix by choosing another output path",
            file=sys.stderr,
        )
        return 2
    except OSError as error:
        if error.filename is None:
            raise
        print(f"crfstereo: error: {error.strerror}: '{error.filename}'", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
