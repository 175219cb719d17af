"""Precision against density of pseudo-labels on every dev pair with ground truth.

For each pair of ../shared/data with ground truth, runs :class:`PseudoLabeler` once (features
cached in ``--cache``), then scores every combination of thresholds of the grid below:
precision = share of the kept pixels (at valid ground truth) within 1 px and 3 px of it,
density = kept valid pixels / valid ground-truth pixels. Pairs are pooled per set (KITTI = the
four KITTI 2012 and 2015 pairs). Writes a JSON with every row and prints the rows that meet the
issue's target on KITTI (>= 99 % within 3 px, >= 95 % within 1 px), densest first.

    python tools/pseudo_label_curves.py --pipeline sgm --output docs/results/pseudo-labels-sgm.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from crfstereo.data import build_dataset
from crfstereo.training.pseudo_labels import (
    ConfidenceFeatures,
    PseudoLabelConfig,
    PseudoLabeler,
    confident_mask,
)

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)
# (set, dataset, root, labels when the pair does not prescribe them)
SETS = [
    ("kitti", "kitti2015", "kitti2015", 228),
    ("kitti", "kitti2012", "kitti2012", 228),
    ("flyingthings3d", "flyingthings3d", "flyingthings3d", 256),
    ("middlebury", "middlebury2014", "middlebury2014", None),
    ("middlebury", "middlebury2003", "middlebury2003-quarter", 64),
    ("middlebury", "middlebury2005", "middlebury2005-third", 96),
    ("middlebury", "middlebury2001", "middlebury2001", 32),
]
LR_TOLERANCES = (0.1, 0.2, 0.3, 0.5, 1.0)
MARGINS = (0.0, 0.25, 0.5, 0.75, 1.0)
MEDIAN_DEVIATIONS = (float("inf"), 0.5, 0.25, 0.1, 0.05)


def _features(labeler, sample, labels: int, cache: Path) -> ConfidenceFeatures:
    path = cache / f"{sample.name.replace('/', '_')}.npz"
    if path.is_file():
        with np.load(path) as stored:
            return ConfidenceFeatures(**{key: stored[key] for key in stored.files})
    features = labeler(sample.left[None], sample.right[None], labels)
    np.savez(path, **features.__dict__)
    return features


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pipeline", choices=("sgm", "crf-sgm"), default="sgm")
    parser.add_argument("--weights", default="mccnn-fast-kitti2012")
    parser.add_argument("--cache", default=str(Path.home() / "crfstereo-runs" / "pseudo-curves"))
    parser.add_argument("--output", required=True)
    args = parser.parse_args()
    cache = Path(args.cache) / args.pipeline
    cache.mkdir(parents=True, exist_ok=True)
    labeler = PseudoLabeler(PseudoLabelConfig(pipeline=args.pipeline, weights=args.weights))
    pooled: dict[str, list[tuple[str, ConfidenceFeatures, np.ndarray, np.ndarray]]] = {}
    started = time.perf_counter()
    for set_name, dataset_name, root, labels in SETS:
        dataset = build_dataset(dataset_name, DATA / root)
        for index in range(len(dataset)):
            sample = dataset[index]
            count = labels or sample.max_disparity
            features = _features(labeler, sample, count, cache)
            valid = sample.valid_mask[0].numpy()
            pooled.setdefault(set_name, []).append(
                (sample.name, features, valid, sample.disparity[0].numpy())
            )
            print(f"{sample.name}: D={count}", flush=True)
    rows = []
    for tolerance, margin, deviation in itertools.product(
        LR_TOLERANCES, MARGINS, MEDIAN_DEVIATIONS
    ):
        config = PseudoLabelConfig(
            lr_tolerance=tolerance, min_margin=margin, max_median_deviation=deviation
        )
        row = {"lr_tolerance": tolerance, "min_margin": margin, "max_median_deviation": deviation}
        for set_name, pairs in pooled.items():
            kept = valid_total = within1 = within3 = 0
            for _, features, valid, truth in pairs:
                mask = confident_mask(features, config) & valid
                error = np.abs(features.disparity[mask] - truth[mask])
                kept += int(mask.sum())
                valid_total += int(valid.sum())
                within1 += int((error <= 1).sum())
                within3 += int((error <= 3).sum())
            row[set_name] = {
                "density": kept / valid_total,
                "within1": within1 / max(kept, 1),
                "within3": within3 / max(kept, 1),
            }
        rows.append(row)
    per_pair = {}
    for label, config in (
        ("default", PseudoLabelConfig()),
        (
            "lr_only_0.5",
            PseudoLabelConfig(lr_tolerance=0.5, min_margin=0.0, max_median_deviation=float("inf")),
        ),
    ):
        per_pair[label] = {}
        for pairs in pooled.values():
            for name, features, valid, truth in pairs:
                mask = confident_mask(features, config) & valid
                error = np.abs(features.disparity[mask] - truth[mask])
                per_pair[label][name] = {
                    "density": float(mask.sum() / valid.sum()),
                    "within1": float((error <= 1).mean()),
                    "within3": float((error <= 3).mean()),
                }
    payload = {
        "pipeline": args.pipeline,
        "per_pair": per_pair,
        "weights": args.weights,
        "pairs": {name: [pair[0] for pair in pairs] for name, pairs in pooled.items()},
        "seconds": time.perf_counter() - started,
        "torch": torch.__version__,
        "rows": rows,
    }
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(payload, indent=1))

    def cell(values: dict) -> str:
        return (
            f"{100 * values['density']:5.1f} {100 * values['within1']:5.2f} "
            f"{100 * values['within3']:5.2f}"
        )

    print("tol margin meddev | kitti dens/1px/3px | ft3d | middlebury")
    for row in sorted(rows, key=lambda r: -r["kitti"]["density"]):
        kitti = row["kitti"]
        if row["max_median_deviation"] == float("inf") and row["min_margin"] == 0:
            mark = " (lr only)"
        elif kitti["within3"] >= 0.99 and kitti["within1"] >= 0.95:
            mark = " *"
        else:
            continue
        print(
            f"{row['lr_tolerance']:.2f} {row['min_margin']:.3f} {row['max_median_deviation']:5.2f}"
            f" | {cell(kitti)} | {cell(row['flyingthings3d'])} | {cell(row['middlebury'])}{mark}"
        )


if __name__ == "__main__":
    main()
