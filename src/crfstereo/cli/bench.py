"""``crfstereo bench crf|sgm|pipeline``: timings against the peers, and per-stage seconds of a
pipeline."""

from __future__ import annotations

import argparse

from crfstereo.cli import _options
from crfstereo.cli._options import non_negative_int, positive_int

__all__ = ["COMMANDS"]


def _cmd_bench(args: argparse.Namespace) -> int:
    """time the CRF, SGM or a whole pipeline and print the results"""
    if args.target == "crf":
        from crfstereo.crf.benchmark import benchmark_crf

        result = benchmark_crf(
            num_labels=args.labels,
            num_iterations=args.iterations,
            backward=not args.no_backward,
            compare_pydensecrf=not args.no_peer,
            # threads: crfstereo --threads N reaches the benchmark's children
            **_options.passed(
                args,
                "height width image repeats reuse_memory config engine bilateral_filter "
                "unary_layout lattice_buffers device threads",
            ),
        )
    elif args.target == "sgm":
        from crfstereo.sgm.benchmark import benchmark_sgm

        result = benchmark_sgm(
            num_disparities=args.disparities,
            compare_libsgm=not args.no_peer,
            competing_processes=args.competing_load,
            **_options.passed(args, "height width directions repeats engine"),
        )
    else:
        from crfstereo.runtime.benchmarking import benchmark_pipeline

        result = benchmark_pipeline(
            args.pipeline,
            args.left,
            args.right,
            competing_processes=args.competing_load,
            **_options.passed(args, "max_disparity weights preset post repeats device engine"),
        )
    if args.json:
        _options.print_json(result)
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


# --- parsers ---------------------------------------------------------------------------------


def _add_engine_option(target, help: str, *, default: str | None = "auto") -> None:
    target.add_argument("--engine", choices=("auto", "numba", "torch"), default=default, help=help)


def add_bench(commands) -> None:
    bench = _options.add_command(commands, "bench", _cmd_bench)
    bench_targets = bench.add_subparsers(dest="target", required=True, metavar="TARGET")
    bench_crf = bench_targets.add_parser(
        "crf",
        help="mean-field CRF vs pydensecrf2",
        description="Time mean-field inference (both kernels, seeded random unaries) against "
        "pydensecrf2 on the same inputs, each in a fresh process (peak memory = its max RSS); "
        "the forward includes building the lattice; correctness is checked after timing.",
    )
    bench_crf.add_argument("--height", type=positive_int, default=375, help="image height")
    bench_crf.add_argument("--width", type=positive_int, default=1242, help="image width")
    bench_crf.add_argument("--labels", type=positive_int, default=228, help="labels D")
    bench_crf.add_argument(
        "--iterations", type=positive_int, default=5, help="mean-field iterations"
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
    _add_engine_option(
        bench_crf, "lattice engine (auto: compiled Numba kernels on the CPU, PyTorch on CUDA)"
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
    bench_sgm.add_argument("--height", type=positive_int, default=375)
    bench_sgm.add_argument("--width", type=positive_int, default=1242)
    bench_sgm.add_argument("--disparities", type=positive_int, default=228)
    bench_sgm.add_argument("--directions", type=int, choices=(4, 8), default=8)
    _add_engine_option(
        bench_sgm,
        "SGM scan to time (default auto: numba on CPU); with numba, the torch scan's result is "
        "compared after the timing",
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
        "--max-disparity", type=positive_int, required=True, help="number of labels D"
    )
    bench_pipeline.add_argument("--weights", help="MC-CNN weights: a registered name or a path")
    bench_pipeline.add_argument("--preset", help="SGM / post-processing parameter set")
    bench_pipeline.add_argument(
        "--post", action=argparse.BooleanOptionalAction, default=True, help="post-processing"
    )
    bench_pipeline.add_argument("--device", help="torch device (default: cuda if available)")
    _add_engine_option(
        bench_pipeline,
        "engine of SGM and the compiled post-processing stages (default: the pipeline's, auto); "
        "torch times the PyTorch reference implementations",
        default=None,
    )
    for target in (bench_crf, bench_sgm, bench_pipeline):
        target.add_argument(
            "--repeats",
            type=positive_int,
            default=1 if target is bench_pipeline else 3,
            help="timed runs; the median is reported",
        )
        if target is not bench_pipeline:
            target.add_argument("--no-peer", action="store_true", help="skip the external peer")
        if target is not bench_crf:
            target.add_argument(
                "--competing-load",
                type=non_negative_int,
                default=0,
                metavar="N",
                help="run N CPU-bound busy-loop processes beside the timed runs (default 0)",
            )
        target.add_argument("--json", action="store_true", help="print JSON")


#: The commands of this family: name -> the function adding its subparser.
COMMANDS = {
    "bench": add_bench,
}
