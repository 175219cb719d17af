"""Benchmark: the CRF of a stereo pair's two views one after the other, or as one batch of two.

    python benchmarks/bench_crf_views.py [--height 375 --width 1242 --labels 228]
        [--iterations 5] [--left PATH --right PATH] [--config shipped|paper] [--repeats 2]
        [--output result.json]

The fused mean-field inference (Numba engine) on seeded N(0, 1) unaries, each view's image
driving its own appearance lattice, as the `crf` pipelines need for the left-right check. Each
round runs both variants alternately in one process. After timing: the batch's marginals agree
with the two single runs' to float rounding (``max_abs_difference``, asserted below 1e-4; the
appearance message alone is bit for bit the same, the images share no lattice vertex).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from _common import environment, run_benchmark


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo.crf import mean_field
    from crfstereo.crf.benchmark import crf_settings, load_benchmark_image

    H, W, D = args.height, args.width, args.labels
    images = [
        torch.from_numpy(load_benchmark_image(path, H, W)).permute(2, 0, 1)[None].float() / 255
        for path in (args.left, args.right)
    ]
    settings = crf_settings(args.config)
    options = dict(
        num_iterations=args.iterations,
        theta_alpha=settings["theta_alpha"],
        theta_beta=settings["theta_beta"],
        theta_gamma=settings["theta_gamma"],
        kernel_weights=(settings["w1"], settings["w2"]),
        bilateral_filter=settings["bilateral_filter"],
    )
    generator = torch.Generator().manual_seed(0)
    scale = settings.get("unary_scale", 1.0)
    unaries = [torch.randn(1, D, H, W, generator=generator) * scale for _ in range(2)]
    load_before = list(os.getloadavg())
    times = {"one_after_the_other": [], "one_batch_of_two": []}
    with torch.no_grad():
        mean_field(unaries[0][..., :16, :16], images[0][..., :16, :16], **options)  # JIT cache
        for _ in range(args.repeats):
            start = time.perf_counter()
            single = [mean_field(u, i, **options).q for u, i in zip(unaries, images, strict=True)]
            times["one_after_the_other"].append(time.perf_counter() - start)
            single = torch.cat(single)
            start = time.perf_counter()
            batch = mean_field(torch.cat(unaries), torch.cat(images), **options).q
            times["one_batch_of_two"].append(time.perf_counter() - start)
            difference = float((single - batch).abs().max())
            del single, batch
    assert difference < 1e-4, difference
    medians = {key: statistics.median(value) for key, value in times.items()}
    return {
        "benchmark": "crf_two_views",
        "shape": {"height": H, "width": W, "labels": D, "iterations": args.iterations},
        "config": args.config,
        "left": args.left,
        "right": args.right,
        "repeats": args.repeats,
        "seconds": times,
        "median_s": medians,
        "batch_over_sequential": medians["one_batch_of_two"] / medians["one_after_the_other"],
        "max_abs_difference": difference,
        "load_average_before": load_before,
        **environment(torch, torch.device("cpu")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--labels", type=int, default=228)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--left", default="../shared/data/kitti2015/training/image_2/000000_10.png")
    parser.add_argument(
        "--right", default="../shared/data/kitti2015/training/image_3/000000_10.png"
    )
    parser.add_argument("--config", choices=["shipped", "paper"], default="shipped")
    parser.add_argument("--repeats", type=int, default=2)
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
