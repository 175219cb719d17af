"""The photometric loss: warp, SSIM, SSIM + L1 over a mask (crfstereo.losses.photometric)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from crfstereo.errors import InputError
from crfstereo.losses import (
    PhotometricLoss,
    photometric_error,
    photometric_loss,
    structural_similarity,
    warp_right_to_left,
)


def _texture(height: int, width: int, *, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """A smooth random texture ``(1, 3, H, W)`` in [0, 1]: its row profile has gradients the
    warp can follow (white noise would make the loss flat between integer shifts)."""
    generator = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, height, width // 3 + 2, generator=generator, dtype=dtype)
    return F.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=True)


def _shifted_pair(shift: float, height: int = 6, width: int = 24, seed: int = 0):
    """``(left, right)`` with ``left(x) = right(x - shift)`` exactly (both cut from one wide
    texture sampled at integer and shifted columns)."""
    base = _texture(height, width + 8, seed=seed)
    right = base[..., 4 : 4 + width]
    disparity = torch.full((1, 1, height, width + 8), float(shift), dtype=base.dtype)
    warped, _ = warp_right_to_left(base, disparity)
    left = warped[..., 4 : 4 + width]
    return left.contiguous(), right.contiguous()


def _loop_warp(right: torch.Tensor, disparity: torch.Tensor):
    """The obvious reference: one pixel at a time, linear interpolation along the row."""
    B, C, H, W = right.shape
    warped = torch.zeros_like(right)
    inside = torch.zeros(B, 1, H, W, dtype=torch.bool)
    for b in range(B):
        for y in range(H):
            for x in range(W):
                source = x - float(disparity[b, 0, y, x])
                if 0 <= source <= W - 1:
                    inside[b, 0, y, x] = True
                    x0 = min(math.floor(source), W - 2)
                    t = source - x0
                    for c in range(C):
                        warped[b, c, y, x] = (1 - t) * right[b, c, y, x0] + t * right[
                            b, c, y, x0 + 1
                        ]
    return warped, inside


def _loop_ssim(image: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """SSIM by its formula on each 3x3 window, reflection at the border."""
    B, C, H, W = image.shape

    def reflect(index: int, size: int) -> int:
        return -index if index < 0 else 2 * (size - 1) - index if index >= size else index

    result = torch.zeros_like(image)
    for b in range(B):
        for c in range(C):
            for y in range(H):
                for x in range(W):
                    xs, ys = [], []
                    for dy in (-1, 0, 1):
                        for dx in (-1, 0, 1):
                            row, column = reflect(y + dy, H), reflect(x + dx, W)
                            xs.append(float(image[b, c, row, column]))
                            ys.append(float(other[b, c, row, column]))
                    mx, my = sum(xs) / 9, sum(ys) / 9
                    vx = sum(v * v for v in xs) / 9 - mx * mx
                    vy = sum(v * v for v in ys) / 9 - my * my
                    cxy = sum(u * v for u, v in zip(xs, ys, strict=True)) / 9 - mx * my
                    c1, c2 = 0.01**2, 0.03**2
                    result[b, c, y, x] = ((2 * mx * my + c1) * (2 * cxy + c2)) / (
                        (mx * mx + my * my + c1) * (vx + vy + c2)
                    )
    return result


# --- the warp -------------------------------------------------------------------------------


def test_warp_matches_the_per_pixel_loop():
    generator = torch.Generator().manual_seed(1)
    right = torch.rand(2, 3, 3, 7, generator=generator, dtype=torch.float64)
    disparity = torch.rand(2, 1, 3, 7, generator=generator, dtype=torch.float64) * 9 - 1
    disparity[0, 0, 0, :4] = torch.tensor([0.0, 1.0, 3.0, 6.0], dtype=torch.float64)  # integers
    warped, inside = warp_right_to_left(right, disparity)
    expected, expected_inside = _loop_warp(right, disparity)
    assert torch.equal(inside, expected_inside)
    assert 0 < int(inside.sum()) < inside.numel()  # both cases occur
    torch.testing.assert_close(warped * inside, expected * inside, rtol=0, atol=1e-12)


def test_warp_matches_grid_sample_inside_the_image():
    generator = torch.Generator().manual_seed(2)
    right = torch.rand(1, 2, 4, 9, generator=generator, dtype=torch.float64)
    disparity = torch.rand(1, 1, 4, 9, generator=generator, dtype=torch.float64) * 6
    warped, inside = warp_right_to_left(right, disparity)
    B, _, H, W = right.shape
    columns = torch.arange(W, dtype=torch.float64).view(1, 1, W) - disparity[:, 0]
    rows = torch.arange(H, dtype=torch.float64).view(1, H, 1).expand(B, H, W)
    grid = torch.stack([2 * columns / (W - 1) - 1, 2 * rows / (H - 1) - 1], dim=-1)
    expected = F.grid_sample(right, grid, mode="bilinear", align_corners=True)
    torch.testing.assert_close(warped * inside, expected * inside, rtol=0, atol=1e-12)


def test_warp_by_an_integer_shift_is_a_roll_and_marks_the_left_border_outside():
    right = torch.rand(1, 3, 2, 10, dtype=torch.float64)
    disparity = torch.full((1, 1, 2, 10), 3.0, dtype=torch.float64)
    warped, inside = warp_right_to_left(right, disparity)
    assert torch.equal(inside[0, 0], torch.arange(10).expand(2, 10) >= 3)
    torch.testing.assert_close(warped[..., 3:], right[..., :7], rtol=0, atol=0)


# --- SSIM -----------------------------------------------------------------------------------


def test_ssim_matches_the_per_window_formula():
    generator = torch.Generator().manual_seed(3)
    image = torch.rand(1, 2, 4, 5, generator=generator, dtype=torch.float64)
    other = (image + 0.2 * torch.rand(1, 2, 4, 5, generator=generator, dtype=torch.float64)) / 1.2
    torch.testing.assert_close(
        structural_similarity(image, other), _loop_ssim(image, other), rtol=1e-10, atol=1e-12
    )


def test_ssim_of_an_image_with_itself_is_one():
    image = torch.rand(2, 3, 5, 6, dtype=torch.float64)
    torch.testing.assert_close(
        structural_similarity(image, image), torch.ones_like(image), rtol=0, atol=1e-12
    )


# --- the loss -------------------------------------------------------------------------------


def _all(left: torch.Tensor) -> torch.Tensor:
    B, _, H, W = left.shape
    return torch.ones(B, 1, H, W, dtype=torch.bool)


def test_the_true_disparity_gives_zero_loss_and_a_wrong_one_a_larger_loss():
    left, right = _shifted_pair(3.0)
    mask = _all(left)
    losses = {
        shift: float(photometric_loss(left, right, torch.full_like(left[:, :1], shift), mask))
        for shift in (1.0, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0)
    }
    assert losses[3.0] < 1e-12
    assert all(losses[shift] > 1e-4 for shift in losses if shift != 3.0)
    assert losses[2.0] > losses[2.5] > losses[3.0] < losses[3.5] < losses[4.0]


def test_a_fractional_true_disparity_gives_zero_loss():
    left, right = _shifted_pair(2.25, seed=4)
    loss = photometric_loss(left, right, torch.full_like(left[:, :1], 2.25), _all(left))
    assert float(loss) < 1e-12


@pytest.mark.parametrize("alpha", [0.85, 0.0, 1.0])
def test_gradcheck_in_the_disparity(alpha):
    left, right = _shifted_pair(2.0, height=4, width=10, seed=5)
    generator = torch.Generator().manual_seed(6)
    # away from integers, where the linear interpolation has a kink
    disparity = 1.2 + 1.6 * torch.rand(1, 1, 4, 10, generator=generator, dtype=torch.float64)
    disparity = disparity.requires_grad_()
    mask = torch.rand(1, 1, 4, 10, generator=generator) > 0.3

    def loss(d):
        return photometric_loss(left, right, d, mask, alpha=alpha)

    assert torch.autograd.gradcheck(loss, (disparity,), eps=1e-6, atol=1e-7)


def test_gradcheck_in_both_images():
    left, right = _shifted_pair(2.0, height=3, width=8, seed=7)
    disparity = torch.full((1, 1, 3, 8), 1.7, dtype=torch.float64)
    mask = _all(left)
    inputs = (left.clone().requires_grad_(), right.clone().requires_grad_())
    assert torch.autograd.gradcheck(
        lambda a, b: photometric_loss(a, b, disparity, mask), inputs, eps=1e-6, atol=1e-7
    )


@pytest.mark.parametrize("start", [2.4, 3.6])
def test_the_gradient_points_toward_the_true_shift(start):
    left, right = _shifted_pair(3.0, seed=8)
    disparity = torch.full_like(left[:, :1], start).requires_grad_()
    photometric_loss(left, right, disparity, _all(left)).backward()
    step = -disparity.grad.sum()  # gradient descent on a common shift
    assert float(step) * (3.0 - start) > 0


def test_gradient_descent_on_the_disparity_finds_the_shift():
    left, right = _shifted_pair(3.0, seed=9)
    disparity = torch.full_like(left[:, :1], 2.3).requires_grad_()
    optimizer = torch.optim.Adam([disparity], lr=0.05)
    for _ in range(150):
        optimizer.zero_grad()
        photometric_loss(left, right, disparity, _all(left)).backward()
        optimizer.step()
    inner = disparity.detach()[..., 1:-1, 4:-1]  # away from the borders' reflected windows
    assert float((inner - 3.0).abs().median()) < 0.05


def test_masked_pixels_have_exactly_zero_gradient():
    left, right = _shifted_pair(2.0, height=6, width=12, seed=10)
    disparity = torch.full((1, 1, 6, 12), 1.6, dtype=torch.float64, requires_grad=True)
    mask = torch.zeros(1, 1, 6, 12, dtype=torch.bool)
    mask[..., 1:3, 4:8] = True
    photometric_loss(left, right, disparity, mask).backward()
    # outside the mask's 3x3 dilation (SSIM's windows) the gradient is exactly zero
    near = F.max_pool2d(mask.double(), 3, 1, padding=1).bool()
    assert torch.count_nonzero(disparity.grad[~near]) == 0
    assert torch.count_nonzero(disparity.grad[mask]) == int(mask.sum())
    # with the L1 term alone, every masked-out pixel gets exactly zero
    disparity.grad = None
    photometric_loss(left, right, disparity, mask, alpha=0.0).backward()
    assert torch.count_nonzero(disparity.grad[~mask]) == 0


def test_the_loss_ignores_what_lies_outside_the_mask_and_the_image():
    left, right = _shifted_pair(2.0, seed=11)
    disparity = torch.full_like(left[:, :1], 2.0)
    mask = _all(left)
    mask[..., :, 10:] = False
    spoiled = left.clone()
    spoiled[..., :, 12:] = 7.0  # beyond the SSIM window of every masked pixel
    base = photometric_loss(left, right, disparity, mask)
    assert float(photometric_loss(spoiled, right, disparity, mask)) == pytest.approx(float(base))
    far = disparity.clone()
    far[..., :, :2] = 50.0  # samples outside the right image: left out, not clamped in
    error, inside = photometric_error(left, right, far)
    assert not inside[..., :, :3].any() and inside[..., :, 3:].all()  # SSIM's window: one more
    _, inside = photometric_error(left, right, far, alpha=0.0)
    assert not inside[..., :, :2].any() and inside[..., :, 2:].all()


def test_an_empty_mask_gives_zero_with_a_zero_gradient():
    left, right = _shifted_pair(2.0)
    disparity = torch.full_like(left[:, :1], 1.5).requires_grad_()
    loss = photometric_loss(left, right, disparity, torch.zeros_like(_all(left)))
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.count_nonzero(disparity.grad) == 0


def test_batch_consistency_and_module_equals_function():
    pairs = [_shifted_pair(2.0, seed=12), _shifted_pair(3.0, seed=13)]
    left = torch.cat([pair[0] for pair in pairs])
    right = torch.cat([pair[1] for pair in pairs])
    disparity = torch.full_like(left[:, :1], 2.5)
    mask = _all(left)
    error, _ = photometric_error(left, right, disparity)
    for index, (one_left, one_right) in enumerate(pairs):
        alone, _ = photometric_error(one_left, one_right, disparity[index : index + 1])
        torch.testing.assert_close(error[index : index + 1], alone, rtol=0, atol=1e-14)
    module = PhotometricLoss(alpha=0.85)
    assert float(module(left, right, disparity, mask)) == float(
        photometric_loss(left, right, disparity, mask)
    )


def test_float32_works_and_follows_the_inputs():
    left, right = (image.float() for image in _shifted_pair(2.0))
    loss = photometric_loss(left, right, torch.full_like(left[:, :1], 2.0), _all(left))
    assert loss.dtype == torch.float32 and float(loss) < 1e-5


# --- bad input ------------------------------------------------------------------------------


def test_bad_shapes_and_dtypes_are_refused():
    left, right = _shifted_pair(2.0, height=4, width=8)
    disparity = torch.full((1, 1, 4, 8), 2.0, dtype=torch.float64)
    mask = torch.ones(1, 1, 4, 8, dtype=torch.bool)
    with pytest.raises(InputError, match=r"left image of shape \(B, C, H, W\)"):
        photometric_loss(left[0], right, disparity, mask)
    with pytest.raises(InputError, match="one shape and dtype"):
        photometric_loss(left, right[..., :7], disparity, mask)
    with pytest.raises(InputError, match="floating-point left image"):
        photometric_loss((left * 255).to(torch.uint8), right, disparity, mask)
    with pytest.raises(InputError, match=r"disparity of shape \(B, 1, H, W\)"):
        photometric_loss(left, right, disparity[..., :7], mask)
    with pytest.raises(InputError, match="disparity of the images' dtype"):
        photometric_loss(left, right, disparity.float(), mask)
    with pytest.raises(InputError, match="bool mask"):
        photometric_loss(left, right, disparity, mask.double())
    with pytest.raises(InputError, match=r"mask of shape \(B, 1, H, W\)"):
        photometric_loss(left, right, disparity, mask[..., :3, :])
    with pytest.raises(InputError, match="alpha in"):
        photometric_loss(left, right, disparity, mask, alpha=1.5)
    with pytest.raises(InputError, match="alpha in"):
        PhotometricLoss(alpha=-0.1)
    with pytest.raises(InputError, match="at least 2 x 2"):
        structural_similarity(left[..., :1, :], right[..., :1, :])
    with pytest.raises(InputError, match="at least 2 pixels wide"):
        warp_right_to_left(right[..., :1], disparity[..., :1])
