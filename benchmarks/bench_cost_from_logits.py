"""Benchmark: the CRF stage's output volumes from the logits (``crfstereo.crf.cost_from_logits``),
the fused Numba pass against the PyTorch composite, alternating in one process.

    python benchmarks/bench_cost_from_logits.py [--height 375 --width 1242 --labels 228]
        [--repeats 5] [--output result.json]

The logits are ``(1, D, H, W)`` views of pixel-major storage, as ``mean_field`` returns them,
N(0, 5^2) random; both produce ``min(-log Q, 69)`` and ``Q`` in NCHW. Medians over ``--repeats``
rounds (the first round, which compiles or loads the kernel, is not kept); after timing, the
largest differences between the two.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import environment, run_volume_benchmark


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo import runtime
    from crfstereo.crf.mean_field import cost_from_logits

    runtime.set_num_threads(None)
    H, W, D = args.height, args.width, args.labels
    storage = torch.randn(H * W, D, generator=torch.Generator().manual_seed(0)) * 5
    logits = storage.reshape(1, H, W, D).permute(0, 3, 1, 2)
    available = runtime.numba_available
    engines = {"numba": available, "torch": lambda: False}  # what cost_from_logits asks
    times: dict[str, list[float]] = {key: [] for key in engines}
    outputs = {}
    for _ in range(args.repeats + 1):
        for key, switch in engines.items():
            runtime.numba_available = switch
            start = time.perf_counter()
            outputs[key] = cost_from_logits(logits)
            times[key].append(time.perf_counter() - start)
    runtime.numba_available = available
    medians = {key: statistics.median(value[1:]) for key, value in times.items()}
    (cost, q), (ref_cost, ref_q) = outputs["numba"], outputs["torch"]
    return {
        "size": {"height": H, "width": W, "labels": D},
        "seconds": {key: value[1:] for key, value in times.items()},
        "median_s": medians,
        "numba_over_torch": medians["numba"] / medians["torch"],
        "max_abs_difference": {
            "cost": float((cost - ref_cost).abs().max()),
            "q": float((q - ref_q).abs().max()),
        },
        **environment(torch, torch.device("cpu")),
    }


def main() -> None:
    run_volume_benchmark(_worker, __file__, __doc__.splitlines()[0])


if __name__ == "__main__":
    main()
