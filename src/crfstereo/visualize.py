"""Pictures of disparity maps and their errors: colour-mapped disparity, KITTI-style error maps.

Both functions return ``(H, W, 3)`` uint8 RGB arrays; :func:`save_png` writes them. Inputs are
NumPy arrays or torch tensors of shape ``(H, W)`` or ``(1, H, W)``.

The error map follows the look of the KITTI devkit's disparity error image: each pixel's error
is normalised by the D1 thresholds, ``e = min(|Δ| / 3, |Δ| / (0.05 |d_gt|))`` (so ``e > 1`` is
exactly a D1 outlier), and drawn in one of ten log-spaced buckets,
``[0, 1/16), [1/16, 1/8), …, [8, 16), [16, inf)``, from dark blue (good) to dark red (bad), on
the ColorBrewer RdYlBu diverging palette. Pixels without ground truth are black; valid but
occluded pixels (when a non-occluded mask is given) are drawn at half brightness; non-finite
predictions fall in the worst bucket.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from crfstereo.errors import InputError
from crfstereo.metrics import as_image_array

__all__ = [
    "ERROR_BUCKET_EDGES",
    "ERROR_COLORS",
    "colorize_disparity",
    "error_map",
    "normalized_error",
    "save_png",
]

#: Upper edges of the normalised-error buckets (the last bucket is open).
ERROR_BUCKET_EDGES = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0, 2.0, 4.0, 8.0, 16.0)

#: ColorBrewer RdYlBu (10 classes), reversed: index 0 = smallest error (blue) … 9 = largest (red).
ERROR_COLORS = np.array(
    [
        [49, 54, 149],
        [69, 117, 180],
        [116, 173, 209],
        [171, 217, 233],
        [224, 243, 248],
        [254, 224, 144],
        [253, 174, 97],
        [244, 109, 67],
        [215, 48, 39],
        [165, 0, 38],
    ],
    dtype=np.uint8,
)


def _float_map(array: object, name: str) -> np.ndarray:
    array = as_image_array(array, name)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"expected a real-valued {name}, got dtype {array.dtype}")
    return array.astype(np.float64)


def _mask(mask: object | None, name: str, shape: tuple[int, ...]) -> np.ndarray:
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = as_image_array(mask, name)
    if mask.dtype != np.bool_:
        raise InputError(f"expected a boolean {name}, got dtype {mask.dtype}")
    if mask.shape != shape:
        raise InputError(f"expected {name} of shape {shape}, got {tuple(mask.shape)}")
    return mask


def colorize_disparity(
    disparity: np.ndarray | torch.Tensor,
    *,
    max_disparity: float | None = None,
    valid_mask: np.ndarray | torch.Tensor | None = None,
    colormap: str = "magma",
) -> np.ndarray:
    """Colour-map a disparity map with a perceptually uniform colormap (near = bright).

    Args:
        disparity: ``(H, W)`` or ``(1, H, W)`` pixels.
        max_disparity: disparity drawn at the top of the colormap (values above saturate); by
            default the largest valid finite disparity. The bottom is always 0.
        valid_mask: optional bool mask, False = drawn black. Non-finite disparities are black
            too.
        colormap: any matplotlib colormap name (default ``"magma"``; ``"viridis"``,
            ``"inferno"``, ``"turbo"`` …).

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    import matplotlib  # deferred: matplotlib is slow to import and only needed here

    values = _float_map(disparity, "disparity")
    valid = _mask(valid_mask, "valid_mask", values.shape) & np.isfinite(values)
    try:
        lookup = matplotlib.colormaps[colormap]
    except KeyError:
        raise InputError(
            f"expected a matplotlib colormap name such as 'magma' or 'viridis', got {colormap!r}"
        ) from None
    if max_disparity is None:
        max_disparity = float(values[valid].max()) if valid.any() else 1.0
    if not max_disparity > 0:
        raise InputError(f"expected max_disparity > 0, got {max_disparity}")
    scaled = np.clip(np.where(valid, values, 0.0) / max_disparity, 0.0, 1.0)
    rgb = (lookup(scaled)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def normalized_error(
    prediction: np.ndarray | torch.Tensor, ground_truth: np.ndarray | torch.Tensor
) -> np.ndarray:
    """``min(|Δ| / 3, |Δ| / (0.05 |d_gt|))`` per pixel, float64 ``(H, W)``; inf where ``d`` is not
    finite. A pixel is a KITTI D1 outlier exactly when this exceeds 1."""
    prediction_values = _float_map(prediction, "prediction")
    ground_truth_values = _float_map(ground_truth, "ground_truth")
    if prediction_values.shape != ground_truth_values.shape:
        raise InputError(
            f"expected prediction and ground truth of the same size, got "
            f"{prediction_values.shape} and {ground_truth_values.shape}"
        )
    finite = np.isfinite(prediction_values) & np.isfinite(ground_truth_values)
    error = np.full(prediction_values.shape, np.inf)
    error[finite] = np.abs(prediction_values[finite] - ground_truth_values[finite])
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = error / (0.05 * np.abs(ground_truth_values))
    relative = np.where(np.isnan(relative), np.inf, relative)  # 0 / 0 at d_gt = 0
    return np.minimum(error / 3.0, relative)


def error_map(
    prediction: np.ndarray | torch.Tensor,
    ground_truth: np.ndarray | torch.Tensor,
    valid_mask: np.ndarray | torch.Tensor,
    *,
    nonoccluded_mask: np.ndarray | torch.Tensor | None = None,
) -> np.ndarray:
    """KITTI-devkit-style error image (see the module docstring for the colour scale).

    Args:
        prediction: ``(H, W)`` or ``(1, H, W)`` disparity; non-finite = no estimate (worst
            bucket).
        ground_truth: same shape.
        valid_mask: bool, True where the ground truth is known; other pixels are black.
        nonoccluded_mask: optional bool; valid pixels outside it are drawn at half brightness.

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    if valid_mask is None:
        raise InputError("expected a boolean valid_mask, got None; fix by passing ground_truth > 0")
    error = normalized_error(prediction, ground_truth)
    valid = _mask(valid_mask, "valid_mask", error.shape)
    bucket = np.searchsorted(np.asarray(ERROR_BUCKET_EDGES), error, side="right")
    rgb = ERROR_COLORS[bucket]
    if nonoccluded_mask is not None:
        occluded = valid & ~_mask(nonoccluded_mask, "nonoccluded_mask", error.shape)
        rgb[occluded] //= 2
    rgb[~valid] = 0
    return rgb


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` (or ``(H, W)`` grey) uint8 image as PNG; returns the path.

    Parent folders are created.
    """
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8:
        found = rgb.dtype if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise InputError(
            f"expected a uint8 numpy image, got {found}; fix by converting with "
            "colorize_disparity or error_map first"
        )
    if not (rgb.ndim == 2 or (rgb.ndim == 3 and rgb.shape[2] == 3)):
        raise InputError(f"expected an image of shape (H, W, 3) or (H, W), got {rgb.shape}")
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, format="PNG")
    return path
