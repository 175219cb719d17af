"""Disparity error metrics: bad-tau, KITTI D1, end-point error and density, exact and per image.

Definitions (``Δ = d - d_gt`` over the *evaluated* pixels: ground truth known, and non-occluded
when a non-occluded mask is given; see ``docs/conventions.md``):

- ``bad1``, ``bad2``, ``bad3``: percent of evaluated pixels with ``|Δ| > tau`` for ``tau`` = 1, 2,
  3 px: the paper's and MC-CNN's *n-pixel error*.
- ``d1``: KITTI 2015's D1, percent of evaluated pixels with ``|Δ| > 3`` **and**
  ``|Δ| > 0.05 |d_gt|``. It is never larger than ``bad3``; keep the two apart.
- ``epe``: mean ``|Δ|`` in pixels over evaluated pixels with a finite prediction (Middlebury's
  *avgerr*); NaN when no evaluated pixel has one.
- ``density``: percent of evaluated pixels with a finite prediction.

Non-finite predictions (``nan``, ``±inf``: a pipeline that leaves a pixel without an estimate)
follow the Middlebury SDK: they count as bad for ``bad*`` and ``d1`` and are left out of ``epe``.
With ``max_disparity`` finite predictions are first clipped to ``[0, max_disparity]`` (the SDK
clips to ``[0, ndisp]``); non-finite ones stay non-finite.

Example:
    >>> import numpy as np
    >>> ground_truth = np.array([[10.0, 20.0, 100.0, 0.0]])
    >>> prediction = np.array([[10.5, 23.5, 104.0, 7.0]])
    >>> valid = ground_truth > 0
    >>> m = disparity_metrics(prediction, ground_truth, valid)
    >>> m.bad3, m.d1, m.epe, m.num_pixels  # 104 vs 100 is > 3 px but not > 5 %
    (66.66666666666667, 33.333333333333336, 2.6666666666666665, 3)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from crfstereo.errors import InputError

__all__ = [
    "DisparityMetrics",
    "aggregate_metrics",
    "disparity_metrics",
    "disparity_metrics_by_region",
    "eth3d_metrics",
    "metrics_by_disparity",
    "textureless_mask",
]


def as_image_array(array: object, name: str) -> np.ndarray:
    """A NumPy ``(H, W)`` view of an ``(H, W)`` or ``(1, H, W)`` array or tensor.

    Raises:
        InputError: for other types or shapes.
    """
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    if not isinstance(array, np.ndarray):
        raise InputError(
            f"expected {name} as a numpy array or torch tensor, got {type(array).__name__}"
        )
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise InputError(
            f"expected {name} of shape (H, W) or (1, H, W), got {tuple(array.shape)}; "
            "fix by passing one image at a time"
        )
    return array


THRESHOLDS = (1.0, 2.0, 3.0)
D1_ABSOLUTE = 3.0
D1_RELATIVE = 0.05


@dataclass(frozen=True)
class DisparityMetrics:
    """Errors of one disparity map (or an aggregate of several); percentages in ``[0, 100]``.

    Attributes:
        bad1, bad2, bad3: percent of evaluated pixels with ``|Δ| > 1, 2, 3`` px.
        d1: percent of evaluated pixels with ``|Δ| > 3`` and ``|Δ| > 0.05 |d_gt|`` (KITTI D1).
        epe: mean ``|Δ|`` (px) over evaluated pixels with a finite prediction; NaN if none.
        density: percent of evaluated pixels with a finite prediction.
        num_pixels: number of evaluated ground-truth pixels.
        num_finite: number of those with a finite prediction (the pixels behind ``epe``).
    """

    bad1: float
    bad2: float
    bad3: float
    d1: float
    epe: float
    density: float
    num_pixels: int
    num_finite: int

    def to_dict(self, *, include_counts: bool = False) -> dict[str, float]:
        """``{"bad1", "bad2", "bad3", "d1", "epe", "density"}`` (+ the two counts if asked)."""
        values = asdict(self)
        if not include_counts:
            del values["num_pixels"], values["num_finite"]
        return values


def _check_float(array: np.ndarray, name: str) -> np.ndarray:
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"expected a real-valued {name}, got dtype {array.dtype}")
    return array.astype(np.float64)


def _check_mask(mask: object, name: str, shape: tuple[int, int]) -> np.ndarray:
    mask = as_image_array(mask, name)
    if mask.dtype != np.bool_:
        raise InputError(
            f"expected a boolean {name}, got dtype {mask.dtype}; fix by passing an explicit "
            "mask such as ground_truth > 0"
        )
    if mask.shape != shape:
        raise InputError(
            f"expected {name} of the ground truth's shape {shape}, got {tuple(mask.shape)}"
        )
    return mask


def _evaluated_errors(
    prediction: object,
    ground_truth: object,
    valid_mask: object,
    *,
    region_mask: object | None,
    region_name: str,
    max_disparity: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(prediction, ground_truth)`` float64 vectors over the evaluated pixels."""
    prediction_array = _check_float(as_image_array(prediction, "prediction"), "prediction")
    ground_truth_array = _check_float(as_image_array(ground_truth, "ground_truth"), "ground_truth")
    if prediction_array.shape != ground_truth_array.shape:
        raise InputError(
            f"expected prediction and ground truth of the same size, got prediction "
            f"{prediction_array.shape} and ground truth {ground_truth_array.shape}; fix by "
            "predicting at ground-truth resolution"
        )
    shape = ground_truth_array.shape
    evaluated = _check_mask(valid_mask, "valid_mask", shape)
    if region_mask is not None:
        evaluated = evaluated & _check_mask(region_mask, region_name, shape)
    if not evaluated.any():
        raise InputError(
            "ground truth has no valid pixels"
            + (f" inside {region_name}" if region_mask is not None else "")
            + "; fix by checking the ground-truth file and its valid mask"
        )
    ground_truth_values = ground_truth_array[evaluated]
    if not np.isfinite(ground_truth_values).all():
        count = int((~np.isfinite(ground_truth_values)).sum())
        raise InputError(
            f"expected finite ground truth wherever valid_mask is True, got {count} non-finite "
            "value(s); fix by excluding them from valid_mask"
        )
    prediction_values = prediction_array[evaluated]
    if max_disparity is not None:
        if not max_disparity > 0:
            raise InputError(f"expected max_disparity > 0, got {max_disparity}")
        # np.clip keeps nan; clip only the finite values so that ±inf also stays "no estimate".
        finite = np.isfinite(prediction_values)
        prediction_values = prediction_values.copy()
        prediction_values[finite] = np.clip(prediction_values[finite], 0.0, max_disparity)
    return prediction_values, ground_truth_values


