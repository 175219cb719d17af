"""The Numba kernels of the post-processing stages and of WTA equal the PyTorch stages."""

from __future__ import annotations

import pytest
import torch

from crfstereo.errors import InputError
from crfstereo.postprocess import (
    fill_mismatches,
    fill_occlusions,
    left_right_check,
    median_filter,
    thresholded_gaussian_filter,
)
from crfstereo.postprocess.lr_check import MISMATCH
from crfstereo.readout import winner_take_all


def _views(B=2, D=12, H=17, W=23, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.arange(W).view(1, 1, 1, W)
    d = torch.arange(D).view(1, D, 1, 1)
    cost_left = torch.rand(B, D, H, W, generator=g)
    cost_right = torch.rand(B, D, H, W, generator=g)
    return cost_left, cost_right, x - d >= 0, x + d <= W - 1


@pytest.mark.parametrize("layout", ["contiguous", "disparity-last", "strided"])
@pytest.mark.parametrize("masked", [False, True])
def test_winner_take_all_numba_equals_torch(layout, masked):
    # contiguous: the label-major row kernel; the others: the per-pixel kernel
    cost, _, mask, _ = _views()
    cost[:, 3:5] = cost[:, 2:3]  # ties: the first label wins in both
    if layout == "disparity-last":  # SGM's buffer, seen as (B, D, H, W)
        cost = cost.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    elif layout == "strided":  # every other column of a wider volume
        cost = torch.cat([cost, cost.flip(-1)], dim=-1)[..., ::2]
        mask = torch.cat([mask, mask], dim=-1)[..., ::2]
    mask = mask if masked else None
    expected = winner_take_all(cost, mask, engine="torch")
    assert torch.equal(winner_take_all(cost, mask, engine="numba"), expected)


def test_winner_take_all_kernels_agree_on_ties_nan_and_unmatched_first_labels():
    from crfstereo.readout._numba import winner_take_all_kernel, winner_take_all_rows

    cost, _, mask, _ = _views(B=1, D=9, H=5, W=37, seed=3)
    cost[:, 4] = cost[:, 1]  # ties
    cost[0, 0, 2, :5] = float("nan")  # NaN compares false in both
    cost[0, 6, 1, 3:9] = float("nan")
    mask = mask.expand_as(cost).clone()
    mask[0, :3, 3, 10:20] = False  # the first labels without a match
    for masked in (False, True):
        outputs = []
        for kernel in (winner_take_all_kernel, winner_take_all_rows):
            out = torch.full((1, 5, 37), -1.0)
            kernel(cost.numpy(), mask.numpy(), masked, out.numpy())
            outputs.append(out)
        assert torch.equal(outputs[0], outputs[1])
        assert (outputs[0] >= 0).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_left_right_check_and_fills_numba_equal_torch(seed):
    cost_left, cost_right, mask_left, mask_right = _views(seed=seed)
    D = cost_left.shape[1]
    left = winner_take_all(cost_left, mask_left)
    right = winner_take_all(cost_right, mask_right)
    labels = left_right_check(left, right, max_disparity=D, engine="torch")
    assert torch.equal(left_right_check(left, right, max_disparity=D, engine="numba"), labels)
    assert (labels == MISMATCH).any()  # random costs: all three labels occur
    filled = fill_occlusions(left, labels)
    expected = fill_mismatches(filled, labels, engine="torch")
    assert torch.equal(fill_mismatches(filled, labels, engine="numba"), expected)


def test_fill_mismatches_all_mismatched_keeps_values():
    disparity = torch.rand(1, 1, 4, 5)
    labels = torch.full((1, 1, 4, 5), MISMATCH)
    for engine in ("torch", "numba"):
        assert torch.equal(fill_mismatches(disparity, labels, engine=engine), disparity)


@pytest.mark.parametrize("kernel_size", [1, 3, 5])
def test_median_numba_equals_torch(kernel_size):
    g = torch.Generator().manual_seed(2)
    disparity = (torch.rand(2, 1, 9, 13, generator=g) * 8).round()  # many ties
    expected = median_filter(disparity, kernel_size=kernel_size, engine="torch")
    assert torch.equal(median_filter(disparity, kernel_size=kernel_size, engine="numba"), expected)


@pytest.mark.parametrize(("sigma", "threshold"), [(7.74, 5.0), (4.64, 5.0), (6.0, 2.0), (1.0, 0.5)])
def test_thresholded_gaussian_numba_equals_torch(sigma, threshold):
    g = torch.Generator().manual_seed(3)
    disparity = torch.rand(2, 1, 40, 60, generator=g) * 20 + torch.linspace(0, 30, 60)
    expected = thresholded_gaussian_filter(
        disparity, sigma=sigma, threshold=threshold, engine="torch"
    )
    out = thresholded_gaussian_filter(disparity, sigma=sigma, threshold=threshold, engine="numba")
    # the same sums in the same order; the reference's multiply-add may be fused or not
    torch.testing.assert_close(out, expected, rtol=1e-6, atol=0)


def test_engine_errors():
    disparity = torch.rand(1, 1, 4, 5, requires_grad=True)
    with pytest.raises(InputError, match="engine 'numba' of median_filter runs CPU tensors"):
        median_filter(disparity, engine="numba")
    with pytest.raises(InputError, match="expected engine in"):
        thresholded_gaussian_filter(disparity.detach(), sigma=1, threshold=1, engine="fast")
