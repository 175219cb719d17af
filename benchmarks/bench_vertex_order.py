"""Benchmark: the lattice's vertices numbered (and its pixels sliced) tile by tile against
row-major, on the same image, in the same process.

    python benchmarks/bench_vertex_order.py \\
        --image ../shared/data/kitti2015/training/image_2/000000_10.png [--tiles 0 32 64] \\
        [--repeats 5] [--output result.json]

For the paper's one-pass appearance lattice and the shipped CRF's symmetrised one, on the image
resized to H x W (375 x 1242), one ``NumbaLattice`` per tile size (0: row-major) is built from
the same features; each round builds them and runs one mean-field filtering (splat, blur,
fused slice: ``NumbaLattice.message``) of ``(N, 228)`` float32 uniform random values with each,
alternately, twice per lattice: the first filtering touches the lattice's fresh value buffers
(page faults, whose cost varies by 2x from one allocation to the next on this machine), the
second runs on warm ones and is the comparison. Medians over ``--repeats`` rounds (the first
round, which compiles or loads the kernels, is not kept). After timing, every tile size's
message must equal row-major's bit for bit (the numbering moves rows in the buffers, not the
arithmetic); the benchmark fails if not.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import (
    add_lattice_image_arguments,
    float32_lattice,
    lattice_cases,
    lattice_record,
    message_inputs,
    run_benchmark,
)


def _worker(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from crfstereo.crf import _permutohedral_numba as numba_kernels
    from crfstereo.runtime import numba_threads

    D, H, W = 228, args.height, args.width
    image, q, own, label_weight = message_inputs(args, D)
    numba_threads()
    record = {"pixels": H * W, "tiles": args.tiles, "cases": {}}
    for name, symmetric, positions, scale in lattice_cases(image):
        outs = {tile: np.zeros((H * W, D), np.float32) for tile in args.tiles}
        build = {tile: [] for tile in args.tiles}
        message = {tile: [] for tile in args.tiles}
        first = {tile: [] for tile in args.tiles}
        vertices = None
        for _ in range(args.repeats + 1):
            for tile in args.tiles:
                start = time.perf_counter()
                lattice = float32_lattice(
                    numba_kernels, positions, scale, symmetric, width=W, tile=tile
                )
                build[tile].append(time.perf_counter() - start)
                for seconds in (first[tile], message[tile]):  # fresh buffers, then warm ones
                    start = time.perf_counter()
                    lattice.message(q, outs[tile], own, label_weight, accumulate=False)
                    seconds.append(time.perf_counter() - start)
                vertices = lattice.num_vertices
                del lattice
        reference = outs[args.tiles[0]]
        identical = {str(tile): bool(np.array_equal(outs[tile], reference)) for tile in args.tiles}
        if not all(identical.values()):
            raise SystemExit(f"{name}: messages differ between tile sizes: {identical}")
        record["cases"][name] = {
            "vertices": vertices,
            "symmetric": symmetric,
            "identical_to_first": identical,
            **{
                f"tile_{tile}": {
                    "build_seconds": build[tile][1:],
                    "first_message_seconds": first[tile][1:],
                    "message_seconds": message[tile][1:],
                    "build_median_s": statistics.median(build[tile][1:]),
                    "first_message_median_s": statistics.median(first[tile][1:]),
                    "message_median_s": statistics.median(message[tile][1:]),
                }
                for tile in args.tiles
            },
        }
    return lattice_record(record, args, D, torch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_lattice_image_arguments(parser)
    parser.add_argument(
        "--tiles", type=int, nargs="+", default=[0, 32, 64], help="tile sizes, 0 = row-major"
    )
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
