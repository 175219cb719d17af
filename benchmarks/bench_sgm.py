"""Benchmark SGM (ours, 4 and 8 directions) against CNES libsgm on a KITTI-sized volume.

Usage:
    .venv/bin/python benchmarks/bench_sgm.py [--height 375 --width 1242 --disparities 228]
        [--directions 8 4] [--threads 0] [--repeats 3] [--no-postprocess]
        [--competing-load N] [--engine auto|numba|torch] [--output benchmarks/results/sgm.json]

The CLI runs one configuration: ``crfstereo bench sgm ... --competing-load N --json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from crfstereo.sgm.benchmark import benchmark_sgm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--disparities", type=int, default=228)
    parser.add_argument("--directions", type=int, nargs="+", default=[8, 4])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-postprocess", action="store_true")
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[0], help="0: crfstereo.runtime.num_threads()"
    )
    parser.add_argument("--competing-load", type=int, default=0, help="busy-loop processes")
    parser.add_argument("--engine", default="auto", choices=("auto", "numba", "torch"))
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    results = []
    for threads in args.threads:
        for directions in args.directions:
            results.append(
                benchmark_sgm(
                    height=args.height,
                    width=args.width,
                    num_disparities=args.disparities,
                    directions=directions,
                    repeats=args.repeats,
                    num_threads=threads or None,
                    compare_libsgm=directions == 8,
                    postprocess=not args.no_postprocess and directions == 4,
                    competing_processes=args.competing_load,
                    engine=args.engine,
                )
            )
            text = json.dumps(results, indent=2)
            print(json.dumps(results[-1]), flush=True)  # progress, one JSON line per run
            if args.output is not None:  # rewritten after every run: partial results survive
                args.output.parent.mkdir(parents=True, exist_ok=True)
                args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
