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


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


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
    mean = report["mean_over_images"]
    print(
        f"mean over {len(report['pairs'])} images: bad1 {mean['bad1']:.2f} %  "
        f"bad3 {mean['bad3']:.2f} %  D1 {mean['d1']:.2f} %  EPE {mean['epe']:.3f} px"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from crfstereo.predict import PredictConfig, predict_files

    config = PredictConfig(
        pipeline=args.pipeline,
        max_disparity=args.max_disparity,
        weights=args.weights,
        preset=args.preset,
        post=args.post,
        device=args.device,
    )
    disparity = predict_files(
        args.left, args.right, args.output, config=config, color_path=args.color
    )
    print(
        f"wrote {args.output} ({disparity.shape[1]}x{disparity.shape[0]}, pipeline "
        f"{args.pipeline}, disparity {disparity.min():.2f}..{disparity.max():.2f} px)"
    )
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from crfstereo.demo import DemoConfig, run_demo

    rows = run_demo(DemoConfig(output=Path(args.output), pipeline=args.pipeline))
    print("Middlebury 2014 Motorcycle (skimage.data.stereo_motorcycle), 70 labels:")
    print(f"{'pipeline':<10} {'bad1 %':>8} {'bad3 %':>8} {'EPE px':>8} {'seconds':>8}")
    for row in rows:
        print(
            f"{row['pipeline']:<10} {row['bad1']:>8.2f} {row['bad3']:>8.2f} "
            f"{row['epe']:>8.3f} {row['seconds']:>8.1f}"
        )
    print(f"wrote disparity.pfm, disparity.png, error.png to {args.output}/")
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
            compare_pydensecrf=not args.no_peer,
        )
    else:
        from crfstereo.sgm.benchmark import benchmark_sgm

        result = benchmark_sgm(
            height=args.height,
            width=args.width,
            num_disparities=args.disparities,
            directions=args.directions,
            repeats=args.repeats,
            compare_libsgm=not args.no_peer,
        )
    if args.json:
        _print_json(result)
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


def _cmd_table(args: argparse.Namespace) -> int:
    from crfstereo.data import build_dataset
    from crfstereo.table import run_table

    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)
    pipelines = args.pipelines.split(",") if args.pipelines else None
    result = run_table(
        dataset,
        output=args.output,
        pipelines=pipelines,
        max_disparity=args.max_disparity,
        device=args.device,
    )
    print((Path(args.output) / "table.md").read_text(), end="")
    print(
        f"wrote table.md, table.csv, table.json, report.html to {args.output}/ "
        f"({len(result.pairs)} pairs)"
    )
    return 0


# --- parser ----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from crfstereo import __version__

    parser = argparse.ArgumentParser(
        prog="crfstereo",
        description="Deep stereo matching with dense CRF priors: MC-CNN cost, dense CRF, SGM.",
    )
    parser.add_argument("--version", action="version", version=f"crfstereo {__version__}")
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
        "'/' as '_', or its last component) over every pair of a dataset.",
    )
    evaluate.add_argument("--dataset", required=True, help="dataset name, e.g. kitti2015")
    evaluate.add_argument("--root", required=True, help="dataset root folder")
    evaluate.add_argument("--predictions", required=True, help="folder of predicted maps")
    evaluate.add_argument("--split", help="split name (train, val, all) or a split file")
    evaluate.add_argument("--json", metavar="OUT", help="write per-pair and mean scores here")
    evaluate.set_defaults(handler=_cmd_evaluate)

    predict = commands.add_parser(
        "predict",
        help="compute a disparity map for a rectified stereo pair",
        description="Writes a left-referenced disparity map (x_right = x_left - d): PFM float32 "
        "or KITTI 16-bit PNG, chosen by the output suffix.",
    )
    predict.add_argument("left", help="left image")
    predict.add_argument("right", help="right image")
    predict.add_argument("--output", required=True, help="OUT.pfm or OUT.png")
    predict.add_argument(
        "--max-disparity",
        type=_positive_int,
        default=128,
        help="number of disparity labels D, searching 0..D-1 (default 128)",
    )
    predict.add_argument("--pipeline", default="wta", help="pipeline name (default wta)")
    predict.add_argument("--weights", help="MC-CNN weights: a registered name or a path")
    predict.add_argument("--preset", help="SGM / post-processing parameter set")
    predict.add_argument(
        "--post",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="MC-CNN post-processing (default on; ignored by pipelines without it)",
    )
    predict.add_argument("--color", metavar="OUT.png", help="also write a colour-mapped PNG")
    predict.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    predict.set_defaults(handler=_cmd_predict)

    demo = commands.add_parser(
        "demo", help="run the best pipeline on the embedded Middlebury Motorcycle pair"
    )
    demo.add_argument("--output", default="demo-output", help="output folder")
    demo.add_argument("--pipeline", help="main pipeline (default: the best available)")
    demo.set_defaults(handler=_cmd_demo)

    table = commands.add_parser(
        "table",
        help="the paper's Table 1 on a dataset: every pipeline, with and without post-processing",
        description="Runs MC-CNN-SGM, MC-CNN-CRF, MC-CNN-CRF-SGM (with and without "
        "post-processing), DispNetCorr1D, OpenCV StereoSGBM and the census baseline (those "
        "installed) on the same pairs; writes table.md, table.csv, table.json, report.html.",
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
    table.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    table.set_defaults(handler=_cmd_table)

    bench = commands.add_parser("bench", help="time the CRF or SGM and print JSON")
    bench_targets = bench.add_subparsers(dest="target", required=True, metavar="TARGET")
    bench_crf = bench_targets.add_parser("crf", help="mean-field CRF vs pydensecrf2")
    bench_crf.add_argument("--height", type=_positive_int, default=375)
    bench_crf.add_argument("--width", type=_positive_int, default=1242)
    bench_crf.add_argument("--labels", type=_positive_int, default=228)
    bench_crf.add_argument("--iterations", type=_positive_int, default=5)
    bench_crf.add_argument("--image", help="image driving the appearance kernel (resized)")
    bench_sgm = bench_targets.add_parser("sgm", help="SGM vs libsgm")
    bench_sgm.add_argument("--height", type=_positive_int, default=375)
    bench_sgm.add_argument("--width", type=_positive_int, default=1242)
    bench_sgm.add_argument("--disparities", type=_positive_int, default=228)
    bench_sgm.add_argument("--directions", type=int, choices=(4, 8), default=8)
    for target in (bench_crf, bench_sgm):
        target.add_argument("--repeats", type=_positive_int, default=3)
        target.add_argument("--no-peer", action="store_true", help="skip the external peer")
        target.add_argument("--json", action="store_true", help="print JSON")
    bench.set_defaults(handler=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except InputError as error:
        print(f"crfstereo: error: {error}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as error:
        print(f"crfstereo: error: {error.strerror}: '{error.filename}'", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