def _metrics_from_values(prediction: np.ndarray, ground_truth: np.ndarray) -> DisparityMetrics:
    num_pixels = int(ground_truth.size)
    finite = np.isfinite(prediction)
    num_finite = int(finite.sum())
    error = np.full(prediction.shape, np.inf)
    error[finite] = np.abs(prediction[finite] - ground_truth[finite])
    # Non-finite predictions carry error = inf, hence count as bad for every threshold.
    bad = [100.0 * int((error > tau).sum()) / num_pixels for tau in THRESHOLDS]
    d1_bad = (error > D1_ABSOLUTE) & (error > D1_RELATIVE * np.abs(ground_truth))
    epe = float(error[finite].sum() / num_finite) if num_finite else math.nan
    return DisparityMetrics(
        bad1=bad[0],
        bad2=bad[1],
        bad3=bad[2],
        d1=100.0 * int(d1_bad.sum()) / num_pixels,
        epe=epe,
        density=100.0 * num_finite / num_pixels,
        num_pixels=num_pixels,
        num_finite=num_finite,
    )


def disparity_metrics(
    prediction: np.ndarray | torch.Tensor,
    ground_truth: np.ndarray | torch.Tensor,
    valid_mask: np.ndarray | torch.Tensor,
    *,
    nonoccluded_mask: np.ndarray | torch.Tensor | None = None,
    max_disparity: float | None = None,
) -> DisparityMetrics:
    """Score one left-referenced disparity map over its ground truth.

    Args:
        prediction: ``(H, W)`` or ``(1, H, W)`` disparity; non-finite = no estimate.
        ground_truth: same shape; finite wherever ``valid_mask`` is True.
        valid_mask: same shape, bool, True where the ground truth is known.
        nonoccluded_mask: optional bool mask of the same shape; when given, only pixels that are
            valid **and** non-occluded are evaluated (KITTI's "noc"). Use
            :func:`disparity_metrics_by_region` for "all" and "noc" in one call.
        max_disparity: when given, finite predictions are clipped to ``[0, max_disparity]``.

    Returns:
        :class:`DisparityMetrics`.

    Raises:
        InputError: mismatched shapes, non-boolean masks, non-numeric dtypes, no evaluated pixel,
            or non-finite ground truth inside the valid mask.
    """
    prediction_values, ground_truth_values = _evaluated_errors(
        prediction,
        ground_truth,
        valid_mask,
        region_mask=nonoccluded_mask,
        region_name="nonoccluded_mask",
        max_disparity=max_disparity,
    )
    return _metrics_from_values(prediction_values, ground_truth_values)


