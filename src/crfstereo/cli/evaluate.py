"""``crfstereo score``, ``evaluate`` and ``table``: scores of maps, of a folder of maps, and the
paper's Table 1 on a dataset."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from crfstereo.cli import _options
from crfstereo.cli._options import positive_float, positive_int

__all__ = ["COMMANDS"]


def _cmd_score(args: argparse.Namespace) -> int:
    """score one predicted disparity map against ground truth

    Score a disparity map. Formats: PFM; 16-bit PNG = KITTI (value/256, 0 = invalid); 8-bit PNG
    divided by --gt-scale. Zero or non-finite GT is invalid.
    """
    from crfstereo.evaluation import score_files

    scores = score_files(
        args.prediction, args.ground_truth, gt_scale=args.gt_scale, max_disparity=None
    )
    if args.json:
        _options.print_json(scores)
    else:
        print(
            "bad1 {bad1:.2f} %  bad2 {bad2:.2f} %  bad3 {bad3:.2f} %  D1 {d1:.2f} %  "
            "EPE {epe:.3f} px  density {density:.2f} %".format(**scores)
        )
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    """score a folder of predictions over a dataset

    Score DIR/NAME.(pfm|png) predictions (NAME = the pair's name, its name with '/' as '_', or its
    last component; also DIR/disp_0/, KITTI's layout) over every pair of a dataset. Pairs that
    cannot be scored (unreadable, no or a wrong-size prediction) are listed at the end and left out
    of the means; the exit status is then 1.
    """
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


def _cmd_table(args: argparse.Namespace) -> int:
    """the paper's Table 1 on a dataset: every pipeline, with and without post-processing

    Runs MC-CNN-SGM, MC-CNN-CRF, MC-CNN-CRF-SGM (with and without post-processing), DispNetCorr1D,
    OpenCV StereoSGBM and the census baseline (those installed) on the same pairs; writes table.md,
    table.csv, table.json, report.html. A pair that cannot be read or that a row refuses is left out
    of every row, listed at the end and in table.md/table.json; the exit status is then 1.
    """
    from crfstereo.data import build_dataset
    from crfstereo.runtime.devices import resolve_device
    from crfstereo.table import run_table

    resolve_device(args.device)  # fail on an unusable --device before reading the dataset
    options = {"split": args.split} if args.split else {}
    dataset = build_dataset(args.dataset, args.root, **options)
    pipelines = args.pipelines.split(",") if args.pipelines else None
    result = run_table(
        dataset,
        pipelines=pipelines,
        **_options.passed(
            args, "output max_disparity device weights preset subpixel dispnet_weights"
        ),
    )
    print((Path(args.output) / "table.md").read_text(), end="")
    _options.print_failures(result.failed, "skipped pair")
    print(
        f"wrote table.md, table.csv, table.json, report.html to {args.output}/ "
        f"({len(result.pairs)} pairs"
        + (f", {len(result.failed)} failed and not counted)" if result.failed else ")")
    )
    return 1 if result.failed else 0


# --- parsers ---------------------------------------------------------------------------------


def add_score(commands) -> None:
    score = _options.add_command(commands, "score", _cmd_score)
    score.add_argument("--prediction", required=True, help="predicted disparity (PFM or PNG)")
    score.add_argument("--ground-truth", required=True, help="ground-truth disparity")
    score.add_argument(
        "--gt-scale", type=positive_float, help="divisor for 8-bit PNG disparities (e.g. 4)"
    )
    score.add_argument(
        "--json", action="store_true", help="print bad1, bad2, bad3, d1, epe, density as JSON"
    )


def add_evaluate(commands) -> None:
    evaluate = _options.add_command(commands, "evaluate", _cmd_evaluate)
    evaluate.add_argument("--dataset", required=True, help="dataset name, e.g. kitti2015")
    evaluate.add_argument("--root", required=True, help="dataset root folder")
    evaluate.add_argument("--predictions", required=True, help="folder of predicted maps")
    evaluate.add_argument("--split", help="split name (train, val, all) or a split file")
    evaluate.add_argument("--json", metavar="OUT", help="write per-pair and mean scores here")


def add_table(commands) -> None:
    table = _options.add_command(commands, "table", _cmd_table)
    table.add_argument("--dataset", required=True, help="dataset name, e.g. kitti2015, folder")
    table.add_argument("--root", help="dataset root folder (not needed for synthetic)")
    table.add_argument("--split", help="split name (train, val, all) or a split file")
    table.add_argument(
        "--max-disparity", type=positive_int, help="labels per pair (default: the dataset's)"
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
    _options.add_device_option(table)


#: The commands of this family: name -> the function adding its subparser.
COMMANDS = {
    "score": add_score,
    "evaluate": add_evaluate,
    "table": add_table,
}
