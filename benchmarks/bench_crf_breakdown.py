"""Benchmark: where the mean-field forward spends its time, against this machine's memory speed.

    python benchmarks/bench_crf_breakdown.py [--height 375 --width 1242 --labels 228]
        [--iterations 5] [--image PATH] [--repeats 3] [--threads N] [--reuse-memory]
        [--output result.json]

Times, on the inputs of ``benchmarks/bench_crf.py`` (seeded N(0, 1) unary energies, the image
resized to H x W, the paper's widths, full paper ``mu``): the appearance lattice build, one
appearance filtering of all D channels (``permutohedral-onepass``, float32 and float16 buffers),
one smoothness filtering (``separable``), the compatibility GEMM with the softmax, and the whole
``mean_field`` forward. Two probes measure the machine: a streaming copy of one ``(V, D)`` float32
lattice buffer (``V`` = lattice vertices) and a gather of its rows in random order.

From these, ``floor_s`` bounds this implementation with a perfect lattice: the measured build, plus
per iteration the measured GEMM + softmax and smoothness filtering and the lattice's unavoidable
traffic at the measured copy speed (splat writes V x D, each of the two composed blur passes reads
and writes V x D, the slice reads V x D, pixel values in and out: ``(6 V + 2 N) D`` floats), with no
gather cost at all (``floor_excluding_build_s`` without the build). It bounds implementations that
stream whole ``(V, D)`` buffers through memory; a cache-blocked one (channel chunks resident in
cache) is not bounded by it. Medians over ``--repeats``; fresh process, peak ``VmHWM``; after timing
the marginals are checked finite and normalised, and the float16 filtering against float32.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import add_crf_arguments, environment, memory_record, run_benchmark, status_kib


def _median_seconds(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _memory_probes(torch, rows: int, columns: int, repeats: int) -> tuple[float, float]:
    """Seconds to copy one ``(rows, columns)`` float32 buffer, and to gather its rows at random."""
    generator = torch.Generator().manual_seed(1)
    source = torch.rand(rows, columns, generator=generator)
    target = torch.empty_like(source)
    permutation = torch.randperm(rows, generator=generator)
    copy_s = _median_seconds(lambda: target.copy_(source), repeats)
    gather_s = _median_seconds(
        lambda: torch.index_select(source, 0, permutation, out=target), repeats
    )
    return copy_s, gather_s


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo.crf import build_gaussian_filter, mean_field, paper_compatibility
    from crfstereo.crf.benchmark import PAPER, load_benchmark_image
    from crfstereo.crf.mean_field import appearance_features, smoothness_features
    from crfstereo.runtime import reuse_freed_memory

    reuse_memory = reuse_freed_memory() if args.reuse_memory else False
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)
    D, H, W, T, repeats = args.labels, args.height, args.width, args.iterations, args.repeats
    N = H * W
    rgb = load_benchmark_image(args.image, H, W)
    image = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0
    generator = torch.Generator().manual_seed(0)
    unary = torch.randn(1, D, H, W, generator=generator)
    matrix = paper_compatibility(D)
    rss_before_kib = status_kib("VmRSS")

    appearance = appearance_features(
        image, theta_alpha=PAPER["theta_alpha"], theta_beta=PAPER["theta_beta"]
    )
    smoothness = smoothness_features(image, theta_gamma=PAPER["theta_gamma"])
    lattice = None

    def build() -> None:
        nonlocal lattice
        lattice = build_gaussian_filter("permutohedral-onepass", appearance)

    build_s = _median_seconds(build, repeats)
    lattice_fp16 = build_gaussian_filter("permutohedral-onepass-fp16", appearance)
    spatial = build_gaussian_filter("separable", smoothness)
    V = lattice.num_vertices
    energy = unary.permute(0, 2, 3, 1).reshape(1, N, D).contiguous()
    q = torch.softmax(-energy, dim=-1)

    appearance_s = _median_seconds(lambda: lattice.filter_pixels(q), repeats)
    appearance_fp16_s = _median_seconds(lambda: lattice_fp16.filter_pixels(q), repeats)
    smoothness_s = _median_seconds(lambda: spatial.filter_pixels(q), repeats)
    message = lattice.filter_pixels(q)

    def compatibility_and_softmax() -> None:
        logits = torch.addmm(energy[0], message[0], matrix.t(), beta=-1, alpha=-1)
        torch.softmax(logits, dim=-1)

    gemm_softmax_s = _median_seconds(compatibility_and_softmax, repeats)

    copy_s, gather_s = _memory_probes(torch, V, D, repeats)
    bytes_per_buffer = V * D * 4
    copy_gb_s = 2 * bytes_per_buffer / copy_s / 1e9  # read + write

    whole = {}

    def forward() -> None:
        whole["q"] = mean_field(
            unary,
            image,
            num_iterations=T,
            theta_alpha=PAPER["theta_alpha"],
            theta_beta=PAPER["theta_beta"],
            theta_gamma=PAPER["theta_gamma"],
            kernel_weights=(PAPER["w1"], PAPER["w2"]),
            compatibility=matrix,
        ).q

    forward_s = _median_seconds(forward, repeats)
    peak_kib = status_kib("VmHWM")

    lattice_bytes = (6 * V + 2 * N) * D * 4
    lattice_floor_s = lattice_bytes / (copy_gb_s * 1e9)
    floor_s = build_s + T * (gemm_softmax_s + smoothness_s + lattice_floor_s)
    # correctness after timing
    result_q = whole["q"]
    fp16_error = float((lattice_fp16.filter_pixels(q) - message).abs().max() / message.abs().max())
    checks = {
        "q_finite": bool(torch.isfinite(result_q).all()),
        "q_sum_max_error": float((result_q.sum(1) - 1).abs().max()),
        "appearance_message_finite": bool(torch.isfinite(message).all()),
        "fp16_max_relative_error": fp16_error,
    }
    assert checks["q_finite"] and checks["q_sum_max_error"] < 1e-4, checks
    assert checks["appearance_message_finite"] and fp16_error < 5e-3, checks
    return {
        "benchmark": "crf_breakdown",
        "height": H,
        "width": W,
        "labels": D,
        "iterations": T,
        "image": args.image or "skimage stereo_motorcycle left",
        "repeats": repeats,
        "reuse_memory": reuse_memory,
        "pixels": N,
        "lattice_vertices": V,
        "seconds": {
            "forward": forward_s,
            "appearance_lattice_build": build_s,
            "appearance_filtering_fp32": appearance_s,
            "appearance_filtering_fp16": appearance_fp16_s,
            "smoothness_filtering": smoothness_s,
            "compatibility_gemm_and_softmax": gemm_softmax_s,
            "copy_one_lattice_buffer": copy_s,
            "gather_one_lattice_buffer_random_rows": gather_s,
        },
        "copy_bandwidth_gb_s": copy_gb_s,
        "gather_bandwidth_gb_s": 2 * bytes_per_buffer / gather_s / 1e9,
        "lattice_minimum_bytes_per_filtering": lattice_bytes,
        "lattice_floor_s_per_filtering": lattice_floor_s,
        "floor_s": floor_s,
        "floor_excluding_build_s": floor_s - build_s,
        "floor_formula": "build + T * (gemm_softmax + smoothness + (6V + 2N) * D * 4 B / copy_bw)",
        "target_s": 5.0,
        "checks": checks,
        **memory_record(rss_before_kib, peak_kib),
        **environment(torch, torch.device("cpu")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_crf_arguments(parser)
    parser.add_argument("--threads", type=int, default=None)
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
