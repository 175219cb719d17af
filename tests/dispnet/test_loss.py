from __future__ import annotations

import pytest
import torch

from crfstereo.dispnet import downsample_disparity, multiscale_loss
from crfstereo.errors import InputError


def test_downsample_is_masked_block_mean_over_factor():
    disparity = torch.tensor([[[[4.0, 8.0, 2.0], [6.0, 100.0, 2.0]]]])
    valid = torch.tensor([[[[True, True, True], [True, False, False]]]])
    small, small_valid = downsample_disparity(disparity, valid, 2, (1, 2))
    # Block 1: mean(4, 8, 6) / 2 = 3; block 2: 2 / 2 = 1 (the padding column is invalid).
    torch.testing.assert_close(small, torch.tensor([[[[3.0, 1.0]]]]))
    assert small_valid.all()
    _, none_valid = downsample_disparity(disparity, torch.zeros_like(valid), 2, (1, 2))
    assert not none_valid.any()


def test_perfect_predictions_give_zero_loss():
    disparity = 8 * torch.rand(2, 1, 16, 16)
    valid = torch.ones_like(disparity, dtype=torch.bool)
    predictions = [downsample_disparity(disparity, valid, s, (16 // s, 16 // s))[0] for s in (2, 4)]
    loss, logged = multiscale_loss(predictions, disparity, valid, weights=(1.0, 0.5), scales=(2, 4))
    assert float(loss) == 0.0 and set(logged) == {"epe_pr1", "epe_pr2"}


def test_loss_is_weighted_sum_of_scale_errors():
    disparity = torch.zeros(1, 1, 8, 8)
    valid = torch.ones_like(disparity, dtype=torch.bool)
    predictions = [torch.full((1, 1, 4, 4), 1.0), torch.full((1, 1, 2, 2), 2.0)]
    loss, logged = multiscale_loss(
        predictions, disparity, valid, weights=(1.0, 0.25), scales=(2, 4)
    )
    assert float(logged["epe_pr1"]) == 1.0 and float(logged["epe_pr2"]) == 2.0
    assert float(loss) == pytest.approx(1.0 + 0.25 * 2.0)


def test_masked_pixels_give_exactly_zero_gradient():
    generator = torch.Generator().manual_seed(0)
    disparity = 5 * torch.rand(1, 1, 8, 8, generator=generator)
    valid = torch.ones_like(disparity, dtype=torch.bool)
    valid[..., :4, :4] = False  # the top-left 2x2 block of pr1 (scale 2) has no valid pixel
    garbage = disparity.clone()
    garbage[~valid] = 1e6  # whatever sits under the mask must not matter

    def gradient(target):
        prediction = torch.rand(1, 1, 4, 4, generator=torch.Generator().manual_seed(1))
        prediction.requires_grad_(True)
        loss, _ = multiscale_loss([prediction], target, valid, weights=(1.0,), scales=(2,))
        loss.backward()
        return loss.detach(), prediction.grad

    loss, grad = gradient(disparity)
    garbage_loss, garbage_grad = gradient(garbage)
    assert (grad[..., :2, :2] == 0).all()
    assert (grad[..., 2:, 2:] != 0).all()
    assert torch.equal(loss, garbage_loss) and torch.equal(grad, garbage_grad)


def test_bad_input():
    disparity = torch.zeros(1, 1, 8, 8)
    valid = torch.ones_like(disparity, dtype=torch.bool)
    with pytest.raises(InputError, match="one weight and one scale"):
        multiscale_loss(
            [torch.zeros(1, 1, 4, 4)], disparity, valid, weights=(1.0, 1.0), scales=(2,)
        )
    with pytest.raises(InputError, match="bool valid_mask"):
        multiscale_loss(
            [torch.zeros(1, 1, 4, 4)], disparity, valid.float(), weights=(1.0,), scales=(2,)
        )
    with pytest.raises(InputError, match="covering"):
        downsample_disparity(disparity, valid, 2, (2, 2))
