"""The photometric loss's expected disparity over all labels: ``expected_disparity`` (a direct
masked sum) against ``local_expectation``'s all-label window (what it called before), forward +
backward on random logits, in the same process, alternating, then checked equal.

    python benchmarks/bench_expected_disparity.py --threads 1 --repeats 5 \\
        --output benchmarks/results/expected_disparity_228x256x512.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import environment, run_benchmark  # noqa: E402


def _local_expectation_path(logits, match_mask):
    import torch

    from crfstereo.readout import local_expectation

    D = logits.shape[1]
    middle = (D - 1) // 2
    centre = torch.full((logits.shape[0], 1, *logits.shape[2:]), float(middle), dtype=logits.dtype)
    return local_expectation(centre, torch.softmax(logits, 1), match_mask, radius=D - 1 - middle)


def worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo.training.crf import expected_disparity

    torch.set_num_threads(args.threads)
    D, H, W = args.labels, args.height, args.width
    logits = torch.randn(1, D, H, W, generator=torch.Generator().manual_seed(0))
    match_mask = torch.arange(D).view(1, D, 1, 1) <= torch.arange(W).view(1, 1, 1, W)
    candidates = {
        "expected_disparity": lambda x: expected_disparity(x, match_mask),
        "local_expectation_window": lambda x: _local_expectation_path(x, match_mask),
    }
    times: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(args.repeats + 1):  # the first round is a warm-up
        for name, function in candidates.items():
            leaf = logits.clone().requires_grad_()
            start = time.perf_counter()
            function(leaf).sum().backward()
            times[name].append(time.perf_counter() - start)
    medians = {name: statistics.median(values[1:]) for name, values in times.items()}
    # correctness after timing: the same values and gradients
    outputs, grads = [], []
    for function in candidates.values():
        leaf = logits.clone().requires_grad_()
        value = function(leaf)
        value.sum().backward()
        outputs.append(value.detach())
        grads.append(leaf.grad)
    torch.testing.assert_close(outputs[0], outputs[1], rtol=1e-5, atol=1e-4)
    # float32 sums over 228 labels of terms up to ~D: rounding of a few 1e-6 (the float64 unit
    # test, tests/training/test_photometric_training.py, checks the two paths agree exactly)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-5)
    return {
        "benchmark": "expected disparity over all labels, forward + backward",
        "shape": [1, D, H, W],
        "repeats": args.repeats,
        "median_seconds": medians,
        "ratio_new_over_old": medians["expected_disparity"] / medians["local_expectation_window"],
        "all_seconds": times,
        "checked_equal": True,
        "environment": environment(torch, torch.device("cpu")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--labels", type=int, default=228)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    run_benchmark(parser, worker, __file__)


if __name__ == "__main__":
    main()
