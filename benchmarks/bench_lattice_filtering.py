"""Benchmark: one whole mean-field filtering (splat, blur, fused slice: ``NumbaLattice.message``)
of this checkout against another version of ``_permutohedral_numba.py``, in the same process.

    git show COMMIT:src/crfstereo/crf/_permutohedral_numba.py > /tmp/old_kernels.py
    python benchmarks/bench_lattice_filtering.py --old-module /tmp/old_kernels.py \\
        --image ../shared/data/kitti2015/training/image_2/000000_10.png [--repeats 5] \\
        [--output result.json]

Both versions filter on the same lattice (built once by this checkout, vertices numbered in
row-major order; the old version's ``NumbaLattice`` methods run on a copy of it), the image
resized to H x W (375 x 1242). Before that, each version builds its own ``NumbaLattice`` from the
same features, alternately, ``--repeats`` rounds (``build`` in the JSON; their vertices and
neighbour tables must be equal). Cases:
the paper's one-pass appearance lattice (V ~ 1.04 M) and the shipped CRF's symmetrised one
(theta_alpha = 45, V ~ 0.38 M), each with float32 and bfloat16 buffers; values ``(N, 228)``
float32 uniform random. Each round times the two versions alternately; medians over
``--repeats`` rounds (the first round, which compiles or loads the kernels, is not kept). After
timing, the two versions' messages are compared: the largest difference relative to the largest
value. Also recorded: percentiles of ``|neighbour - vertex|`` over the lattices' neighbour tables
(vertex numbers, i.e. rows apart in the buffers).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

from _common import (
    add_comparison_arguments,
    comparison_record,
    float32_lattice,
    lattice_cases,
    load_module,
    message_inputs,
    run_benchmark,
)


def _time_builds(old, positions, scale, width: int, symmetric: bool, repeats: int) -> dict:
    """Both versions' ``NumbaLattice`` built from the same positions, alternately (the first
    round, which compiles or loads the kernels, not kept); their vertex numbering and
    neighbour tables must be equal (this checkout's in row-major order)."""
    import numpy as np

    from crfstereo.crf import _permutohedral_numba as new

    seconds = {"old": [], "new": []}
    tables = {}
    for _ in range(repeats + 1):
        for key, module in (("old", old), ("new", new)):
            extra = {"width": width, "tile": 0} if key == "new" else {}
            start = time.perf_counter()
            lattice = float32_lattice(module, positions, scale, symmetric, **extra)
            seconds[key].append(time.perf_counter() - start)
            tables[key] = (lattice.vertex_of, lattice.neighbours)
            del lattice
    same = all(np.array_equal(a, b) for a, b in zip(tables["old"], tables["new"], strict=True))
    if not same:
        raise SystemExit("the two versions built different lattices")
    old_s, new_s = (statistics.median(seconds[key][1:]) for key in ("old", "new"))
    return {
        "old_seconds": seconds["old"][1:],
        "new_seconds": seconds["new"][1:],
        "old_median_s": old_s,
        "new_median_s": new_s,
        "new_over_old": new_s / old_s,
        "identical_vertices_and_neighbours": same,
    }


def _worker(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from crfstereo.crf import _permutohedral_numba as new
    from crfstereo.runtime import numba_threads

    old = load_module(args.old_module, "old_permutohedral_kernels")
    D, H, W = 228, args.height, args.width
    image, q, own, label_weight = message_inputs(args, D)
    numba_threads()
    record = {"pixels": H * W, "cases": {}}
    for lattice_name, symmetric, positions, scale in lattice_cases(image):
        build = _time_builds(old, positions, scale, W, symmetric, args.repeats)
        record.setdefault("build", {})[lattice_name] = build
        # row-major numbering (tile 0): the versions differ by their kernels only
        built = float32_lattice(new, positions, scale, symmetric, tile=0)
        # how far apart in memory a vertex's neighbours lie: what a multi-step, cache-blocked
        # blur would have to keep in cache (docs/crf.md)
        present = built.neighbours >= 0
        gaps = np.abs(
            built.neighbours.astype(np.int64) - np.arange(built.num_vertices)[:, None, None]
        )[present]
        spread = {f"p{p}": int(np.percentile(gaps, p)) for p in (50, 90, 99, 99.9)}
        record.setdefault("neighbour_index_distance", {})[lattice_name] = spread
        del gaps, present
        for storage in ("float32", "bfloat16"):
            new_lattice = copy.copy(built)
            new_lattice.storage, new_lattice._buffers = storage, []
            old_lattice = old.NumbaLattice.__new__(old.NumbaLattice)
            old_lattice.__dict__.update(new_lattice.__dict__)
            old_lattice._buffers = []
            versions = {"old": old_lattice, "new": new_lattice}
            outs = {key: np.zeros((H * W, D), np.float32) for key in versions}
            times: dict[str, list[float]] = {key: [] for key in versions}
            for _ in range(args.repeats + 1):
                for key, lattice in versions.items():
                    start = time.perf_counter()
                    lattice.message(q, outs[key], own, label_weight, accumulate=False)
                    times[key].append(time.perf_counter() - start)
            old_s, new_s = (statistics.median(times[key][1:]) for key in ("old", "new"))
            scale = float(np.abs(outs["old"]).max())
            record["cases"][f"{lattice_name}_{storage}"] = {
                "vertices": built.num_vertices,
                "symmetric": symmetric,
                "storage": storage,
                "old_seconds": times["old"][1:],
                "new_seconds": times["new"][1:],
                "old_median_s": old_s,
                "new_median_s": new_s,
                "new_over_old": new_s / old_s,
                "max_relative_difference": float(np.abs(outs["new"] - outs["old"]).max()) / scale,
            }
            del versions, old_lattice, new_lattice, outs
    return comparison_record(record, args, D, torch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_comparison_arguments(parser)
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
