"""Calibrate the CRF on the training pairs of ../shared/data plus synthetic pairs.

The dev training pairs (never the validation pairs of docs/results.md): KITTI 2015 and 2012
split "train", FlyingThings3D split "train", Middlebury 2003 teddy, Middlebury 2005 Art and
Books, and synthetic pairs. Each pair is centre-cropped (``--crop``, default at most 256 x 512)
to bound time.

    python tools/calibrate_dev.py --output src/crfstereo/weights/crf-default.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch

from crfstereo.calibration import OBJECTIVES, calibrate_crf, calibration_pairs
from crfstereo.cost import MCCNNCost, load_mccnn
from crfstereo.crf import MeanFieldConfig
from crfstereo.data import build_dataset

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def _sources(num_synthetic: int):
    # (dataset name, root, options, MC-CNN weights, labels)
    return [
        ("kitti2015", DATA / "kitti2015", {"split": "train"}, "mccnn-fast-kitti2012", 228),
        ("kitti2012", DATA / "kitti2012", {"split": "train"}, "mccnn-fast-kitti2012", 228),
        (
            "flyingthings3d",
            DATA / "flyingthings3d",
            {"split": "train"},
            "mccnn-fast-kitti2012",
            192,
        ),
        (
            "middlebury2003",
            DATA / "middlebury2003-quarter",
            {"split": "all"},
            "mccnn-fast-middlebury",
            64,
        ),
        (
            "middlebury2005",
            DATA / "middlebury2005-third",
            {"split": "all"},
            "mccnn-fast-middlebury",
            96,
        ),
        (
            "synthetic",
            None,
            {
                "num_samples": num_synthetic,
                "height": 256,
                "width": 512,
                "max_disparity": 64,
                "seed": 100,
            },
            "mccnn-fast-kitti2012",
            64,
        ),
    ]


TRAIN_SCENES = {"middlebury2003": {"teddy"}, "middlebury2005": {"Art", "Books"}}


class _Subset(torch.utils.data.Dataset):
    def __init__(self, dataset, keep):
        self.dataset = dataset
        self.indices = [i for i in range(len(dataset)) if keep(dataset[i].name)]

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, index):
        return self.dataset[self.indices[index]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default="crf-calibrated.json")
    parser.add_argument("--log", default="runs/calibration.jsonl")
    parser.add_argument("--max-evaluations", type=int, default=80)
    parser.add_argument("--unary-scale", type=float, default=1.0)
    parser.add_argument("--calibrate-unary-scale", action="store_true")
    parser.add_argument("--crop", type=int, nargs=2, default=(256, 512), help="max H W")
    parser.add_argument("--synthetic", type=int, default=4, help="synthetic pairs")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--objective", choices=list(OBJECTIVES), default="bad1+bad3")
    parser.add_argument("--subpixel", default="cost-parabola", help="read-out of the scored maps")
    parser.add_argument("--start", help="start from this CRF config JSON (default: the paper's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    pairs = []
    for name, root, options, weights, labels in _sources(args.synthetic):
        dataset = build_dataset(name, root, **options)
        if name in TRAIN_SCENES:
            scenes = TRAIN_SCENES[name]
            dataset = _Subset(
                dataset, lambda sample_name, s=scenes: sample_name.rsplit("/", 1)[-1] in s
            )
        cost = MCCNNCost(load_mccnn(weights), border_fix=True)

        def similarity(left, right, d, cost=cost):
            result = cost(left, right, d)
            return result.similarity, result.match_mask

        sample = dataset[0]
        crop = (min(args.crop[0], sample.left.shape[1]), min(args.crop[1], sample.left.shape[2]))
        pairs += calibration_pairs(
            dataset, similarity, num_pairs=len(dataset), max_disparity=labels, crop=crop
        )
    print("pairs:", [pair.name for pair in pairs], flush=True)
    Path(args.log).parent.mkdir(parents=True, exist_ok=True)
    if args.start:
        from crfstereo.pipeline import load_crf_config

        base = load_crf_config(args.start)
    else:
        base = MeanFieldConfig(unary_scale=args.unary_scale)
    result = calibrate_crf(
        pairs,
        base_config=base,
        max_evaluations=args.max_evaluations,
        log_path=args.log,
        calibrate_unary_scale=args.calibrate_unary_scale,
        objective=args.objective,
        subpixel=args.subpixel,
    )
    payload = {
        "config": result.config.to_dict(),
        "objective": result.objective,
        "objective_name": f"{args.objective}: {OBJECTIVES[args.objective]} over the pairs of the "
        f"CRF argmax refined by {args.subpixel!r}",
        "initial_objective": result.initial_objective,
        "num_evaluations": result.num_evaluations,
        "pairs": [pair.name for pair in pairs],
        "command": "python tools/calibrate_dev.py " + " ".join(sys.argv[1:]),
    }
    Path(args.output).write_text(json.dumps(payload, indent=2) + "\n")
    print(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
