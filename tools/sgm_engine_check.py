"""The ``sgm`` pipeline's dev results with the Numba kernels against the PyTorch references.

For every pair of the chosen dev sets (the ones of ``tools/dev_results.sh``, same weights,
presets, splits and label counts), the MC-CNN cost volumes are computed once and the SGM +
post-processing read-out runs twice on them: ``engine="torch"`` (the PyTorch reference: the scan
and every post-processing stage as before the kernels) and ``engine="numba"``. Prints and writes
per set the mean bad3 / bad1 / EPE of both, and per pair the largest disparity difference.

Usage:
    PYTHONPATH=src .venv/bin/python tools/sgm_engine_check.py [--sets kitti2015-val ...]
        [--output benchmarks/results/sgm_engine_check.json] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from crfstereo.data import build_dataset
from crfstereo.metrics import aggregate_metrics, disparity_metrics
from crfstereo.pipeline import build_pipeline

DATA = Path(os.environ.get("CRFSTEREO_SHARED_DATA", "../shared/data"))
# name: (dataset, root, split, weights, preset); as tools/dev_results.sh
SETS = {
    "kitti2015-val": ("kitti2015", "kitti2015", "val", "mccnn-fast-kitti2012", "kitti2015-fast"),
    "kitti2012-val": ("kitti2012", "kitti2012", "val", "mccnn-fast-kitti2012", None),
    "flyingthings3d-val": (
        "flyingthings3d",
        "flyingthings3d",
        "val",
        "mccnn-fast-kitti2012",
        None,
    ),
    "middlebury2014": ("middlebury2014", "middlebury2014", None, "mccnn-fast-middlebury", None),
    "middlebury2003-val": (
        "middlebury2003",
        "middlebury2003-quarter",
        "splits/middlebury2003-val.txt",
        "mccnn-fast-middlebury",
        None,
    ),
    "middlebury2005-val": (
        "middlebury2005",
        "middlebury2005-third",
        "splits/middlebury2005-val.txt",
        "mccnn-fast-middlebury",
        None,
    ),
    "middlebury2001": ("middlebury2001", "middlebury2001", None, "mccnn-fast-middlebury", None),
}


def check_set(name: str) -> dict:
    dataset_name, root, split, weights, preset = SETS[name]
    options = {"split": split} if split else {}
    dataset = build_dataset(dataset_name, DATA / root, **options)
    pipeline = build_pipeline("sgm", weights=weights, preset=preset)
    metrics = {"torch": [], "numba": []}
    pairs = []
    for index in range(len(dataset)):
        sample = dataset[index]
        if sample.disparity is None:
            continue
        labels = min(sample.max_disparity or 228, sample.left.shape[-1] - 1)
        left, right = sample.left[None], sample.right[None]
        truth = sample.disparity[0].numpy()
        valid = sample.valid_mask[0].numpy()
        with torch.inference_mode():
            volume = pipeline.cost_volume(left, right, labels)
            outputs, seconds = {}, {}
            for engine in ("torch", "numba"):
                pipeline.readout.engine = engine
                start = time.perf_counter()
                outputs[engine] = pipeline.readout(volume, left, right)[0, 0].numpy()
                seconds[engine] = time.perf_counter() - start
        for engine, disparity in outputs.items():
            metrics[engine].append(disparity_metrics(disparity, truth, valid, max_disparity=labels))
        difference = abs(outputs["torch"] - outputs["numba"])
        pairs.append(
            {
                "name": sample.name,
                "max_disparity": labels,
                "max_abs_difference_px": float(difference.max()),
                "pixels_differing": int((difference > 0).sum()),
                "readout_seconds": seconds,
            }
        )
        print(f"{name} {sample.name}: max |torch - numba| = {difference.max():.3g} px, "
              f"readout {seconds['torch']:.1f} s (torch) / {seconds['numba']:.1f} s (numba)",
              flush=True)  # fmt: skip
    means = {
        engine: {
            "bad3": aggregate_metrics(values)["mean_over_images"].bad3,
            "bad1": aggregate_metrics(values)["mean_over_images"].bad1,
            "epe": aggregate_metrics(values)["mean_over_images"].epe,
        }
        for engine, values in metrics.items()
    }
    return {"set": name, "pairs": pairs, "mean": means, "num_pairs": len(pairs)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    parser.add_argument("--output", type=Path)
    parser.add_argument(
        "--threads", type=int, default=1, help="CPU threads (default 1: the check is not timed)"
    )
    args = parser.parse_args()
    from crfstereo.runtime import set_num_threads

    set_num_threads(args.threads)
    results = []
    for name in args.sets:
        result = check_set(name)
        results.append(result)
        mean = result["mean"]
        print(f"== {name}: bad3 torch {mean['torch']['bad3']:.4f} numba "
              f"{mean['numba']['bad3']:.4f} ({result['num_pairs']} pairs)", flush=True)  # fmt: skip
        if args.output is not None:
            args.output.parent.mkdir(parents=True, exist_ok=True)
            args.output.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
