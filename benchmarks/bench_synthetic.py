"""Benchmark: pairs per second of the synthetic stereo generator, one process, one thread, for
each layout and texture source (``SyntheticStereo(...).pair(index)``, what a DataLoader worker
runs per item).

    OMP_NUM_THREADS=1 python benchmarks/bench_synthetic.py [--height 256 --width 512]
        [--max-disparity 228] [--pairs 8] [--photo-roots DIR ...] [--output result.json]

Each case renders ``--pairs`` distinct items (indices 1..pairs of seed 0) after one untimed
warm-up item; the photo cache is filled before timing (its time is recorded apart: a DataLoader
worker pays it once), so the medians are the steady state of a long training run. After timing,
every case's last pair is checked: the right view sampled at ``x - d`` through the scene returns
the left colour at every non-occluded pixel (exact, to 1e-9), and linear interpolation of the
rendered right image at ``x - d`` reproduces the left image (median error, clean cases only).
The load average before and after is recorded: the numbers are only as quiet as the machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before NumPy / PyTorch load in the worker

from _common import environment, run_benchmark  # noqa: E402

CASES = [
    ("objects", "procedural", {}),
    ("objects", "photo", {}),
    ("objects", "mixed", {}),
    ("road", "procedural", {}),
    ("road", "photo", {}),
    ("road", "mixed", {}),
    ("road", "photo", {"view_differences": True, "max_blur_sigma": 0.8}),
]


def _cpu_flags() -> dict:
    flags: list[str] = []
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("flags"):
                    flags = line.split(":", 1)[1].split()
                    break
    except OSError:
        pass
    wanted = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl")
    return {flag: flag in flags for flag in wanted}


def _check(pair) -> dict:
    import numpy as np
    from scipy.ndimage import map_coordinates

    height, width = pair.disparity.shape
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    colour, disparity, _ = pair.scene.render(x.ravel(), y.ravel(), view="left")
    visible = pair.nonoccluded_mask.ravel()
    right_colour, _, _ = pair.scene.render(
        (x.ravel() - disparity)[visible], y.ravel()[visible], view="right"
    )
    exact = float(np.abs(right_colour - colour[visible]).max())
    mask = pair.nonoccluded_mask & (x - pair.disparity <= width - 1)
    coordinates = [y[mask], (x - pair.disparity)[mask]]
    warped = np.stack(
        [map_coordinates(pair.right[..., c], coordinates, order=1) for c in range(3)], 1
    )
    return {
        "scene_match_max_abs": exact,
        "warp_median_abs": float(np.median(np.abs(warped - pair.left[mask]).max(1))),
        "nonoccluded_fraction": float(pair.nonoccluded_mask.mean()),
        "disparity_min_max": [float(pair.disparity.min()), float(pair.disparity.max())],
    }


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo.data.synthetic import SyntheticStereo
    from crfstereo.data.synthetic_textures import PhotoLibrary

    torch.set_num_threads(1)
    load_before = list(os.getloadavg())
    size = {"height": args.height, "width": args.width, "max_disparity": args.max_disparity}
    roots = [str(root) for root in args.photo_roots]
    start = time.perf_counter()
    library = PhotoLibrary.from_options(photo_roots=roots)
    for index in range(len(library)):
        library.load(index)
    cache_fill_s = time.perf_counter() - start
    cases = []
    for layout, textures, extra in CASES:
        options = {"layout": layout, "textures": textures, **extra}
        if textures != "procedural":
            options["photo_roots"] = roots
        dataset = SyntheticStereo(num_samples=args.pairs + 1, seed=0, **size, **options)
        dataset.pair(0)  # warm-up
        seconds = []
        for index in range(1, args.pairs + 1):
            start = time.perf_counter()
            pair = dataset.pair(index)
            seconds.append(time.perf_counter() - start)
        median = statistics.median(seconds)
        check = _check(pair)
        assert check["scene_match_max_abs"] <= 1e-9, check
        if not extra:
            assert check["warp_median_abs"] < 0.02, check
        cases.append(
            {
                "layout": layout,
                "textures": textures,
                "options": extra,
                "seconds": seconds,
                "median_s": median,
                "pairs_per_second": 1.0 / median,
                "check": check,
            }
        )
    record = {
        "size": size,
        "pairs_per_case": args.pairs,
        "photo_roots": roots,
        "photos": len(library),
        "photo_cache_fill_s": cache_fill_s,
        "cases": cases,
        "load_average_before_1_5_15min": load_before,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "cpu_flags": _cpu_flags(),
    }
    record.update(environment(torch, torch.device("cpu")))  # its load average: after timing
    import numpy

    record["numpy"] = numpy.__version__
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=256, help="image height (256)")
    parser.add_argument("--width", type=int, default=512, help="image width (512)")
    parser.add_argument("--max-disparity", type=int, default=228, help="labels D (228)")
    parser.add_argument("--pairs", type=int, default=8, help="timed pairs per case (8)")
    parser.add_argument(
        "--photo-roots", nargs="*", default=[], help="photo folders (default: scikit-image's only)"
    )
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
