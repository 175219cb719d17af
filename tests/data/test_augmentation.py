"""crfstereo.data.augmentation: scale keeps the disparity geometry and sparse ground truth exact;
colour stays in [0, 1] and is deterministic per (seed, epoch, index)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crfstereo.data import AugmentationConfig, AugmentedStereo, StereoSample, build_dataset
from crfstereo.data.augmentation import augment_colour, rescale
from crfstereo.errors import InputError


def _sparse_sample(height: int = 40, width: int = 60) -> StereoSample:
    generator = torch.Generator().manual_seed(0)
    left = torch.rand(3, height, width, generator=generator)
    disparity = torch.rand(1, height, width, generator=generator) * 20 + 1
    valid = torch.rand(1, height, width, generator=generator) > 0.6
    return StereoSample(left, left.flip(-1), torch.where(valid, disparity, 0.0), valid, "sparse")


def test_rescale_multiplies_the_disparity_and_keeps_sparse_ground_truth_exact():
    sample = _sparse_sample()
    scaled = rescale(sample, 2.0)
    assert scaled.left.shape == (3, 80, 120) and scaled.disparity.shape == (1, 80, 120)
    # every output pixel takes its nearest source pixel: a 2x upscale repeats each one twice
    expected = sample.disparity.repeat_interleave(2, 1).repeat_interleave(2, 2) * 2
    assert torch.equal(scaled.valid_mask, sample.valid_mask.repeat_interleave(2, 1)
                       .repeat_interleave(2, 2))  # fmt: skip
    assert torch.allclose(scaled.disparity, expected)
    # no value between a valid and an invalid pixel: invalid stays exactly 0
    assert torch.all(scaled.disparity[~scaled.valid_mask] == 0)
    assert scaled.calibration is None


def test_rescale_of_a_synthetic_pair_keeps_the_views_matching():
    pair = build_dataset("synthetic", None, num_samples=1, height=64, width=96, max_disparity=16,
                         seed=3)[0]  # fmt: skip
    scaled = rescale(pair, 1.5)
    # warp the scaled right view by the scaled disparity: it should reproduce the scaled left
    _, height, width = scaled.left.shape
    columns = torch.arange(width).float()[None, :] - scaled.disparity[0]
    grid_x = columns / (width - 1) * 2 - 1
    grid_y = torch.linspace(-1, 1, height)[:, None].expand(height, width)
    grid = torch.stack([grid_x, grid_y], dim=-1)[None]
    warped = torch.nn.functional.grid_sample(scaled.right[None], grid, align_corners=True)[0]
    visible = (columns >= 0) & scaled.nonoccluded_mask[0] if scaled.nonoccluded_mask is not None \
        else columns >= 0  # fmt: skip
    error = (warped - scaled.left).abs().mean(0)[visible].median()
    unscaled = rescale(pair, 1.0)
    assert error < 0.006  # measured 0.0026; the disparity left unscaled gives 0.015
    assert unscaled.left.shape == pair.left.shape


def test_colour_augmentation_stays_in_range_and_changes_both_views_alike():
    sample = _sparse_sample()
    config = AugmentationConfig(view_contrast=0.0, view_brightness_std=0.0, noise_std=0.0)
    left, right = augment_colour(sample.left, sample.left.clone(), config,
                                 np.random.default_rng(1))  # fmt: skip
    assert left.min() >= 0 and left.max() <= 1
    assert torch.equal(left, right)  # shared changes only
    assert not torch.allclose(left, sample.left)
    left, right = augment_colour(sample.left, sample.left.clone(), AugmentationConfig(),
                                 np.random.default_rng(1))  # fmt: skip
    assert not torch.equal(left, right)  # each view's own part


def test_augmented_dataset_is_deterministic_per_epoch_and_gives_the_crop():
    base = build_dataset("synthetic", None, num_samples=3, height=48, width=80, max_disparity=8)
    augmented = AugmentedStereo(base, crop=(32, 64), seed=5)
    first = augmented[1]
    assert torch.equal(first.left, augmented[1].left)
    assert first.left.shape == (3, 32, 64) and first.disparity.shape == (1, 32, 64)
    augmented.set_epoch(1)
    assert not torch.equal(first.left, augmented[1].left)
    whole = AugmentedStereo(base, AugmentationConfig(scale_range=(0.5, 0.5)))[0]
    assert whole.left.shape == (3, 24, 40)
    with pytest.raises(InputError, match="at least 50 x 72"):
        AugmentedStereo(base, crop=(50, 72))[0]


def test_a_window_at_scale_one_is_the_crop_of_the_original():
    base = build_dataset("synthetic", None, num_samples=1, height=48, width=80, max_disparity=8)
    augmented = AugmentedStereo(base, AugmentationConfig(scale_range=(1.0, 1.0)), crop=(32, 64))
    window = augmented[0]
    original = base[0]
    # find the window by its disparity: one of the offsets matches exactly
    matches = [
        (top, left)
        for top in range(17)
        for left in range(17)
        if torch.equal(original.disparity[:, top : top + 32, left : left + 64], window.disparity)
    ]
    assert matches


def test_bad_ranges_are_rejected():
    with pytest.raises(InputError, match="scale_range"):
        AugmentationConfig(scale_range=(1.2, 0.8))
    with pytest.raises(InputError, match="noise_std"):
        AugmentationConfig(noise_std=-1)
    with pytest.raises(InputError, match="positive scale factor"):
        rescale(_sparse_sample(), 0.0)
    assert dataclasses.asdict(AugmentationConfig())["scale_range"] == (0.8, 1.2)
