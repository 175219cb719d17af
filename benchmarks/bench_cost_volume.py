"""Benchmark: MC-CNN fast descriptors + cost volume for one stereo pair.

    python benchmarks/bench_cost_volume.py [--height 375 --width 1242 --max-disparity 228]
        [--repeats 5] [--views left|both] [--device cpu|cuda] [--threads N]
        [--output result.json]

The measurement runs in a fresh subprocess so that its peak resident memory (``VmHWM`` of
``/proc/self/status``, Linux) belongs to this work alone; the JSON reports it and the increase
over the resident memory just before the first run (after imports, inputs and weights). On CUDA
the peak of ``torch.cuda.max_memory_allocated`` is reported too. Times are medians over
``--repeats`` runs after one warm-up (minima too), with ``torch.get_num_threads()``, versions
and the machine's load average recorded (on a shared machine, times are pessimistic).
After timing, a few volume entries are checked against direct dot products of the descriptors.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import environment, memory_record, run_benchmark, status_kib


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo.cost import cost_volume, load_mccnn

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    generator = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, args.height, args.width, generator=generator).to(device)
    right = torch.roll(left, shifts=-7, dims=-1) + 0.05 * torch.rand(
        1, 3, args.height, args.width, generator=generator
    ).to(device)
    network = load_mccnn(args.weights).to(device)

    def synchronize() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    def run() -> tuple[dict[str, float], tuple]:
        timings = {}
        start = time.perf_counter()
        left_features, right_features = network(left), network(right)
        synchronize()
        timings["descriptors_s"] = time.perf_counter() - start
        middle = time.perf_counter()
        volumes = [cost_volume(left_features, right_features, args.max_disparity)]
        if args.views == "both":
            volumes.append(
                cost_volume(left_features, right_features, args.max_disparity, reference="right")
            )
        synchronize()
        timings["cost_volume_s"] = time.perf_counter() - middle
        timings["total_s"] = time.perf_counter() - start
        return timings, (left_features, right_features, volumes)

    with torch.inference_mode():
        rss_before_kib = status_kib("VmRSS")
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        run()  # warm-up
        samples = []
        for _ in range(args.repeats):
            timings, outputs = run()
            samples.append(timings)
            del outputs
        peak_kib = status_kib("VmHWM")
        timings, (left_features, right_features, volumes) = run()
        # Correctness after timing: entries against direct dot products.
        similarity, mask = volumes[0]
        checks = 0
        for y, x, d in (
            (0, 0, 0),
            (args.height // 2, args.width - 1, args.max_disparity - 1),
            (args.height - 1, args.width // 2, args.max_disparity // 2),
            (5, 300, 7),
        ):
            y, x, d = (
                min(y, args.height - 1),
                min(x, args.width - 1),
                min(d, args.max_disparity - 1),
            )
            if x - d >= 0:
                expected = (left_features[0, :, y, x] * right_features[0, :, y, x - d]).sum()
                assert bool(mask[0, d, 0, x])
                assert torch.allclose(similarity[0, d, y, x], expected, atol=1e-5), (y, x, d)
            else:
                assert not bool(mask[0, d, 0, x]) and float(similarity[0, d, y, x]) == 0.0
            checks += 1
        assert torch.isfinite(similarity).all()
    result = {
        "benchmark": "mccnn_descriptors_plus_cost_volume",
        "shape": {"height": args.height, "width": args.width, "max_disparity": args.max_disparity},
        "views": args.views,
        "weights": args.weights,
        "device": str(device),
        "dtype": "float32",
        "repeats": args.repeats,
        "median_s": {key: statistics.median(s[key] for s in samples) for key in samples[0]},
        "min_s": {key: min(s[key] for s in samples) for key in samples[0]},
        "all_total_s": [round(s["total_s"], 4) for s in samples],
        **memory_record(rss_before_kib, peak_kib),
        **environment(torch, device),
        "correctness_checks_passed": checks,
    }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--max-disparity", type=int, default=228)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--views", choices=["left", "both"], default="left")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--weights", default="mccnn-fast-kitti2012")
    parser.add_argument(
        "--threads", type=int, help="torch.set_num_threads (default: torch's choice)"
    )
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
