"""Where MC-CNN and the CRF err on the long run's fixed synthetic validation set, by region.

Issue 23's synthetic criterion (the trained CRF's bad1 at most 0.85x the calibrated one's) is
scored on the set ``tools/train_crf_scale.py`` validates on: 4 ``objects`` + 4 ``road`` scenes,
256x512, seeds 900 / 901, disparities 0-191, the CRF's argmax over D = 228 labels. This tool
splits that score by region, for MC-CNN's winner-take-all (its cost volume's argmax) and the
CRF's argmax, for each ``--weights`` (the calibrated CRF ``mccnn-fast-kitti2012`` by default,
or a trained MC-CNN + CRF file; a file's own MC-CNN is used for both read-outs).

Regions (each intersected with the valid ground truth, shares of all valid pixels):

- ``left border``: ``x < d``: the matching pixel lies left of the right image, so no label of
  the cost volume at that column can be right (its match mask allows ``d <= x`` only);
- ``occluded``: not in the generator's ``nonoccluded_mask`` and not in the left border;
- ``non-occluded``: the rest;
- disparity bins of the ground truth (``0-16``, ... px).

"bad1 points" is a region's bad1 pixels as a share of all valid pixels: the regions'
points add up to the whole set's bad1.

    python tools/synthetic_regions.py --weights mccnn-fast-kitti2012 \
        --output docs/results/training-scale/synthetic-regions.md --threads 2

``--training-scenes EPOCHS`` scores instead scenes the run trained on: the first 4 distinct
``objects`` and 4 ``road`` scenes its mixture drew in its first ``EPOCHS`` epochs (rebuilt from
``--mixture-weights``, the weights the run prints as ``parts: [...], weights [...]``, and the
run's ``--seed``, ``--epoch-steps`` and ``--synthetic-seed``; a run with the default
streams, not ``--synthetic-pairs``). Scored against the held-out set,
it tells a model that fits what it saw but does not generalise from one that fits neither.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_crf_scale import LABELS, PHOTO_ROOTS, STREAM, _synthetic, run_defaults  # noqa: E402

from crfstereo.cost import load_mccnn  # noqa: E402
from crfstereo.data import MixtureDataset  # noqa: E402
from crfstereo.metrics import (  # noqa: E402
    DisparityMetrics,
    aggregate_metrics,
    disparity_metrics,
    metrics_by_disparity,
)
from crfstereo.pipeline import load_crf_config  # noqa: E402
from crfstereo.training.crf import StereoCRFNet, argmax_disparity, load_stereo_crf  # noqa: E402

EDGES = (0, 16, 32, 64, 128, LABELS)


def load_model(weights: str) -> StereoCRFNet:
    """The calibrated CRF (a registry MC-CNN name) or a trained MC-CNN + CRF file."""
    if Path(weights).expanduser().is_file():
        return load_stereo_crf(Path(weights).expanduser())
    crf = replace(load_crf_config(None), compatibility="toeplitz", max_offset=8)
    return StereoCRFNet(load_mccnn(weights), crf, LABELS)


def training_scenes(weights, *, epochs: int, seed: int, epoch_steps: int, count: int = 4):
    """``{layout: [stream item, ...]}``: the first ``count`` distinct items of each synthetic
    stream (mixture parts 0 and 1, as in ``train_crf_scale.training_parts``) that a mixture
    with these ``weights`` and ``seed`` draws in epochs ``0 .. epochs - 1``. An item's part and
    index depend only on the weights and the parts' lengths, so the other parts stand in as
    one-item ranges."""
    parts = [range(STREAM), range(STREAM)] + [range(1)] * (len(weights) - 2)
    mixture = MixtureDataset(parts, weights, length=epoch_steps, seed=seed)
    found: dict[str, list[int]] = {"objects": [], "road": []}
    for epoch in range(epochs):
        mixture.set_epoch(epoch)
        for index in range(epoch_steps):
            part, item = mixture.source(index)
            layout = ("objects", "road")[part] if part < 2 else None
            if layout and item not in found[layout] and len(found[layout]) < count:
                found[layout].append(item)
    short = [layout for layout, items in found.items() if len(items) < count]
    if short:
        raise SystemExit(f"fewer than {count} {short} scenes in {epochs} epochs; raise EPOCHS")
    return found


def regions(sample) -> dict[str, np.ndarray]:
    """``{region: (H, W) bool}`` of one synthetic pair (valid pixels only)."""
    truth = sample.disparity[0].numpy()
    valid = sample.valid_mask[0].numpy() & (truth < LABELS)
    border = np.arange(truth.shape[1])[None, :] < truth
    nonoccluded = sample.nonoccluded_mask[0].numpy()
    return {
        "all": valid,
        "non-occluded": valid & nonoccluded & ~border,
        "occluded": valid & ~nonoccluded & ~border,
        "left border": valid & border,
    }


def score(model: StereoCRFNet, sets) -> dict[str, dict[str, DisparityMetrics]]:
    """``{read-out: {region: metrics of the region's pixels pooled over the pairs}}``."""
    found: dict[str, dict[str, list[DisparityMetrics]]] = {"MC-CNN WTA": {}, "CRF argmax": {}}
    model.eval()
    for layout, dataset in sets:
        for index in range(len(dataset)):
            sample = dataset[index]
            left, right = sample.left[None], sample.right[None]
            with torch.no_grad():
                volume = model.cost(left, right, LABELS)  # StereoCRFNet.forward, one volume
                wta = argmax_disparity(volume.similarity, volume.match_mask)
                logits = model.crf(volume.similarity, left, volume.match_mask).logits
                crf = argmax_disparity(logits, volume.match_mask)
            truth = sample.disparity[0]
            masks = regions(sample)
            masks[layout] = masks["all"]
            for name, estimate in (("MC-CNN WTA", wta), ("CRF argmax", crf)):
                rows, prediction = found[name], estimate[0, 0]
                for region, where in masks.items():
                    if where.any():
                        metrics = disparity_metrics(prediction, truth, where)
                        rows.setdefault(region, []).append(metrics)
                bins = metrics_by_disparity(prediction, truth, masks["all"], EDGES)
                for low, high, metrics in bins:
                    if metrics is not None:
                        rows.setdefault(f"d {low:g}-{high:g}", []).append(metrics)
    return {
        name: {region: aggregate_metrics(items)["pixel_weighted"] for region, items in rows.items()}
        for name, rows in found.items()
    }


def table(totals: dict[str, dict[str, DisparityMetrics]]) -> list[str]:
    lines = [
        "| read-out | region | share of pixels | bad1 | bad3 | bad1 points |",
        "|---|---|---|---|---|---|",
    ]
    for name, rows in totals.items():
        everything = rows["all"].num_pixels
        for region, metrics in rows.items():
            share = 100 * metrics.num_pixels / everything
            points = metrics.bad1 * metrics.num_pixels / everything
            lines.append(
                f"| {name} | {region} | {share:.2f} % | {metrics.bad1:.2f} | {metrics.bad3:.2f} "
                f"| {points:.2f} |"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", action="append", help="registry MC-CNN name or CRF file")
    parser.add_argument("--photo-root", action="append", help="photo folder(s) for textures")
    parser.add_argument("--output", type=Path, help="markdown file (default: print)")
    parser.add_argument(
        "--training-scenes",
        type=int,
        metavar="EPOCHS",
        help="score the run's training scenes drawn in its first EPOCHS epochs, not the "
        "validation set",
    )
    parser.add_argument(
        "--mixture-weights",
        type=float,
        nargs="+",
        default=[0.4, 0.4, 0.2],
        help="the run's part weights, synthetic objects and road first (default: 0.4 0.4 0.2)",
    )
    parser.add_argument("--seed", type=int, default=0, help="the run's mixture seed")
    parser.add_argument("--epoch-steps", type=int, default=100)
    parser.add_argument("--synthetic-seed", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        from crfstereo.runtime import set_num_threads

        set_num_threads(args.threads)
    roots = args.photo_root or [root for root in PHOTO_ROOTS if Path(root).is_dir()]
    options = run_defaults(roots)  # the run's rendering options
    if args.training_scenes:
        found = training_scenes(
            args.mixture_weights,
            epochs=args.training_scenes,
            seed=args.seed,
            epoch_steps=args.epoch_steps,
        )
        streams = ((args.synthetic_seed, "objects"), (args.synthetic_seed + 1, "road"))
        sets = [
            (
                layout,
                torch.utils.data.Subset(
                    _synthetic(options, num_samples=STREAM, seed=seed, layout=layout), found[layout]
                ),
            )
            for seed, layout in streams
        ]
        title = f"Training scenes of the run (stream items {found})"
    else:
        sets = [
            (layout, _synthetic(options, num_samples=4, seed=seed, layout=layout))
            for seed, layout in ((900, "objects"), (901, "road"))
        ]
        title = "The synthetic validation set"
    lines = [
        f"# {title}, by region",
        "",
        "`python tools/synthetic_regions.py " + shlex.join(sys.argv[1:]) + "`",
        "",
    ]
    for weights in args.weights or ["mccnn-fast-kitti2012"]:
        lines += [f"## `{weights}`", "", *table(score(load_model(weights), sets)), ""]
    text = "\n".join(lines)
    if args.output:
        args.output.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
