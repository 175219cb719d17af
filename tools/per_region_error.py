"""bad1 / bad3 per region (occluded, textureless, near, the rest) of MC-CNN–CRF–SGM, and what the
pseudo-labels and the dev ground truth contain of those regions.

Issue 23's "show why" for the sets training does not move. Part 1 runs MC-CNN–CRF–SGM with
post-processing on each dev validation pair, once with the calibrated CRF
(``--weights mccnn-fast-kitti2012``) and once with a trained MC-CNN + CRF file, with the presets of
``crfstereo table`` as docs/training.md uses them (``kitti2015-fast`` on KITTI 2015,
``kitti2012-fast`` elsewhere), caching every disparity map under ``--cache`` so that a rerun only
scores. Part 2 counts, on the pseudo-labelled pairs (``--pseudo``, read by the ``folder`` reader)
and on the dev KITTI ground truth, the share of labelled pixels that are textureless or near
against those regions' share of all pixels, and the labels' disparity histogram.

Regions (a pixel may be in several; each is intersected with the valid ground truth):

- occluded: valid but not in the reader's ``nonoccluded_mask`` (only where the reader gives one);
- textureless: :func:`crfstereo.metrics.textureless_mask` of the left image;
- near: ground-truth disparity >= each of ``--near`` (px);
- rest: valid, in none of the above (near at its highest threshold, 64 px by default);
- then two more views of the same pixels, which do not change *rest*: the left border
  (``x < d`` of the ground truth: the match is outside the right image, and training never
  supervises it) and the pixels outside the ``--crop`` centre crop that the training runs
  validate on (256x512 by default).

    python tools/per_region_error.py --trained /tmp/region/joint-best.safetensors \
        --pseudo ~/crfstereo-runs/pseudo/kitti --cache /tmp/region --threads 1 \
        --output docs/results/per-region.md
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from crfstereo.data import build_dataset
from crfstereo.metrics import disparity_metrics, textureless_mask
from crfstereo.pipeline import build_pipeline
from crfstereo.predict import predict_disparity
from crfstereo.runtime import set_num_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
from per_disparity_error import EDGES  # noqa: E402
from train_crf_dev import DATA  # noqa: E402

CALIBRATED = "mccnn-fast-kitti2012"


@dataclass(frozen=True)
class EvaluationSet:
    """One dev validation set as ``crfstereo table`` runs it."""

    title: str
    dataset: str
    root: str
    split: str | None
    preset: str


SETS = (
    EvaluationSet("KITTI 2015 val", "kitti2015", "kitti2015", "val", "kitti2015-fast"),
    EvaluationSet("KITTI 2012 val", "kitti2012", "kitti2012", "val", "kitti2012-fast"),
    EvaluationSet(
        "FlyingThings3D val", "flyingthings3d", "flyingthings3d", "val", "kitti2012-fast"
    ),
    EvaluationSet(
        "Middlebury 2014 (Motorcycle)", "middlebury2014", "middlebury2014", None, "kitti2012-fast"
    ),
)


def _dataset(entry: EvaluationSet):
    options = {} if entry.split is None else {"split": entry.split}
    return build_dataset(entry.dataset, DATA / entry.root, **options)


def _labels(sample) -> int:
    # As crfstereo.table: the pair's own label count, else 228, never wider than the image.
    return min(sample.max_disparity or 228, sample.left.shape[-1] - 1)


def _prediction(sample, entry: EvaluationSet, tag: str, weights: str, cache: Path) -> np.ndarray:
    """MC-CNN–CRF–SGM with post-processing on ``sample``, cached as ``cache/TAG_NAME.npy``."""
    path = cache / f"{tag}_{sample.name.replace('/', '_')}.npy"
    if path.is_file():
        return np.load(path)
    pipeline = build_pipeline("crf-sgm", weights=weights, preset=entry.preset, post=True)
    start = time.perf_counter()
    with torch.no_grad():
        disparity = predict_disparity(
            pipeline, sample.left[None], sample.right[None], _labels(sample)
        )
    disparity = disparity[0, 0].numpy()
    print(f"  {tag} {sample.name}: {time.perf_counter() - start:.0f} s", flush=True)
    partial = path.with_suffix(".partial.npy")
    np.save(partial, disparity)
    partial.replace(path)  # atomic: a killed run leaves no half-written cache entry
    return disparity


def region_masks(
    sample,
    near: tuple[float, ...],
    texture_threshold: float,
    crop: tuple[int, int] | None = None,
) -> dict[str, np.ndarray]:
    """``{region name: (H, W) bool}``, each within the valid ground truth (``"all"`` first);
    the left border and, with ``crop`` ``(height, width)``, the pixels outside the centre crop
    of that size come after ``"rest"`` and are not taken out of it."""
    valid = sample.valid_mask[0].numpy()
    truth = np.where(valid, sample.disparity[0].numpy(), -np.inf)
    regions = {"all": valid}
    outside = valid.copy()
    if sample.nonoccluded_mask is not None:
        regions["occluded"] = valid & ~sample.nonoccluded_mask[0].numpy()
        outside &= ~regions["occluded"]
    regions["textureless"] = valid & textureless_mask(sample.left, threshold=texture_threshold)
    outside &= ~regions["textureless"]
    for threshold in near:
        regions[f"near (>= {threshold:g} px)"] = valid & (truth >= threshold)
    outside &= truth < max(near)
    regions["rest"] = outside
    columns = np.arange(truth.shape[-1])[None, :]
    regions["left border (x < d)"] = valid & (columns < truth)
    if crop is not None:
        height, width = truth.shape
        # the window of crfstereo.data.transforms.center_crop (as _CentreCropped, clipped)
        top, left = max((height - crop[0]) // 2, 0), max((width - crop[1]) // 2, 0)
        inside = np.zeros_like(valid)
        inside[top : top + crop[0], left : left + crop[1]] = True
        regions[f"outside the {crop[0]}x{crop[1]} centre crop"] = valid & ~inside
    return regions


def _scores(prediction, sample, mask, labels) -> tuple[float, float] | None:
    """``(bad1, bad3)`` in percent over the valid pixels of ``mask``; None when it has none."""
    if not mask.any():
        return None
    truth, valid = sample.disparity[0].numpy(), sample.valid_mask[0].numpy()
    metrics = disparity_metrics(prediction, truth, valid & mask, max_disparity=labels)
    return metrics.bad1, metrics.bad3


def error_tables(args, trained_tag: str) -> list[str]:
    lines = []
    for entry in SETS:
        dataset = _dataset(entry)
        for index in range(len(dataset)):
            sample = dataset[index]
            labels = _labels(sample)
            calibrated = _prediction(sample, entry, "calibrated", CALIBRATED, args.cache)
            trained = _prediction(sample, entry, trained_tag, str(args.trained), args.cache)
            regions = region_masks(
                sample, tuple(args.near), args.texture_threshold, tuple(args.crop)
            )
            total = int(regions["all"].sum())
            occlusion = (
                "occluded = valid but not in the reader's non-occluded mask"
                if sample.nonoccluded_mask is not None
                else "no occluded row: the reader gives no occlusion mask for this set"
            )
            lines += [
                f"### {entry.title}: `{sample.name}` (D = {labels}, preset `{entry.preset}`)",
                "",
                f"{total} valid ground-truth pixels; {occlusion}. *Share of bad1*: the region's "
                "part of all the pair's bad1 pixels, calibrated / trained.",
                "",
                "| region | pixels | share of valid GT | calibrated bad1 | trained bad1 | "
                "calibrated bad3 | trained bad3 | share of bad1 |",
                "|---|---|---|---|---|---|---|---|",
            ]
            everywhere = [
                _scores(prediction, sample, regions["all"], labels)[0] * total
                for prediction in (calibrated, trained)
            ]
            for name, mask in regions.items():
                count = int(mask.sum())
                scores = [_scores(p, sample, mask, labels) for p in (calibrated, trained)]
                if scores[0] is None:
                    lines.append(f"| {name} | 0 | 0.0 % | – | – | – | – | – |")
                    continue
                (calibrated_bad1, calibrated_bad3), (trained_bad1, trained_bad3) = scores
                shares = [
                    100 * bad1 * count / bad_total
                    for bad1, bad_total in zip(
                        (calibrated_bad1, trained_bad1), everywhere, strict=True
                    )
                ]
                lines.append(
                    f"| {name} | {count} | {100 * count / total:.1f} % | {calibrated_bad1:.2f} | "
                    f"{trained_bad1:.2f} | {calibrated_bad3:.2f} | {trained_bad3:.2f} | "
                    f"{shares[0]:.1f} / {shares[1]:.1f} % |"
                )
            lines.append("")
            print("\n".join(lines[-len(regions) - 3 :]), flush=True)
    return lines


@dataclass
class _Content:
    """Pixel counts of one collection of labelled pairs."""

    pairs: int = 0
    pixels: int = 0
    labelled: int = 0
    textureless: int = 0
    textureless_labelled: int = 0
    near: dict | None = None
    disparities: list | None = None

    def add(self, sample, near: tuple[float, ...], texture_threshold: float) -> None:
        valid = sample.valid_mask[0].numpy()
        values = sample.disparity[0].numpy()[valid]
        weak = textureless_mask(sample.left, threshold=texture_threshold)
        self.pairs += 1
        self.pixels += valid.size
        self.labelled += int(valid.sum())
        self.textureless += int(weak.sum())
        self.textureless_labelled += int((weak & valid).sum())
        self.near = self.near or {threshold: 0 for threshold in near}
        for threshold in near:
            self.near[threshold] += int((values >= threshold).sum())
        self.disparities = (self.disparities or []) + [values.astype(np.float32)]


def _content_of(datasets, near, texture_threshold) -> _Content:
    content = _Content()
    for dataset in datasets:
        for index in range(len(dataset)):
            content.add(dataset[index], near, texture_threshold)
    return content


def content_tables(args) -> list[str]:
    collections = {}
    for folder in args.pseudo:
        dataset = build_dataset("folder", folder)
        collections[f"pseudo-labels `{folder.name}`"] = _content_of(
            [dataset], args.near, args.texture_threshold
        )
    kitti = [build_dataset(name, DATA / name) for name in ("kitti2015", "kitti2012")]
    collections["dev KITTI 2015 + 2012 ground truth"] = _content_of(
        kitti, args.near, args.texture_threshold
    )
    things = [build_dataset("flyingthings3d", DATA / "flyingthings3d")]
    collections["dev FlyingThings3D ground truth"] = _content_of(
        things, args.near, args.texture_threshold
    )
    near_headers = [f"near >= {threshold:g} px, % of labels" for threshold in args.near]
    lines = [
        "| labels | pairs | labelled, % of pixels | textureless, % of all pixels | "
        "textureless, % of labels | textureless pixels labelled, % | "
        + " | ".join(near_headers)
        + " |",
        "|---|---|---|---|---|---|" + "---|" * len(near_headers),
    ]
    for title, content in collections.items():
        near_cells = [f"{100 * content.near[t] / content.labelled:.2f}" for t in args.near]
        lines.append(
            f"| {title} | {content.pairs} | {100 * content.labelled / content.pixels:.1f} | "
            f"{100 * content.textureless / content.pixels:.1f} | "
            f"{100 * content.textureless_labelled / content.labelled:.1f} | "
            f"{100 * content.textureless_labelled / max(content.textureless, 1):.1f} | "
            + " | ".join(near_cells)
            + " |"
        )
    header = [f"{low}–{high}" for low, high in zip(EDGES, EDGES[1:], strict=False)]
    lines += [
        "",
        "Disparity histogram of the labels (percent of labelled pixels per range, px) and "
        "their percentiles:",
        "",
        "| labels | " + " | ".join(header) + " | 1st / 50th / 99th percentile | max |",
        "|---|" + "---|" * (len(header) + 2),
    ]
    for title, content in collections.items():
        values = np.concatenate(content.disparities)
        counts, _ = np.histogram(values, bins=EDGES)
        shares = [f"{100 * count / values.size:.2f}" for count in counts]
        low, middle, high = np.percentile(values, [1, 50, 99])
        lines.append(
            f"| {title} | " + " | ".join(shares) + f" | {low:.1f} / {middle:.1f} / {high:.1f} | "
            f"{values.max():.1f} |"
        )
    return lines


def _origin(path: Path) -> str:
    """The ``origin`` a trained file records (``save_stereo_crf``), or ``"not recorded"``."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as handle:
        return (handle.metadata() or {}).get("origin", "not recorded")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trained", type=Path, required=True, help="a trained MC-CNN + CRF file")
    parser.add_argument(
        "--pseudo",
        type=Path,
        action="append",
        default=[],
        help="a pseudo-label folder (crfstereo pseudo-label's output); repeatable",
    )
    parser.add_argument(
        "--cache",
        type=Path,
        default=Path("/tmp/region"),
        help="folder for the cached disparity maps",
    )
    parser.add_argument(
        "--near",
        type=float,
        nargs="+",
        default=[32.0, 64.0],
        help="near-region thresholds on the ground-truth disparity (px)",
    )
    parser.add_argument(
        "--texture-threshold",
        type=float,
        default=2 / 255,
        help="mean 9x9 gradient magnitude below which a pixel is textureless",
    )
    parser.add_argument(
        "--crop",
        type=int,
        nargs=2,
        default=[256, 512],
        metavar=("HEIGHT", "WIDTH"),
        help="the training runs' validation centre crop: a row for the pixels outside it",
    )
    parser.add_argument("--output", type=Path)
    parser.add_argument("--threads", type=int)
    args = parser.parse_args()
    set_num_threads(args.threads)
    args.cache.mkdir(parents=True, exist_ok=True)
    trained_tag = f"trained-{args.trained.stem}"
    lines = [
        "# Per-region errors of MC-CNN–CRF–SGM and what the training labels contain",
        "",
        "Command: `python tools/per_region_error.py "
        + " ".join(shlex.quote(argument) for argument in sys.argv[1:])
        + "`",
        "",
        f"Calibrated: `--weights {CALIBRATED}` (crf-default.json); trained: `{args.trained}` "
        f"(origin: {_origin(args.trained)}). "
        "MC-CNN–CRF–SGM with post-processing; bad1 / bad3 in percent of the region's valid "
        f"ground-truth pixels. Textureless: mean 9x9 gradient magnitude of the grey left image "
        f"below {args.texture_threshold:.5f} (= {255 * args.texture_threshold:g} grey levels of "
        "255 per pixel). A pixel may be in several regions; *rest* is in none (near at "
        f"{max(args.near):g} px).",
        "",
        "## Errors per region",
        "",
    ]
    lines += error_tables(args, trained_tag)
    lines += ["## What the labels contain", ""]
    lines += content_tables(args)
    text = "\n".join(lines) + "\n"
    if args.output:
        args.output.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
