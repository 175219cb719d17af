"""Error of each sub-pixel read-out alone, on synthetic pairs of slanted planes.

Renders pairs with :func:`crfstereo.data.synthetic.make_synthetic_pair` (every surface slanted,
so the true disparities are real-valued), runs the ``crf`` pipeline's cost and CRF once per pair,
and refines the CRF's integer argmax by every method of ``crfstereo.readout.SUBPIXEL_METHODS``.
Scored over the non-occluded pixels whose integer label is within 1 px of the truth (so the
integer choice is not what is measured): mean and median ``|error|`` and the share above 0.5 px.

    python tools/subpixel_synthetic.py --seeds 1 2 3 4 5
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from crfstereo.data.synthetic import make_synthetic_pair
from crfstereo.pipeline import build_pipeline
from crfstereo.readout import refine_subpixel, winner_take_all
from crfstereo.stages import sgm_data_cost

METHODS = [
    ("none", 1),
    ("parabola", 1),
    ("q-parabola", 1),
    ("expectation", 1),
    ("expectation", 3),
    ("cost-parabola", 1),
    ("sgm-window", 1),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--size", type=int, nargs=2, default=(128, 256), help="H W")
    parser.add_argument("--labels", type=int, default=48)
    parser.add_argument("--weights", default=None, help="default: the crf pipeline's own")
    parser.add_argument("--preset", default="kitti2015-fast", help="SGM penalties of sgm-window")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    height, width = args.size
    errors = {method: [] for method in METHODS}
    used = []
    pipeline = build_pipeline("crf", weights=args.weights, post=False, subpixel="expectation")
    for seed in args.seeds:
        pair = make_synthetic_pair(
            height=height,
            width=width,
            max_disparity=args.labels,
            num_objects=3,
            seed=seed,
            slant_probability=1.0,
        )
        left = torch.from_numpy(pair.left).permute(2, 0, 1)[None]
        right = torch.from_numpy(pair.right).permute(2, 0, 1)[None]
        with torch.inference_mode():
            volume = pipeline.cost_volume(left, right, args.labels)
            aggregated = sgm_data_cost(volume, left, right, args.preset)
            integer = winner_take_all(volume.cost, volume.match_mask)
            truth = torch.from_numpy(pair.disparity)
            selected = torch.from_numpy(pair.nonoccluded_mask) & ((integer[0, 0] - truth).abs() < 1)
            used.append(float(selected.float().mean()))
            for method, radius in METHODS:
                refined = refine_subpixel(
                    integer,
                    method,
                    cost=volume.cost,
                    match_mask=volume.match_mask,
                    data_cost=volume.data_cost,
                    marginals=volume.marginals,
                    aggregated_cost=aggregated,
                    radius=radius,
                )
                errors[(method, radius)].append((refined[0, 0] - truth)[selected].abs().numpy())
    result = {"command": "python tools/subpixel_synthetic.py " + " ".join(sys.argv[1:])}
    result["share_of_pixels_scored"] = float(np.mean(used))
    print(f"pixels scored (non-occluded, integer within 1 px): {100 * np.mean(used):.1f} %")
    print("| read-out | mean abs error (px) | median (px) | > 0.5 px (%) |\n|---|---|---|---|")
    for (method, radius), values in errors.items():
        values = np.concatenate(values)
        name = method + (f" k={radius}" if method in ("expectation", "sgm-window") else "")
        row = {
            "mean": float(values.mean()),
            "median": float(np.median(values)),
            "above_half": float(100 * (values > 0.5).mean()),
        }
        result[name] = row
        print(f"| {name} | {row['mean']:.3f} | {row['median']:.3f} | {row['above_half']:.1f} |")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
