from __future__ import annotations

import pytest
import torch

from crfstereo.dispnet import Correlation1D, correlation_1d
from crfstereo.errors import InputError


def _naive_correlation(left, right, max_displacement, stride=1):
    B, C, H, W = left.shape
    displacements = list(range(0, max_displacement + 1, stride))
    output = torch.zeros(B, len(displacements), H, W, dtype=left.dtype)
    for b in range(B):
        for k, d in enumerate(displacements):
            for y in range(H):
                for x in range(W):
                    if x - d >= 0:
                        output[b, k, y, x] = (
                            sum(left[b, c, y, x] * right[b, c, y, x - d] for c in range(C)) / C
                        )
    return output


@pytest.mark.parametrize(("max_displacement", "stride"), [(0, 1), (3, 1), (4, 2), (9, 3)])
def test_matches_naive_loop(max_displacement, stride):
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(2, 3, 4, 7, generator=generator, dtype=torch.float64)
    right = torch.randn(2, 3, 4, 7, generator=generator, dtype=torch.float64)
    expected = _naive_correlation(left, right, max_displacement, stride)
    actual = correlation_1d(left, right, max_displacement, stride=stride)
    assert actual.shape == (2, max_displacement // stride + 1, 4, 7)
    torch.testing.assert_close(actual, expected)


def test_shifted_copy_peaks_at_the_shift():
    # right(x) = left(x + 3): left x matches right x - 3, a disparity of 3.
    generator = torch.Generator().manual_seed(1)
    left = torch.randn(1, 16, 5, 30, generator=generator)
    right = torch.roll(left, shifts=-3, dims=-1)
    similarity = correlation_1d(left, right, 6)
    assert (similarity[..., 6:-3].argmax(dim=1) == 3).all()


def test_unmatched_columns_are_zero():
    left = torch.ones(1, 2, 3, 5)
    similarity = correlation_1d(left, left, 7)
    for d in range(8):
        assert (similarity[0, d, :, : min(d, 5)] == 0).all()
        assert (similarity[0, d, :, d:] == 1).all()


@pytest.mark.parametrize(("max_displacement", "stride"), [(3, 1), (4, 2), (7, 1)])
def test_gradcheck_float64(max_displacement, stride):
    generator = torch.Generator().manual_seed(2)
    left = torch.randn(2, 2, 3, 5, generator=generator, dtype=torch.float64, requires_grad=True)
    right = torch.randn(2, 2, 3, 5, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, b: correlation_1d(a, b, max_displacement, stride=stride), (left, right)
    )


def test_backward_matches_autograd_of_the_naive_loop():
    generator = torch.Generator().manual_seed(4)
    left = torch.randn(1, 3, 2, 6, generator=generator, dtype=torch.float64, requires_grad=True)
    right = torch.randn(1, 3, 2, 6, generator=generator, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(1, 4, 2, 6, generator=generator, dtype=torch.float64)
    expected = torch.autograd.grad(
        (_naive_correlation(left, right, 3) * weights).sum(), (left, right)
    )
    actual = torch.autograd.grad((correlation_1d(left, right, 3) * weights).sum(), (left, right))
    for a, b in zip(actual, expected, strict=True):
        torch.testing.assert_close(a, b)


def test_module_equals_function_and_batch_consistency():
    generator = torch.Generator().manual_seed(3)
    left, right = torch.randn(2, 2, 4, 4, 9, generator=generator)
    module = Correlation1D(5, stride=1)
    batched = module(left, right)
    torch.testing.assert_close(batched, correlation_1d(left, right, 5))
    for index in range(4):
        torch.testing.assert_close(
            batched[index : index + 1],
            correlation_1d(left[index : index + 1], right[index : index + 1], 5),
        )
    assert "max_displacement=5" in repr(module)


def test_bad_input():
    left = torch.zeros(1, 2, 3, 4)
    with pytest.raises(InputError, match="one shape"):
        correlation_1d(left, torch.zeros(1, 2, 3, 5), 2)
    with pytest.raises(InputError, match="one dtype and device"):
        correlation_1d(left, left.double(), 2)
    with pytest.raises(InputError, match="multiple of stride"):
        correlation_1d(left, left, 3, stride=2)
    with pytest.raises(InputError, match="integer max_displacement"):
        correlation_1d(left, left, 2.5)
