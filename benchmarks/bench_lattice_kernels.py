"""Benchmark: the Numba lattice kernels (splat, blur step, fused slice) against another version
of ``_permutohedral_numba.py``, on the real lattice of a KITTI-size image, in the same process.

    git show COMMIT:src/crfstereo/crf/_permutohedral_numba.py > /tmp/old_kernels.py
    python benchmarks/bench_lattice_kernels.py --old-module /tmp/old_kernels.py \\
        --image ../shared/data/kitti2015/training/image_2/000000_10.png [--repeats 5] \\
        [--output result.json]

The lattice is the paper's one-pass appearance lattice of the image resized to H x W (375 x 1242:
V ~ 1.04 M vertices), built by this checkout. Buffers as in one mean-field filtering: float32
``(V, 114)`` (the default channel block at this size before the in-place blur; one block of 228
since) and bfloat16 ``(V, 228)`` (one block);
values ``(N, 228)`` float32 uniform random. Each round times both versions alternately: the six
blur steps (seconds per step; in place along the chains since they exist, ping-pong before),
one splat and one fused slice (``slice_message``). Medians over ``--repeats`` rounds; after
timing, the outputs of both versions are compared bit for bit.
"""

from __future__ import annotations

import argparse
import inspect
import statistics
import time

from _common import add_comparison_arguments, comparison_record, load_module, run_benchmark


def _run(module, part: str, lattice, buffers, out, inputs) -> None:
    """One splat, the d + 1 blur steps (in place, or ping-pong in versions before the chains)
    or one fused slice of ``module``."""
    values, own, label_weight, half = inputs
    splatted, blurred = buffers
    points = lattice.points
    if part == "splat":
        module.splat(
            values,
            0,
            lattice.splat_rows,
            lattice.splat_entries,
            lattice.splat_weights,
            points,
            splatted,
            *((splatted[:0],) if _parameters(module.splat) == 8 else ()),  # no copy
        )
    elif part == "blur" and hasattr(module, "blur_chains"):
        # since the blur runs in place along the lattice's chains
        for direction in range(points):
            module.blur_chains(splatted, *lattice.chains[direction], half)
    elif part == "blur":
        # since the symmetrised blur's mean moved into its last step, blur_step takes the
        # other order's buffer (none here) and the slice takes one buffer and no factor
        other = (splatted[:0],) if _parameters(module.blur_step) == 6 else ()
        for direction in range(points):
            source, target = (splatted, blurred) if direction % 2 == 0 else (blurred, splatted)
            module.blur_step(source, lattice.neighbours, direction, half, *other, target)
    else:
        # 12 parameters: two buffers and a factor; 11: one buffer and the pixel order (since
        # the tile-ordered vertices); 10: one buffer, row-major
        count = _parameters(module.slice_message)
        blurred_rows = (splatted, splatted[:0]) if count == 12 else (splatted,)
        common = (lattice.vertex_of, lattice.slice_weights, points)
        extra = {12: (half,), 11: (lattice.order,)}.get(count, ())
        module.slice_message(
            *blurred_rows, *common, *extra, out, 0, values, own, label_weight, False
        )


def _parameters(kernel) -> int:
    return len(inspect.signature(kernel.py_func).parameters)


def _worker(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from crfstereo.crf import _permutohedral_numba as new
    from crfstereo.crf.benchmark import PAPER, load_benchmark_image
    from crfstereo.crf.mean_field import appearance_features
    from crfstereo.crf.permutohedral import PermutohedralLattice
    from crfstereo.runtime import numba_threads

    old = load_module(args.old_module, "old_permutohedral_kernels")
    D, H, W = 228, args.height, args.width
    rgb = load_benchmark_image(args.image, H, W)
    image = torch.from_numpy(np.array(rgb)).permute(2, 0, 1)[None].float() / 255.0
    features = appearance_features(
        image, theta_alpha=PAPER["theta_alpha"], theta_beta=PAPER["theta_beta"]
    )
    lattice = PermutohedralLattice(features, engine="numba", symmetric=False)._numba
    V, M, points = lattice.num_vertices, H * W, lattice.points
    rng = np.random.default_rng(0)
    values = rng.random((M, D), dtype=np.float32)
    own = rng.random(M, dtype=np.float32)
    label_weight = rng.random(D, dtype=np.float32)
    inputs = (values, own, label_weight, np.float32(0.5))
    numba_threads()
    record = {"vertices": V, "pixels": M, "cases": {}}
    for name, dtype, c in [("float32_114", np.float32, 114), ("bfloat16_228", np.uint16, 228)]:
        buffers = {key: (np.empty((V, c), dtype), np.empty((V, c), dtype)) for key in "on"}
        outs = {key: np.zeros((M, D), np.float32) for key in "on"}

        times = {f"{part}_{key}": [] for part in ("splat", "blur", "slice") for key in "on"}
        for _ in range(args.repeats + 1):  # the first round compiles / loads and is not kept
            for part in ("splat", "blur", "slice"):
                for key, module in (("o", old), ("n", new)):
                    start = time.perf_counter()
                    _run(module, part, lattice, buffers[key], outs[key], inputs)
                    seconds = time.perf_counter() - start
                    times[f"{part}_{key}"].append(seconds / (points if part == "blur" else 1))
        case = {}
        for part in ("splat", "blur", "slice"):
            old_s = statistics.median(times[f"{part}_o"][1:])
            new_s = statistics.median(times[f"{part}_n"][1:])
            case[part] = {
                "old_seconds": times[f"{part}_o"][1:],
                "new_seconds": times[f"{part}_n"][1:],
                "old_median_s": old_s,
                "new_median_s": new_s,
                "new_over_old": new_s / old_s,
            }
        case["blur"]["unit"] = "seconds per blur step"
        case["identical"] = {
            # the blur's result: the splat's buffer after the d + 1 = 6 steps in both versions
            "buffers": bool(np.array_equal(buffers["o"][0], buffers["n"][0])),
            "slice": bool(np.array_equal(outs["o"], outs["n"])),
        }
        record["cases"][name] = case
    return comparison_record(record, args, D, torch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_comparison_arguments(parser)
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