def disparity_metrics_by_region(
    prediction: np.ndarray | torch.Tensor,
    ground_truth: np.ndarray | torch.Tensor,
    valid_mask: np.ndarray | torch.Tensor,
    *,
    nonoccluded_mask: np.ndarray | torch.Tensor | None = None,
    max_disparity: float | None = None,
) -> dict[str, DisparityMetrics]:
    """Metrics over all valid pixels (``"all"``) and, given the mask, non-occluded ones (``"noc"``).

    Arguments as in :func:`disparity_metrics`. Returns ``{"all": ...}`` or
    ``{"all": ..., "noc": ...}``.
    """
    regions = {
        "all": disparity_metrics(prediction, ground_truth, valid_mask, max_disparity=max_disparity)
    }
    if nonoccluded_mask is not None:
        regions["noc"] = disparity_metrics(
            prediction,
            ground_truth,
            valid_mask,
            nonoccluded_mask=nonoccluded_mask,
            max_disparity=max_disparity,
        )
    return regions


def metrics_by_disparity(
    prediction: np.ndarray | torch.Tensor,
    ground_truth: np.ndarray | torch.Tensor,
    valid_mask: np.ndarray | torch.Tensor,
    edges: Sequence[float],
    *,
    max_disparity: float | None = None,
) -> list[tuple[float, float, DisparityMetrics | None]]:
    """Metrics per ground-truth disparity range (the paper's analysis of near objects).

    Args:
        edges: increasing bin edges ``e_0 < e_1 < ...``; bin ``k`` holds the valid pixels with
            ``e_k <= d_gt < e_{k+1}``.
        others: as in :func:`disparity_metrics`.

    Returns:
        ``[(low, high, metrics or None when the bin has no pixel), ...]``.
    """
    edges = [float(edge) for edge in edges]
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:], strict=False)):
        raise InputError(f"expected at least two increasing bin edges, got {edges}")
    truth = np.asarray(as_image_array(ground_truth, "ground_truth"), dtype=np.float64)
    valid = np.asarray(as_image_array(valid_mask, "valid_mask"))
    if valid.dtype != np.bool_ or valid.shape != truth.shape:
        raise InputError(
            f"expected a bool valid_mask of shape {truth.shape}, got {valid.dtype} {valid.shape}"
        )
    safe = np.where(valid, truth, -np.inf)
    bins = []
    for low, high in zip(edges, edges[1:], strict=False):
        inside = valid & (safe >= low) & (safe < high)
        metrics = None
        if inside.any():
            metrics = disparity_metrics(
                prediction, ground_truth, inside, max_disparity=max_disparity
            )
        bins.append((low, high, metrics))
    return bins


def textureless_mask(
    image: np.ndarray | torch.Tensor, *, window: int = 9, threshold: float = 2 / 255
) -> np.ndarray:
    """Pixels of weak texture: a box-filtered intensity gradient magnitude below ``threshold``.

    The grey image (the channel mean) gets central-difference gradients (``np.gradient``), their
    magnitude ``sqrt(g_x² + g_y²)`` is averaged over a ``window x window`` box (edges
    reflected), and a pixel is textureless where that mean is below ``threshold`` (intensity
    units per pixel; images in ``[0, 1]``). Matching costs are ambiguous there, which is where a
    CRF's smoothness prior has to carry the disparity.

    Args:
        image: ``(H, W)``, ``(1, H, W)`` or ``(C, H, W)`` intensities, e.g. ``StereoSample.left``.
        window: odd box size in pixels, >= 1.
        threshold: mean gradient magnitude below which a pixel counts as textureless, > 0;
            the default, 2 / 255, is two grey levels of an 8-bit image per pixel.

    Returns:
        ``(H, W)`` bool mask.

    Example:
        >>> flat = np.full((5, 5), 0.5)
        >>> bool(textureless_mask(flat, window=3).all())
        True
    """
    from scipy.ndimage import uniform_filter

    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    if not isinstance(image, np.ndarray):
        raise InputError(
            f"expected image as a numpy array or torch tensor, got {type(image).__name__}"
        )
    if image.ndim == 3:
        image = image.mean(axis=0)
    if image.ndim != 2 or min(image.shape) < 2:
        raise InputError(
            f"expected image of shape (H, W) or (C, H, W) with H, W >= 2, got {tuple(image.shape)}"
        )
    if not (isinstance(window, int) and window >= 1 and window % 2 == 1):
        raise InputError(f"expected an odd window >= 1, got {window!r}")
    if not threshold > 0:
        raise InputError(f"expected threshold > 0, got {threshold!r}")
    grey = _check_float(image, "image")
    gradient_y, gradient_x = np.gradient(grey)
    magnitude = np.hypot(gradient_x, gradient_y)
    return uniform_filter(magnitude, size=window, mode="reflect") < threshold


