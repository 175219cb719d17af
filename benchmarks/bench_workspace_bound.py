"""Benchmark: the `crf` pipeline on one pair with the Numba lattice's workspace bound at two
values, alternating in one process (the bound decides how many channel blocks a filtering needs).

    python benchmarks/bench_workspace_bound.py LEFT RIGHT [--max-disparity 228]
        [--bounds-gib 1.0 1.5] [--repeats 2] [--output result.json]

Each round runs the whole shipped `crf` pipeline (MC-CNN cost, both views' CRF, post-processing)
once per bound, in the order given; the lattices built record their vertex count and channel
block. After timing: the disparity maps of all bounds are compared bit for bit (the blocks split
the same sums over channels, so they must be identical).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from _common import environment, run_benchmark


def _worker(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from crfstereo import build_pipeline
    from crfstereo.crf import _permutohedral_numba as kernels
    from crfstereo.io import read_image

    def load(path):
        rgb = np.asarray(read_image(path), dtype=np.float32)
        rgb = rgb / 255.0 if rgb.max() > 1.5 else rgb
        return torch.from_numpy(rgb).permute(2, 0, 1)[None].contiguous()

    left, right = load(args.left), load(args.right)
    pipeline = build_pipeline("crf")
    lattices = []
    build = kernels.NumbaLattice.__init__

    def recording(self, *arguments, **options):
        build(self, *arguments, **options)
        lattices.append((self.num_vertices, self._block_width(args.max_disparity)))

    kernels.NumbaLattice.__init__ = recording
    default = kernels._WORKSPACE_BYTES
    load_before = list(os.getloadavg())
    seconds = {str(bound): [] for bound in args.bounds_gib}
    blocks, maps = {}, {}
    with torch.no_grad():
        pipeline(left, right, max_disparity=args.max_disparity)  # JIT cache load, warm-up
        for _ in range(args.repeats):
            for bound in args.bounds_gib:
                kernels._WORKSPACE_BYTES = int(bound * (1 << 30))
                lattices.clear()
                start = time.perf_counter()
                maps[str(bound)] = pipeline(left, right, max_disparity=args.max_disparity)
                seconds[str(bound)].append(time.perf_counter() - start)
                blocks[str(bound)] = sorted(set(lattices))
    kernels._WORKSPACE_BYTES = default
    first = maps[str(args.bounds_gib[0])]
    medians = {bound: statistics.median(times) for bound, times in seconds.items()}
    reference = medians[str(args.bounds_gib[0])]
    return {
        "benchmark": "crf_pipeline_workspace_bound",
        "left": args.left,
        "right": args.right,
        "max_disparity": args.max_disparity,
        "repeats": args.repeats,
        "default_bound_gib": default / (1 << 30),
        "seconds": seconds,
        "median_s": medians,
        "ratio_to_first_bound": {bound: value / reference for bound, value in medians.items()},
        "lattices_vertices_and_channel_block": blocks,
        "maps_identical": all(torch.equal(first, other) for other in maps.values()),
        "load_average_before": load_before,
        **environment(torch, torch.device("cpu")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("left")
    parser.add_argument("right")
    parser.add_argument("--max-disparity", type=int, default=228)
    parser.add_argument("--bounds-gib", type=float, nargs="+", default=[1.0, 1.5])
    parser.add_argument("--repeats", type=int, default=2)
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
