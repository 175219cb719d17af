"""bad3 per ground-truth disparity range for several pipelines on the dev validation pairs.

The paper's analysis of near objects: where (which disparities) each pipeline errs. Writes a
Markdown table (one row per pipeline, one column per range; percent bad3 and the pixel count).

    python tools/per_disparity_error.py --pipelines wta,sgm,crf \
        --trained runs/crf-train-tol/model.safetensors --output docs/results/per-disparity.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from crfstereo.data import build_dataset
from crfstereo.metrics import metrics_by_disparity
from crfstereo.pipeline import build_pipeline
from crfstereo.predict import predict_disparity

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_crf_dev import DATA  # noqa: E402

EDGES = (0, 16, 32, 64, 96, 128, 192, 256)
SETS = (
    ("kitti2015", "kitti2015", "val", 228),
    ("flyingthings3d", "flyingthings3d", "val", 256),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pipelines", default="wta,sgm,crf")
    parser.add_argument("--trained", help="a trained MC-CNN + CRF file: adds 'crf (trained)'")
    parser.add_argument("--output", type=Path)
    parser.add_argument("--threads", type=int)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = [(name, name, "mccnn-fast-kitti2012") for name in args.pipelines.split(",")]
    if args.trained:
        rows.append(("crf (trained)", "crf", args.trained))
    lines = [
        "bad3 (percent) by ground-truth disparity range, no post-processing except `sgm` "
        "(MC-CNN's full chain); pixel counts in brackets.",
        "",
        "Command: `python tools/per_disparity_error.py " + " ".join(sys.argv[1:]) + "`",
        "",
    ]
    for dataset_name, root, split, labels in SETS:
        dataset = build_dataset(dataset_name, DATA / root, split=split)
        header = [f"{low}–{high}" for low, high in zip(EDGES, EDGES[1:], strict=False)]
        lines += [f"### {dataset_name} {split}", ""]
        lines += ["| pipeline | " + " | ".join(header) + " |", "|---|" + "---|" * len(header)]
        for title, pipeline_name, weights in rows:
            post = pipeline_name == "sgm"
            pipeline = build_pipeline(pipeline_name, weights=weights, post=post)
            counts = np.zeros(len(header))
            bad = np.zeros(len(header))
            for index in range(len(dataset)):
                sample = dataset[index]
                with torch.no_grad():
                    disparity = predict_disparity(
                        pipeline, sample.left[None], sample.right[None], labels
                    )[0, 0].numpy()
                bins = metrics_by_disparity(
                    disparity, sample.disparity[0].numpy(), sample.valid_mask[0].numpy(), EDGES
                )
                for k, (_, _, metrics) in enumerate(bins):
                    if metrics is not None:
                        counts[k] += metrics.num_pixels
                        bad[k] += metrics.bad3 * metrics.num_pixels / 100
            cells = [
                "–" if count == 0 else f"{100 * b / count:.1f} ({int(count)})"
                for b, count in zip(bad, counts, strict=True)
            ]
            lines.append(f"| {title} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
        lines.append("")
    text = "\n".join(lines) + "\n"
    if args.output:
        args.output.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