def aggregate_metrics(metrics: Sequence[DisparityMetrics]) -> dict[str, DisparityMetrics]:
    """Combine per-image metrics over a dataset.

    Returns:
        ``{"mean_over_images": ..., "pixel_weighted": ...}``:

        - ``"mean_over_images"``: the plain mean of each per-image value (how the paper and
          MC-CNN report KITTI and Middlebury numbers); its ``epe`` is NaN if any image has no
          finite prediction.
        - ``"pixel_weighted"``: every evaluated pixel of every image weighs the same (the
          metrics of all pixels pooled); ``epe`` is pooled over finite predictions.

        Both carry the total ``num_pixels`` and ``num_finite``.
    """
    metrics = list(metrics)
    if not metrics:
        raise InputError("expected at least one DisparityMetrics to aggregate, got none")
    for item in metrics:
        if not isinstance(item, DisparityMetrics):
            raise InputError(f"expected DisparityMetrics items, got {type(item).__name__}")
    num_pixels = sum(item.num_pixels for item in metrics)
    num_finite = sum(item.num_finite for item in metrics)
    names = ("bad1", "bad2", "bad3", "d1", "epe", "density")
    mean = {name: float(np.mean([getattr(item, name) for item in metrics])) for name in names}
    weighted = {
        name: sum(getattr(item, name) * item.num_pixels for item in metrics) / num_pixels
        for name in ("bad1", "bad2", "bad3", "d1", "density")
    }
    finite_sum = sum(item.epe * item.num_finite for item in metrics if item.num_finite)
    weighted["epe"] = finite_sum / num_finite if num_finite else math.nan
    return {
        "mean_over_images": DisparityMetrics(**mean, num_pixels=num_pixels, num_finite=num_finite),
        "pixel_weighted": DisparityMetrics(
            **weighted, num_pixels=num_pixels, num_finite=num_finite
        ),
    }


# ETH3D two-view benchmark: its thresholds (px) and region names.
ETH3D_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)


def eth3d_metrics(
    prediction: np.ndarray | torch.Tensor,
    ground_truth: np.ndarray | torch.Tensor,
    valid_mask: np.ndarray | torch.Tensor,
    *,
    nonoccluded_mask: np.ndarray | torch.Tensor | None = None,
    max_disparity: float | None = None,
) -> dict[str, dict[str, float]]:
    """ETH3D's two-view metrics: ``bad0.5``, ``bad1``, ``bad2``, ``bad4`` (percent of evaluated
    pixels with ``|Δ| >`` that many px) and ``avgerr`` (mean ``|Δ|``, px), over all pixels with
    ground truth (``"all"``) and, given the mask, over the non-occluded ones (``"noc"``).

    Non-finite predictions count as bad and are left out of ``avgerr`` (the module's rule).
    Arguments as in :func:`disparity_metrics`.

    Returns:
        ``{"all": {"bad0.5", "bad1", "bad2", "bad4", "avgerr"}, "noc": {...}}`` (``"noc"`` only
        with ``nonoccluded_mask``).

    Example:
        >>> truth = np.array([[1.0, 2.0, 3.0, 4.0]])
        >>> scores = eth3d_metrics(truth + [[0.2, 0.7, 1.5, 5.0]], truth, truth > 0)
        >>> scores["all"]["bad0.5"], scores["all"]["bad4"], scores["all"]["avgerr"]
        (75.0, 25.0, 1.85)
    """
    regions = {"all": None} if nonoccluded_mask is None else {"all": None, "noc": nonoccluded_mask}
    scores = {}
    for name, region in regions.items():
        predicted, truth = _evaluated_errors(
            prediction,
            ground_truth,
            valid_mask,
            region_mask=region,
            region_name="nonoccluded_mask",
            max_disparity=max_disparity,
        )
        finite = np.isfinite(predicted)
        error = np.full(predicted.shape, np.inf)
        error[finite] = np.abs(predicted[finite] - truth[finite])
        entry = {
            f"bad{tau:g}": 100.0 * int((error > tau).sum()) / error.size for tau in ETH3D_THRESHOLDS
        }
        entry["avgerr"] = float(error[finite].mean()) if finite.any() else math.nan
        scores[name] = entry
    return scores
