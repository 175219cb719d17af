"""Does the float16 lattice change the CRF's results? ``crf`` pipeline, fp32 vs fp16 buffers.

For each dev validation pair (KITTI 2015 / 2012 and FlyingThings3D split "val", synthetic seed
0), runs the shipped ``crf`` pipeline twice, once with its float32 appearance lattice (the
symmetric ``permutohedral`` of the shipped CRF configs) and once with its float16-buffer twin,
and prints bad3 / bad1 (all valid pixels) of both, the share of pixels whose disparity changed
by more than 0.5 px, and both times.

    python tools/fp16_lattice_check.py [--post] [--threads 1] [--output runs/fp16-check.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import torch

from crfstereo.crf import MeanFieldCRF
from crfstereo.data import build_dataset
from crfstereo.metrics import disparity_metrics
from crfstereo.pipeline import build_pipeline

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def _datasets():
    yield build_dataset("kitti2015", DATA / "kitti2015", split="val"), 228
    yield build_dataset("kitti2012", DATA / "kitti2012", split="val"), 228
    yield build_dataset("flyingthings3d", DATA / "flyingthings3d", split="val"), 228
    yield (
        build_dataset(
            "synthetic", None, num_samples=2, height=256, width=512, max_disparity=64, seed=0
        ),
        64,
    )


def _predict(sample, labels: int, post: bool, lattice: str) -> tuple[torch.Tensor, float]:
    pipeline = build_pipeline("crf", post=post)
    if lattice == "fp16":  # the same lattice with float16 buffers (label-count copies inherit it)
        for module in pipeline.modules():
            if isinstance(module, MeanFieldCRF):
                name = module.config.bilateral_filter
                module.config = replace(module.config, bilateral_filter=name + "-fp16")
    start = time.perf_counter()
    with torch.no_grad():
        disparity = pipeline(sample.left[None], sample.right[None], labels)[0]
    return disparity, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--post", action="store_true", help="with MC-CNN post-processing")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for dataset, labels in _datasets():
        for index in range(len(dataset)):
            sample = dataset[index]
            row = {"pair": sample.name, "labels": labels}
            predictions = {}
            for lattice in ("fp32", "fp16"):
                disparity, seconds = _predict(sample, labels, args.post, lattice)
                metrics = disparity_metrics(
                    disparity, sample.disparity, sample.valid_mask, max_disparity=labels
                )
                predictions[lattice] = disparity
                row[lattice] = {"bad3": metrics.bad3, "bad1": metrics.bad1, "seconds": seconds}
            changed = (predictions["fp32"] - predictions["fp16"]).abs() > 0.5
            row["changed_over_half_px_percent"] = 100.0 * float(changed.float().mean())
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps({"post": args.post, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
