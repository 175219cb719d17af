"""Benchmark: the Numba separable smoothness message, this code against the kernel it replaced.

    flock /tmp/crfstereo-bench.lock python benchmarks/bench_separable.py \\
        [--height 375 --width 1242 --labels 228 --theta 2.13] [--repeats 7] [--threads N] \\
        [--strip 0] [--overwrite] [--output benchmarks/results/separable_375x1242x228.json]

Times ``separable_message`` (``crf/_separable_numba.py``: both passes fused per column strip)
and ``_separable_message_reference`` below (a verbatim copy of the previous kernel: a horizontal
pass into a full ``(M, D)`` scratch volume, then a vertical pass over it) on the same float32
inputs: ``q`` ``(H * W, D)`` with rows summing to 1, ``scale`` in [0.5, 1.5), ``self_coefficient``
in [0, 1), the paper's smoothness width ``theta_gamma`` (2.13 px: 19 taps per axis). By default
the message is added to ``out`` (``accumulate=True``), as in ``fused_mean_field``, where the
smoothness message follows the appearance one; ``--overwrite`` times ``accumulate=False``.
The two kernels alternate within each repeat (so load from other jobs hits both alike); wall
and CPU seconds (``time.process_time``, all threads), medians, minima and the ratio of the
medians. The first call of each (JIT compile or on-disk cache load) is reported separately.
After timing: both outputs from the same ``out`` agree to 1e-5 of their largest magnitude.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
from numba import njit, prange

from _common import environment, run_benchmark


@njit(cache=True, parallel=True)
def _separable_message_reference(
    q, height, width, taps, scale, self_coefficient, label_weight, scratch, out, accumulate
):
    """The previous ``separable_message`` (before the strip fusion), kept to measure against:
    ``out (+)= label_weight * (scale * G(scale * q) - self_coefficient * q)`` with a full
    ``(M, D)`` ``scratch``."""
    M, D = q.shape
    radius = taps.shape[0] // 2
    rows = M // width  # B * H image rows
    # horizontal pass: scratch = G_x(scale * q)
    for row in prange(rows):
        for x in range(width):
            target = scratch[row * width + x]
            target[:] = 0.0
            for t in range(taps.shape[0]):
                column = x + t - radius
                if 0 <= column < width:
                    pixel = row * width + column
                    weight = taps[t] * scale[pixel]
                    source = q[pixel]
                    for label in range(D):
                        target[label] += weight * source[label]
    # vertical pass with the epilogue
    for row in prange(rows):
        image, y = row // height, row % height
        acc = np.empty(D, q.dtype)
        for x in range(width):
            acc[:] = 0.0
            for t in range(taps.shape[0]):
                line = y + t - radius
                if 0 <= line < height:
                    source = scratch[(image * height + line) * width + x]
                    for label in range(D):
                        acc[label] += taps[t] * source[label]
            pixel = row * width + x
            target = out[pixel]
            marginal = q[pixel]
            own, factor = self_coefficient[pixel], scale[pixel]
            if accumulate:
                for label in range(D):
                    target[label] += label_weight[label] * (
                        factor * acc[label] - own * marginal[label]
                    )
            else:
                for label in range(D):
                    target[label] = label_weight[label] * (
                        factor * acc[label] - own * marginal[label]
                    )


def _timed(function) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    function()
    return time.perf_counter() - wall, time.process_time() - cpu


def _summary(samples: list[tuple[float, float]]) -> dict:
    walls, cpus = [s[0] for s in samples], [s[1] for s in samples]
    return {
        "wall_s_median": statistics.median(walls),
        "wall_s_min": min(walls),
        "cpu_s_median": statistics.median(cpus),
        "wall_s": walls,
        "cpu_s": cpus,
    }


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo import runtime
    from crfstereo.crf._separable_numba import separable_message
    from crfstereo.crf.separable import SeparableGaussian

    if args.threads is not None:
        runtime.set_num_threads(args.threads)
    threads = runtime.numba_threads()
    H, W, D = args.height, args.width, args.labels
    M = H * W
    accumulate = not args.overwrite
    taps = SeparableGaussian.from_width(1, H, W, args.theta)._taps.numpy()  # float32
    generator = np.random.default_rng(0)
    q = generator.random((M, D), dtype=np.float32)
    q /= q.sum(1, keepdims=True)
    scale = generator.random(M, dtype=np.float32) + 0.5
    own = generator.random(M, dtype=np.float32)
    label_weight = np.full(D, 3.0, np.float32)
    prior = generator.standard_normal((M, D), dtype=np.float32)
    scratch = np.empty((M, D), np.float32)
    old_out, new_out = prior.copy(), prior.copy()

    def old() -> None:
        _separable_message_reference(
            q, H, W, taps, scale, own, label_weight, scratch, old_out, accumulate
        )

    def new() -> None:
        separable_message(q, H, W, taps, scale, own, label_weight, new_out, accumulate, args.strip)

    load_before = list(os.getloadavg())
    first_call = {"old_s": _timed(old)[0], "new_s": _timed(new)[0]}
    samples = {"old": [], "new": []}
    for _ in range(args.repeats):
        samples["old"].append(_timed(old))
        samples["new"].append(_timed(new))
    # correctness after timing, from the same out
    old_out[:], new_out[:] = prior, prior
    old()
    new()
    magnitude = float(np.abs(old_out).max())
    error = float(np.abs(new_out - old_out).max()) / magnitude
    assert math.isfinite(error) and error < 1e-5, f"new vs old: max relative error {error}"
    old_summary, new_summary = _summary(samples["old"]), _summary(samples["new"])
    return {
        "benchmark": "separable_message",
        "height": H,
        "width": W,
        "labels": D,
        "theta": args.theta,
        "taps": int(taps.shape[0]),
        "dtype": "float32",
        "accumulate": accumulate,
        "strip": args.strip,
        "repeats": args.repeats,
        "numba_threads": threads,
        "old": old_summary,
        "new": new_summary,
        "speedup_wall_median": old_summary["wall_s_median"] / new_summary["wall_s_median"],
        "speedup_cpu_median": old_summary["cpu_s_median"] / new_summary["cpu_s_median"],
        "first_call_s": first_call,
        "checks": {"max_relative_error_new_vs_old": error, "bound": 1e-5},
        "load_average_before_1_5_15min": load_before,
        "numba": __import__("numba").__version__,
        "numpy": np.__version__,
        **environment(torch, torch.device("cpu")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--labels", type=int, default=228)
    parser.add_argument("--theta", type=float, default=2.13, help="smoothness width (px)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=None, help="default: the cores we may use")
    parser.add_argument("--strip", type=int, default=0, help="pixels per strip (0: automatic)")
    parser.add_argument("--overwrite", action="store_true", help="time accumulate=False")
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
