"""Benchmark: one mean-field message of the lattice with float32, bfloat16 and float16 buffers,
on the same image, in the same process: time and error against float64.

    python benchmarks/bench_lattice_storage.py \\
        --image ../shared/data/kitti2015/training/image_2/000000_10.png \\
        [--height 188 --width 621] [--repeats 5] [--output result.json]

For the paper's one-pass appearance lattice and the shipped CRF's symmetrised one, on the image
resized to H x W (375 x 1242), one ``NumbaLattice`` per storage is built from the same features
and runs one mean-field message (splat, blur, fused slice: ``NumbaLattice.message``) of
``(N, 228)`` float32 marginals (softmax rows of N(0, 8^2) logits, seeded) per round, the
storages alternating; the first round (compilation, fresh buffers) is not kept, medians over
``--repeats`` rounds. The float16 lattice gets ``value_bound=1`` as mean field gives it. After
timing, each storage's message is compared with a float64 lattice's: the largest and the RMS
error relative to the largest and the RMS value; the benchmark fails if any message is not
finite, if float32's error exceeds 1e-5, or bfloat16's / float16's 1e-2 / 2e-3.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import (
    add_lattice_image_arguments,
    lattice_cases,
    lattice_record,
    message_inputs,
    run_benchmark,
)

STORAGES = ("native", "bfloat16", "float16")
_BOUNDS = {"native": 1e-5, "bfloat16": 1e-2, "float16": 2e-3}


def _worker(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from crfstereo.crf import _permutohedral_numba as numba_kernels
    from crfstereo.runtime import numba_threads

    D, H, W = 228, args.height, args.width
    image, _, own, label_weight = message_inputs(args, D)
    logits = np.random.default_rng(1).normal(0.0, 8.0, (H * W, D))
    q = np.exp(logits - logits.max(axis=1, keepdims=True))
    q = (q / q.sum(axis=1, keepdims=True)).astype(np.float32)
    numba_threads()
    record = {"pixels": H * W, "storages": list(STORAGES), "cases": {}}
    for name, symmetric, positions, scale in lattice_cases(image):

        def lattice(weight_dtype, storage, positions=positions, scale=scale, symmetric=symmetric):
            return numba_kernels.NumbaLattice(
                positions, scale, positions.shape[0], symmetric=symmetric,
                weight_dtype=weight_dtype, storage=storage, block_channels=None, width=W,
            )  # fmt: skip

        exact = np.zeros((H * W, D))
        lattice(np.float64, "native").message(
            q.astype(np.float64), exact, own.astype(np.float64), label_weight.astype(np.float64),
            accumulate=False,
        )  # fmt: skip
        lattices = {storage: lattice(np.float32, storage) for storage in STORAGES}
        outs = {storage: np.zeros((H * W, D), np.float32) for storage in STORAGES}
        seconds = {storage: [] for storage in STORAGES}
        for _ in range(args.repeats + 1):
            for storage in STORAGES:
                bound = 1.0 if storage == "float16" else None
                start = time.perf_counter()
                lattices[storage].message(
                    q, outs[storage], own, label_weight, accumulate=False, value_bound=bound
                )
                seconds[storage].append(time.perf_counter() - start)
        largest, rms = float(np.abs(exact).max()), float(np.sqrt(np.mean(exact**2)))
        case = {"vertices": lattices["native"].num_vertices, "symmetric": symmetric}
        for storage in STORAGES:
            error = np.abs(outs[storage] - exact)
            max_error = float(error.max()) / largest
            if not np.isfinite(outs[storage]).all() or max_error > _BOUNDS[storage]:
                raise SystemExit(f"{name} {storage}: max error {max_error:.3g} of the largest")
            case[storage] = {
                "message_seconds": seconds[storage][1:],
                "message_median_s": statistics.median(seconds[storage][1:]),
                "max_error_of_largest": max_error,
                "rms_error_of_rms": float(np.sqrt(np.mean(error**2))) / rms,
            }
        native = case["native"]["message_median_s"]
        for storage in STORAGES[1:]:
            case[storage]["median_over_float32"] = case[storage]["message_median_s"] / native
        record["cases"][name] = case
    return lattice_record(record, args, D, torch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_lattice_image_arguments(parser)
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
