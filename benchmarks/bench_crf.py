"""Mean-field CRF benchmark against pydensecrf2; writes JSON (see crfstereo.crf.benchmark).

    .venv/bin/python benchmarks/bench_crf.py --height 375 --width 1242 --labels 228 \
        --iterations 5 --image ../shared/data/kitti2015/training/image_2/000000_10.png \
        --output benchmarks/results/crf_375x1242.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _common import add_crf_arguments
from crfstereo.crf.benchmark import benchmark_crf


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_crf_arguments(parser)
    parser.add_argument("--no-backward", action="store_true")
    parser.add_argument("--no-peer", action="store_true", help="skip pydensecrf2")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--bilateral-filter", default=None, help="default: the config's")
    parser.add_argument("--config", default="paper", choices=["paper", "shipped"])
    parser.add_argument("--engine", default="auto", choices=["auto", "numba", "torch"])
    parser.add_argument("--threads", type=int, default=None, help="default: the cores we may use")
    parser.add_argument("--spatial-filter", default="separable")
    parser.add_argument("--compatibility", default="full", choices=["full", "toeplitz"])
    parser.add_argument("--output", type=Path, default=None, help="JSON file (default: stdout)")
    args = parser.parse_args()
    result = benchmark_crf(
        height=args.height,
        width=args.width,
        num_labels=args.labels,
        num_iterations=args.iterations,
        image=args.image,
        repeats=args.repeats,
        backward=not args.no_backward,
        compare_pydensecrf=not args.no_peer,
        device=args.device,
        bilateral_filter=args.bilateral_filter,
        spatial_filter=args.spatial_filter,
        compatibility=args.compatibility,
        reuse_memory=args.reuse_memory,
        config=args.config,
        engine=args.engine,
        threads=args.threads,
    )
    text = json.dumps(result, indent=2)
    if args.output is None:
        print(text)
    else:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
        print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
