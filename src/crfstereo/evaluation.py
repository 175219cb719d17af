"""Scoring disparity files and folders of predictions: ``crfstereo score`` and ``evaluate``."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from crfstereo.errors import InputError

__all__ = [
    "read_prediction",
    "score_files",
    "evaluate_predictions",
    "find_prediction",
    "validate_model",
]

PREDICTION_SUFFIXES = (".pfm", ".png")


def read_prediction(path: str | Path, *, scale: float | None = None) -> np.ndarray:
    """A predicted disparity map as ``(H, W)`` float32; pixels the file marks as invalid
    (KITTI/Middlebury 0, PFM non-finite) become ``inf``, which the metrics count as bad and
    leave out of the end-point error (Middlebury SDK semantics)."""
    from crfstereo.io import read_disparity

    disparity, valid = read_disparity(path, scale=scale)
    return np.where(valid, disparity, np.inf).astype(np.float32)


def score_files(
    prediction: str | Path,
    ground_truth: str | Path,
    *,
    gt_scale: float | None = None,
    max_disparity: int | None = None,
) -> dict[str, float]:
    """Score one predicted map against one ground truth; the keys of ``crfstereo score --json``.

    Args:
        prediction, ground_truth: PFM, KITTI 16-bit PNG, or 8-bit PNG divided by ``gt_scale``.
        gt_scale: divisor for 8-bit PNG disparities (Middlebury 2001: 8, 2003 quarter: 4, ...).
        max_disparity: clip predictions to ``[0, max_disparity]`` (Middlebury SDK), if given.

    Returns:
        ``{"bad1", "bad2", "bad3", "d1"}`` in percent, ``"epe"`` in pixels, ``"density"`` in
        percent (valid GT pixels with a finite prediction).
    """
    from crfstereo.io import read_disparity
    from crfstereo.metrics import disparity_metrics

    predicted = read_prediction(prediction, scale=gt_scale)
    truth, valid = read_disparity(ground_truth, scale=gt_scale)
    valid = valid & (truth > 0)  # zero ground truth is "unknown" in every supported format
    if predicted.shape != truth.shape:
        raise InputError(
            f"prediction '{prediction}' is {predicted.shape} (H, W) but ground truth "
            f"'{ground_truth}' is {truth.shape}; score a map of the ground truth's size"
        )
    metrics = disparity_metrics(predicted, truth, valid, max_disparity=max_disparity)
    keys = ("bad1", "bad2", "bad3", "d1", "epe", "density")
    values = asdict(metrics)
    return {key: float(values[key]) for key in keys}


def find_prediction(predictions: Path, name: str) -> Path:
    """The prediction file for sample ``name`` (e.g. ``kitti2015/000000_10``): the first of
    ``DIR/NAME.ext``, ``DIR/NAME-with-slashes-as-underscores.ext``, ``DIR/BASENAME.ext``,
    ``DIR/disp_0/BASENAME.ext`` (KITTI's submission layout, as ``crfstereo predict --dataset``
    writes it) with ``ext`` in ``.pfm``, ``.png``."""
    basename = name.rsplit("/", 1)[-1]
    stems = [name, name.replace("/", "_"), basename, f"disp_0/{basename}"]
    for stem in stems:
        for suffix in PREDICTION_SUFFIXES:
            candidate = predictions / f"{stem}{suffix}"
            if candidate.is_file():
                return candidate
    tried = ", ".join(f"{stem}.pfm|png" for stem in stems)
    raise InputError(f"no prediction for pair {name!r} in '{predictions}' (looked for {tried})")


def evaluate_predictions(dataset, predictions: str | Path) -> dict[str, object]:
    """Score a folder of predictions over every pair of ``dataset`` that has ground truth.

    A pair that cannot be scored (unreadable images or ground truth, no prediction file, a
    prediction of the wrong size) is listed under ``"failed"`` with the reason; the others are
    scored and averaged.

    Returns:
        ``{"pairs": [{"name", "bad1", ..., "density", "num_pixels"}, ...],
        "mean_over_images": {...} or None, "pixel_weighted": {...} or None,
        "failed": [{"name", "reason"}, ...]}`` (the means are ``None`` when no pair could be
        scored); for a dataset with ``eth3d_metrics`` (ETH3D) each pair also carries
        ``"eth3d"`` (:func:`crfstereo.metrics.eth3d_metrics`) and the result
        ``"eth3d_mean_over_images"``.

    Raises:
        InputError: no predictions folder, or a dataset without any ground truth.
    """
    from crfstereo.data.iteration import PAIR_ERRORS, describe_error, iter_samples
    from crfstereo.metrics import aggregate_metrics, disparity_metrics, eth3d_metrics

    predictions = Path(predictions)
    if not predictions.is_dir():
        what = "is a file, not a folder" if predictions.exists() else "does not exist"
        raise InputError(f"predictions folder '{predictions}' {what}")
    rows, all_metrics, failed = [], [], []
    with_ground_truth = 0
    for name, sample, failure in iter_samples(dataset):
        if failure is not None:
            failed.append({"name": failure.name, "reason": failure.reason})
            continue
        if sample.disparity is None:
            continue
        with_ground_truth += 1
        try:
            predicted = read_prediction(find_prediction(predictions, name))
            truth = sample.disparity[0].numpy()
            if predicted.shape != truth.shape:
                raise InputError(
                    f"prediction for {name!r} is {predicted.shape} (H, W), ground truth is "
                    f"{truth.shape}"
                )
        except PAIR_ERRORS as error:
            failed.append({"name": name, "reason": describe_error(error)})
            continue
        metrics = disparity_metrics(
            predicted,
            truth,
            sample.valid_mask[0].numpy(),
            max_disparity=sample.max_disparity,
        )
        all_metrics.append(metrics)
        rows.append({"name": name, **asdict(metrics)})
        if getattr(dataset, "eth3d_metrics", False):
            rows[-1]["eth3d"] = eth3d_metrics(
                predicted,
                truth,
                sample.valid_mask[0].numpy(),
                nonoccluded_mask=None
                if sample.nonoccluded_mask is None
                else sample.nonoccluded_mask[0].numpy(),
                max_disparity=sample.max_disparity,
            )
    if not with_ground_truth and not failed:
        raise InputError("the dataset has no pairs with ground truth to evaluate against")
    aggregate = aggregate_metrics(all_metrics) if all_metrics else None
    result = {
        "pairs": rows,
        "mean_over_images": asdict(aggregate["mean_over_images"]) if aggregate else None,
        "pixel_weighted": asdict(aggregate["pixel_weighted"]) if aggregate else None,
        "failed": failed,
    }
    if getattr(dataset, "eth3d_metrics", False) and rows:
        result["eth3d_mean_over_images"] = _mean_nested([row["eth3d"] for row in rows])
    return result


def _mean_nested(entries: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Per region and key, the mean over the entries that have that region."""
    regions = {region for entry in entries for region in entry}
    return {
        region: {
            key: float(np.mean([entry[region][key] for entry in entries if region in entry]))
            for key in next(entry[region] for entry in entries if region in entry)
        }
        for region in sorted(regions)
    }


@torch.no_grad()
def validate_model(model, predict, dataset, *, max_pairs: int | None = None):
    """Mean-over-images metrics of ``predict(model, left, right) -> (1, 1, H, W)`` on the first
    ``max_pairs`` pairs with ground truth (whole images, the model in eval mode meanwhile).

    Returns:
        :class:`crfstereo.metrics.DisparityMetrics` of the mean over images.
    """
    from crfstereo.metrics import aggregate_metrics, disparity_metrics

    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    scores = []
    try:
        count = len(dataset) if max_pairs is None else min(max_pairs, len(dataset))
        for index in range(count):
            sample = dataset[index]
            if sample.disparity is None:
                continue
            prediction = predict(model, sample.left[None].to(device), sample.right[None].to(device))
            scores.append(
                disparity_metrics(prediction[0].cpu(), sample.disparity, sample.valid_mask)
            )
    finally:
        model.train(was_training)
    if not scores:
        raise InputError("expected validation pairs with ground truth, got none")
    return aggregate_metrics(scores)["mean_over_images"]
