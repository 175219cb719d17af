"""Colour and scale augmentation of stereo pairs for training end-to-end networks (DispNet).

Modelled on Mayer et al.'s (CVPR 2016) augmentation for DispNet, without their rotations and
vertical shifts, which break the rectification: a common scale of both views, and colour changes
mostly shared by both views plus a small part of each view's own (two cameras differ).

- **Scale** ``s ~ U(scale_range)``: both views resized by ``s`` (bilinear, antialiased when
  shrinking), the disparity multiplied by ``s``. Ground truth is resampled by its nearest valid
  pixel only, never interpolated across invalid ones, so a sparse map (KITTI, pseudo-labels)
  stays sparse and exact: an output pixel is valid where its nearest source pixel is. With a
  training ``crop``, a random window of ``crop / s`` is cut first and resized to exactly
  ``crop`` (the cost follows the crop, not the image); ``s`` is raised where the image is too
  small for the window.
- **Colour**, in this order, on ``[0, 1]`` images: gamma ``U(gamma_range)``, contrast about 0.5
  ``U(contrast_range)``, per-channel gain ``U(colour_range)``, additive brightness
  ``N(0, brightness_std)``, each drawn once for the pair; then each view's own contrast factor
  ``U(1 ± view_contrast)`` and brightness ``N(0, view_brightness_std)``; Gaussian noise of
  standard deviation ``U(0, noise_std)`` per view; clipped to ``[0, 1]``.

:class:`AugmentedStereo` wraps a dataset and draws item ``i``'s parameters from
``numpy.random.SeedSequence([seed, epoch, i])``, so the exact resume of the training loop holds
and each epoch (:meth:`AugmentedStereo.set_epoch`, which the loop calls; it is passed on to the
wrapped dataset) draws new ones.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional
from torch.utils.data import Dataset

from crfstereo._config import JSONConfig
from crfstereo.data.sample import StereoSample
from crfstereo.data.transforms import crop as crop_window
from crfstereo.errors import InputError

__all__ = ["AugmentationConfig", "AugmentedStereo", "augment_colour", "rescale", "resize"]


@dataclass(frozen=True)
class AugmentationConfig(JSONConfig):
    """Ranges of :mod:`crfstereo.data.augmentation` (defaults: ours, modelled on DispNet's)."""

    scale_range: tuple[float, float] = (0.8, 1.2)
    gamma_range: tuple[float, float] = (0.7, 1.5)
    contrast_range: tuple[float, float] = (0.6, 1.4)
    colour_range: tuple[float, float] = (0.8, 1.25)
    brightness_std: float = 0.1
    view_contrast: float = 0.05
    view_brightness_std: float = 0.02
    noise_std: float = 0.02

    def __post_init__(self) -> None:
        for name in ("scale_range", "gamma_range", "contrast_range", "colour_range"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise InputError(f"expected {name} = (low, high) with 0 < low <= high, got "
                                 f"{getattr(self, name)!r}")  # fmt: skip
        for name in ("brightness_std", "view_brightness_std", "noise_std"):
            if not getattr(self, name) >= 0:
                raise InputError(f"expected {name} >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.view_contrast < 1:
            raise InputError(f"expected 0 <= view_contrast < 1, got {self.view_contrast!r}")


def _nearest_index(size: int, new_size: int) -> torch.Tensor:
    """The source pixel nearest to each of ``new_size`` output pixels (pixel centres)."""
    centres = (torch.arange(new_size, dtype=torch.float64) + 0.5) * (size / new_size) - 0.5
    return centres.round().clamp(0, size - 1).long()


def rescale(sample: StereoSample, factor: float) -> StereoSample:
    """Both views resized by ``factor`` (rounded to whole pixels per axis): :func:`resize`."""
    if not (math.isfinite(factor) and factor > 0):
        raise InputError(f"expected a positive scale factor, got {factor!r}")
    _, height, width = sample.left.shape
    return resize(sample, max(1, round(height * factor)), max(1, round(width * factor)))


def resize(sample: StereoSample, height: int, width: int) -> StereoSample:
    """Both views resized to ``height x width`` and the disparity multiplied by the horizontal
    factor; ground truth by its nearest pixel.

    ``sample.calibration`` does not survive (the focal length changes with the scale): the
    result has none.
    """
    _, old_height, old_width = sample.left.shape
    if (height, width) == (old_height, old_width):
        return dataclasses.replace(sample, calibration=None)
    images = torch.stack([sample.left, sample.right])  # (2, 3, H, W)
    shrinking = height < old_height or width < old_width
    images = functional.interpolate(images, size=(height, width), mode="bilinear",
                                    align_corners=False, antialias=shrinking)  # fmt: skip
    changes: dict = {"left": images[0].clamp(0, 1), "right": images[1].clamp(0, 1)}
    rows, columns = _nearest_index(old_height, height), _nearest_index(old_width, width)
    if sample.disparity is not None:
        valid = sample.valid_mask[:, rows][:, :, columns]
        disparity = sample.disparity[:, rows][:, :, columns] * (width / old_width)
        changes["disparity"] = torch.where(valid, disparity, 0.0)
        changes["valid_mask"] = valid
    for name in ("nonoccluded_mask", "left_right_mask"):
        mask = getattr(sample, name)
        if mask is not None:
            changes[name] = mask[:, rows][:, :, columns]
    return dataclasses.replace(sample, calibration=None, **changes)


def augment_colour(
    left: torch.Tensor, right: torch.Tensor, config: AugmentationConfig, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """The colour changes of the module docstring on ``(3, H, W)`` views in ``[0, 1]``."""
    gamma = rng.uniform(*config.gamma_range)
    contrast = rng.uniform(*config.contrast_range)
    gains = torch.as_tensor(rng.uniform(*config.colour_range, size=3), dtype=left.dtype)
    brightness = rng.normal(0.0, config.brightness_std) if config.brightness_std else 0.0
    views = []
    for view in (left, right):
        own_contrast = rng.uniform(1 - config.view_contrast, 1 + config.view_contrast)
        own_brightness = (
            rng.normal(0.0, config.view_brightness_std) if config.view_brightness_std else 0.0
        )
        noise = rng.uniform(0.0, config.noise_std)
        image = view.clamp(0, 1) ** gamma
        image = (image - 0.5) * (contrast * own_contrast) + 0.5
        image = image * gains[:, None, None] + (brightness + own_brightness)
        if noise > 0:
            seed = int(rng.integers(2**62))
            generator = torch.Generator().manual_seed(seed)
            image = image + noise * torch.randn(image.shape, generator=generator, dtype=image.dtype)
        views.append(image.clamp(0, 1))
    return views[0], views[1]


class AugmentedStereo(Dataset):
    """``dataset``'s items, rescaled and recoloured (see the module docstring).

    Args:
        dataset: a map-style dataset of :class:`StereoSample`.
        config: the ranges.
        crop: ``(height, width)`` of every result (a random window, rescaled), or ``None`` for
            the whole pair rescaled; items smaller than ``crop`` are an error.
        seed: the augmentation's seed (non-negative integer).
    """

    def __init__(
        self,
        dataset: Dataset,
        config: AugmentationConfig | None = None,
        *,
        crop: tuple[int, int] | None = None,
        seed: int = 0,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"expected a non-negative integer seed, got {seed!r}")
        if crop is not None and not (len(crop) == 2 and all(int(size) >= 1 for size in crop)):
            raise InputError(f"expected crop = (height, width) of positive sizes, got {crop!r}")
        self.dataset = dataset
        self.config = config or AugmentationConfig()
        self.crop = None if crop is None else (int(crop[0]), int(crop[1]))
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Draw epoch ``epoch``'s parameters; passed on to the wrapped dataset."""
        self.epoch = epoch
        inner = getattr(self.dataset, "set_epoch", None)
        if inner is not None:
            inner(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> StereoSample:
        sample = self.dataset[index]
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, index]))
        factor = rng.uniform(*self.config.scale_range)
        if self.crop is None:
            sample = rescale(sample, factor)
        else:
            sample = self._window(sample, factor, rng)
        left, right = augment_colour(sample.left, sample.right, self.config, rng)
        return dataclasses.replace(sample, left=left, right=right)

    def _window(self, sample: StereoSample, factor: float, rng: np.random.Generator):
        """A random window of ``crop / factor`` resized to ``crop`` (``factor`` raised until the
        window fits in the image)."""
        _, height, width = sample.left.shape
        crop_height, crop_width = self.crop
        if height < crop_height or width < crop_width:
            raise InputError(
                f"expected pairs of at least {crop_height} x {crop_width}, got {height} x "
                f"{width} for '{sample.name}'; fix by choosing a smaller crop or leaving the "
                "pair out"
            )
        factor = max(factor, crop_height / height, crop_width / width)
        window_height = min(height, math.ceil(crop_height / factor))
        window_width = min(width, math.ceil(crop_width / factor))
        top = int(rng.integers(height - window_height + 1))
        left = int(rng.integers(width - window_width + 1))
        window = crop_window(sample, top, left, window_height, window_width)
        return resize(window, crop_height, crop_width)
