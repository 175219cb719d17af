"""Benchmark: the compiled SGM scan on the same cost volume in its two memory orders,
alternating in one process: pixel-major (a ``(B, D, H, W)`` view of ``(B, H, W, D)`` memory, as
MC-CNN's compiled cost is; copied into the scan's layout row by row) against label-major (NCHW,
transposed into it).

    python benchmarks/bench_sgm_layout.py [--height 375 --width 1242 --labels 228]
        [--repeats 5] [--output result.json]

Inputs: uniform costs in [-1, 1], the left view's match mask, random normalised grey images,
MC-CNN's penalties of the ``kitti2015-fast`` preset, four directions (what the pipelines run).
Medians over ``--repeats`` rounds (the first, which compiles or loads the kernels, is not
kept); after timing, the two results compared bit for bit.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import environment, run_volume_benchmark


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo import runtime
    from crfstereo.postprocess.presets import get_preset
    from crfstereo.sgm.semi_global_matching import semi_global_matching

    runtime.set_num_threads(None)
    D, H, W = args.labels, args.height, args.width
    generator = torch.Generator().manual_seed(0)
    label_major = torch.rand(1, D, H, W, generator=generator) * 2 - 1
    volumes = {
        "pixel_major": label_major.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2),
        "label_major": label_major,
    }
    mask = (torch.arange(W).view(1, 1, 1, W) - torch.arange(D).view(1, D, 1, 1)) >= 0
    left, right = (torch.randn(1, 1, H, W, generator=generator) for _ in range(2))
    penalties = get_preset("kitti2015-fast").sgm_penalties()

    def scan(cost):
        return semi_global_matching(
            cost, penalties=penalties, match_mask=mask, left_grey=left, right_grey=right
        )

    times: dict[str, list[float]] = {key: [] for key in volumes}
    for _ in range(args.repeats + 1):
        for key, cost in volumes.items():
            start = time.perf_counter()
            scan(cost)
            times[key].append(time.perf_counter() - start)
    medians = {key: statistics.median(value[1:]) for key, value in times.items()}
    return {
        "size": {"height": H, "width": W, "labels": D},
        "seconds": {key: value[1:] for key, value in times.items()},
        "median_s": medians,
        "pixel_major_over_label_major": medians["pixel_major"] / medians["label_major"],
        "bit_identical": bool(torch.equal(scan(volumes["pixel_major"]), scan(label_major))),
        **environment(torch, torch.device("cpu")),
    }


def main() -> None:
    run_volume_benchmark(_worker, __file__, __doc__.splitlines()[0])


if __name__ == "__main__":
    main()
