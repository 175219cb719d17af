"""``crfstereo demo`` and ``plot``: the embedded pair's run with its scores, and a CRF's figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from crfstereo.cli import _options
from crfstereo.cli._options import positive_int
from crfstereo.errors import InputError

__all__ = ["COMMANDS"]


def _cmd_demo(args: argparse.Namespace) -> int:
    """run the best pipeline on the embedded Middlebury Motorcycle pair"""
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


def _cmd_plot(args: argparse.Namespace) -> int:
    """figures of a CRF: compatibility heat map, kernel weights, training curves

    Writes compatibility.png (mu as a heat map, the paper's Figure 2) and kernel_weights.png of a
    trained CRF (--weights) or of the initial CRF for N labels (--labels), and training_curves.png
    from a training run's log.csv (--log).
    """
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


# --- parsers ---------------------------------------------------------------------------------


def add_demo(commands) -> None:
    demo = _options.add_command(commands, "demo", _cmd_demo)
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


def add_plot(commands) -> None:
    plot = _options.add_command(commands, "plot", _cmd_plot)
    plot.add_argument("--weights", help="a trained MC-CNN + CRF file (crfstereo train)")
    plot.add_argument("--labels", type=positive_int, help="initial CRF with N labels instead")
    plot.add_argument("--crf-config", help="CRF config JSON for --labels (default: packaged)")
    plot.add_argument("--log", help="log.csv of a training run")
    plot.add_argument("--output", default="figures", help="output folder")


#: The commands of this family: name -> the function adding its subparser.
COMMANDS = {
    "demo": add_demo,
    "plot": add_plot,
}
