"""Crops on StereoSample."""

from __future__ import annotations

import pytest
import torch

from crfstereo.data import StereoSample, center_crop, collate_samples, crop, random_crop
from crfstereo.errors import InputError


def _sample(height=6, width=9, ground_truth=True):
    grid = torch.arange(height * width, dtype=torch.float32).reshape(1, height, width)
    disparity = grid if ground_truth else None
    valid = grid % 2 == 0 if ground_truth else None
    return StereoSample(
        left=grid.expand(3, -1, -1) / grid.max(),
        right=1 - grid.expand(3, -1, -1) / grid.max(),
        disparity=disparity,
        valid_mask=valid,
        nonoccluded_mask=valid,
        name="toy/0",
        max_disparity=4,
    )


def test_crop_cuts_every_field_at_one_window():
    sample = _sample()
    cut = crop(sample, 1, 2, 3, 4)
    for field in ("left", "right", "disparity", "valid_mask", "nonoccluded_mask"):
        torch.testing.assert_close(getattr(cut, field), getattr(sample, field)[..., 1:4, 2:6])
    assert cut.name == "toy/0" and cut.max_disparity == 4
    assert crop(_sample(ground_truth=False), 0, 0, 2, 2).disparity is None


def test_center_crop_position():
    cut = center_crop(_sample(), 2, 5)
    torch.testing.assert_close(cut.disparity, _sample().disparity[..., 2:4, 2:7])


def test_random_crop_is_seeded_and_batches():
    sample = _sample()
    first = random_crop(sample, 3, 4, torch.Generator().manual_seed(0))
    again = random_crop(sample, 3, 4, torch.Generator().manual_seed(0))
    torch.testing.assert_close(first.disparity, again.disparity)
    generator = torch.Generator().manual_seed(1)
    tops_lefts = set()
    for _ in range(30):
        cut = random_crop(sample, 3, 4, generator)
        value = int(cut.disparity[0, 0, 0])
        tops_lefts.add(divmod(value, 9))
    assert all(0 <= top <= 3 and 0 <= left <= 5 for top, left in tops_lefts)
    assert len(tops_lefts) > 5
    batch = collate_samples([random_crop(sample, 3, 4, generator) for _ in range(2)])
    assert batch["left"].shape == (2, 3, 3, 4)
    assert random_crop(sample, 6, 9).disparity.shape == (1, 6, 9)


def test_bad_crop_sizes():
    with pytest.raises(InputError, match=r"expected a crop of 1..6 x 1..9 .*'toy/0'.*got 7 x 4"):
        random_crop(_sample(), 7, 4)
    with pytest.raises(InputError, match="got 0 x 4"):
        center_crop(_sample(), 0, 4)
    with pytest.raises(InputError, match="crop window inside"):
        crop(_sample(), 4, 0, 3, 3)


def test_crop_moves_the_principal_point_with_the_window():
    from dataclasses import replace

    from crfstereo.io import StereoCalibration

    calibration = StereoCalibration(focal_length=10.0, baseline=0.1, cx=4.0, cy=2.5, doffs=1.0)
    cut = crop(replace(_sample(), calibration=calibration), 1, 2, 3, 4).calibration
    assert (cut.cx, cut.cy, cut.width, cut.height) == (2.0, 1.5, 4, 3)
    assert (cut.focal_length, cut.baseline, cut.doffs) == (10.0, 0.1, 1.0)
    centred = crop(replace(_sample(), calibration=replace(calibration, cx=None)), 0, 1, 6, 7)
    assert centred.calibration.cx == 3.0  # the image centre (9 - 1) / 2, then 1 to the left
    wrong = replace(_sample(), calibration=replace(calibration, width=10))
    with pytest.raises(InputError, match=r"calibration of 'toy/0' is for 10x\? .*pair is 9x6"):
        crop(wrong, 0, 0, 2, 2)
