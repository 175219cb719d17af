"""Benchmark: winner-take-all's two Numba kernels on a label-major ``(1, D, H, W)`` cost with
the left view's match mask (the volume the ``crf`` pipeline's read-out gives it), alternating
in one process: by rows (``winner_take_all_rows``, a pass per label along each image row, what
``winner_take_all`` runs for this layout) against per pixel (``winner_take_all_kernel``, each
pixel's labels in turn, what it ran before and still runs for SGM's disparity-last buffer).

    python benchmarks/bench_winner_take_all.py [--height 375 --width 1242 --labels 228]
        [--repeats 5] [--output result.json]

Inputs: uniform random costs with ties (every label's cost also at the next label in a tenth
of the pixels). Medians over ``--repeats`` rounds (the first, which compiles or loads the
kernels, is not kept); after timing, both kernels' disparities compared with each other and
with the PyTorch reference (``engine="torch"``).
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import environment, run_volume_benchmark


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo import runtime
    from crfstereo.readout import winner_take_all
    from crfstereo.readout._numba import winner_take_all_kernel, winner_take_all_rows

    runtime.set_num_threads(None)
    runtime.numba_threads()
    D, H, W = args.labels, args.height, args.width
    generator = torch.Generator().manual_seed(0)
    cost = torch.rand(1, D, H, W, generator=generator)
    ties = torch.rand(1, 1, H, W, generator=generator) < 0.1
    cost[:, 1:] = torch.where(ties, cost[:, :-1], cost[:, 1:])
    mask = (torch.arange(W).view(1, 1, 1, W) - torch.arange(D).view(1, D, 1, 1)) >= 0
    mask_np = mask.expand(1, D, H, W).numpy()
    kernels = {"rows": winner_take_all_rows, "per_pixel": winner_take_all_kernel}
    outputs = {key: torch.empty(1, H, W) for key in kernels}
    times: dict[str, list[float]] = {key: [] for key in kernels}
    for _ in range(args.repeats + 1):
        for key, kernel in kernels.items():
            start = time.perf_counter()
            kernel(cost.numpy(), mask_np, True, outputs[key].numpy())
            times[key].append(time.perf_counter() - start)
    medians = {key: statistics.median(value[1:]) for key, value in times.items()}
    reference = winner_take_all(cost, mask, engine="torch")[:, 0]
    record = {
        "size": {"height": H, "width": W, "labels": D},
        "seconds": {key: value[1:] for key, value in times.items()},
        "median_s": medians,
        "rows_over_per_pixel": medians["rows"] / medians["per_pixel"],
        "equal_to_each_other": bool(torch.equal(outputs["rows"], outputs["per_pixel"])),
        "equal_to_torch": bool(torch.equal(outputs["rows"], reference)),
    }
    record.update(environment(torch, torch.device("cpu")))
    return record


def main() -> None:
    run_volume_benchmark(_worker, __file__, __doc__.splitlines()[0])


if __name__ == "__main__":
    main()
