"""``crfstereo demo``, ``warmup`` and ``plot``: the embedded pair's run with its scores, compiling
its kernels ahead, and a CRF's figures."""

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
        "pipeline and that call; the first row's also loads every pipeline's compiled kernels, "
        "or on a first run compiles them, one process per core)"
    )
    print(
        f"wrote disparity.pfm, disparity.png, error.png, cloud.ply ({rows[0]['pipeline']}) and "
        f"disparity-NAME.png of the others to {args.output}/"
    )
    return 0


def _cmd_warmup(args: argparse.Namespace) -> int:
    """compile the demo's CPU kernels into Numba's cache, one process per core

    A first run compiles every Numba kernel it calls, one at a time, before it can start
    (about a minute on 2 cores); this compiles the kernels the demo's pipelines use (or those
    of --pipelines) ahead, in parallel, into Numba's on-disk cache (NUMBA_CACHE_DIR, else
    __pycache__ beside the sources), which later runs load. crfstereo demo does the same by
    itself. With a warm cache it only checks the cache.
    """
    from crfstereo.runtime.warmup import compile_kernels, demo_kernels

    pipelines = [name for name in args.pipelines.split(",") if name] or None
    report = compile_kernels(demo_kernels(pipelines), workers=args.workers)
    if report.kernels == 0:
        print("no kernel to compile (Numba is not installed, or no listed kernel matches)")
        return 0
    print(
        f"{report.compiled} kernels compiled, {report.loaded} already in the cache, in "
        f"{report.seconds:.1f} s with {report.processes} process"
        f"{'es' if report.processes > 1 else ''}"
    )
    for line in report.skipped:
        print(f"skipped (compiles at its first call): {line}")
    if report.failed_helpers:
        print(f"crfstereo: error: {report.failed_helpers} helper process(es) failed (see above)")
        return 1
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


def add_warmup(commands) -> None:
    warmup = _options.add_command(commands, "warmup", _cmd_warmup)
    warmup.add_argument(
        "--pipelines",
        default="",
        help="comma-separated pipelines whose kernels to compile (default: all the demo's)",
    )
    warmup.add_argument(
        "--workers",
        type=positive_int,
        help="processes compiling at once (default: --threads, else the cores this process "
        "may use)",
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
    "warmup": add_warmup,
    "plot": add_plot,
}
