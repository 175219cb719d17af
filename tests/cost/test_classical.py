import pytest
import torch

from crfstereo.cost.classical import CensusCost, census_cost, census_transform
from crfstereo.errors import InputError
from crfstereo.readout import winner_take_all


def _shifted_pair(disparity: int, height: int = 40, width: int = 64):
    generator = torch.Generator().manual_seed(1)
    scene = torch.rand(1, 3, height, width + disparity, generator=generator)
    left = scene[..., :width]
    right = scene[..., disparity:]  # right(x - d) = scene(x) = left(x): x_right = x_left - d
    return left.contiguous(), right.contiguous()


def test_census_recovers_a_constant_shift():
    left, right = _shifted_pair(5)
    cost, mask = census_cost(left, right, 12)
    disparity = winner_take_all(cost, mask)
    interior = disparity[..., 5:-5, 12:-5]
    assert (interior == 5).float().mean() > 0.99


def test_census_mask_and_range():
    left, right = _shifted_pair(2)
    cost, mask = census_cost(left, right, 6)
    assert cost.shape == (1, 6, 40, 64) and mask.shape == (1, 6, 1, 64)
    assert mask.dtype == torch.bool and not mask[0, 3, 0, 2] and mask[0, 3, 0, 3]
    assert torch.isfinite(cost).all() and cost.min() >= 0 and cost.max() <= 1


def test_census_transform_counts_darker_neighbours():
    grey = torch.arange(9.0).view(1, 1, 3, 3)
    codes = census_transform(grey, window=(3, 3))
    assert codes.shape == (1, 8, 3, 3)
    assert codes[0, :, 1, 1].sum() == 4  # 0..3 are darker than the centre value 4


def test_module_equals_function():
    left, right = _shifted_pair(3)
    expected = census_cost(left, right, 8)[0]
    assert torch.equal(CensusCost()(left, right, 8)[0], expected)


def test_batch_consistency():
    left_a, right_a = _shifted_pair(2)
    left_b, right_b = _shifted_pair(4)
    batch = census_cost(torch.cat([left_a, left_b]), torch.cat([right_a, right_b]), 8)[0]
    assert torch.equal(batch[1:], census_cost(left_b, right_b, 8)[0])


def test_census_rejects_bad_input():
    left, right = _shifted_pair(2)
    with pytest.raises(InputError, match="same shape"):
        census_cost(left, right[..., :-1], 4)
    with pytest.raises(InputError, match="max_disparity"):
        census_cost(left, right, 0)
    with pytest.raises(InputError, match="odd census window"):
        census_transform(left[:, :1], window=(4, 5))
