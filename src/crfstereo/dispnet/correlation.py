"""Horizontal (1-D) correlation of two feature maps, DispNetCorr1D's matching layer.

Mayer et al. (2016) correlate the 1/4-resolution features of the two views along the scanline:
channel ``k`` of the output compares left ``(y, x)`` with right ``(y, x - k * stride)``, the
left-referenced convention of ``docs/conventions.md`` (``x_right = x_left - d``). The result is a
**similarity** (higher is better).
"""

from __future__ import annotations

import torch
from torch import nn

from crfstereo.errors import InputError

__all__ = ["Correlation1D", "correlation_1d"]


def correlation_1d(
    left_features: torch.Tensor,
    right_features: torch.Tensor,
    max_displacement: int,
    *,
    stride: int = 1,
) -> torch.Tensor:
    """Mean over channels of ``left(y, x) * right(y, x - d)`` for ``d = 0, stride, ..., max``.

    Entries whose match falls outside the right image (``x - d < 0``) are 0. Memory: the output
    plus one ``(B, C, H, W)`` product at a time, never a ``(B, C, D, H, W)`` volume; the backward
    pass (hand-written, first order only) keeps just the two inputs.

    Args:
        left_features: ``(B, C, H, W)``.
        right_features: ``(B, C, H, W)``, same shape, dtype and device.
        max_displacement: largest displacement ``d`` (in feature pixels), ``>= 0``.
        stride: displacement step; ``max_displacement`` must be a multiple of it.

    Returns:
        ``(B, max_displacement // stride + 1, H, W)`` similarity; channel ``k`` is
        ``d = k * stride``.

    Example:
        >>> left = torch.randn(1, 8, 4, 10)
        >>> correlation_1d(left, left, 3).shape
        torch.Size([1, 4, 4, 10])
    """
    if left_features.ndim != 4 or left_features.shape != right_features.shape:
        raise InputError(
            f"expected left and right features of one shape (B, C, H, W), got "
            f"{tuple(left_features.shape)} and {tuple(right_features.shape)}; fix by passing "
            "the two views' feature maps from the same network"
        )
    if left_features.dtype != right_features.dtype or left_features.device != right_features.device:
        raise InputError(
            f"expected left and right features of one dtype and device, got "
            f"{left_features.dtype}/{left_features.device} and "
            f"{right_features.dtype}/{right_features.device}"
        )
    if isinstance(max_displacement, bool) or not isinstance(max_displacement, int):
        raise InputError(f"expected an integer max_displacement, got {max_displacement!r}")
    if max_displacement < 0 or stride < 1 or max_displacement % stride != 0:
        raise InputError(
            f"expected max_displacement >= 0 and a multiple of stride >= 1, got "
            f"max_displacement={max_displacement}, stride={stride}; fix by choosing e.g. "
            "max_displacement=40, stride=1"
        )
    return _Correlation1D.apply(left_features, right_features, max_displacement, stride)


class _Correlation1D(torch.autograd.Function):
    """Forward and a hand-written backward, both one displacement at a time.

    Autograd through per-displacement slices would zero-fill and add a full-size gradient for
    every displacement; here each displacement costs two fused multiply-adds into preallocated
    gradients: ``dL(x) += g_d(x) R(x - d) / C`` and ``dR(x - d) += g_d(x) L(x) / C``.
    """

    @staticmethod
    def forward(ctx, left, right, max_displacement, stride):
        B, C, H, W = left.shape
        displacements = range(0, max_displacement + 1, stride)
        output = left.new_zeros(B, len(displacements), H, W)
        for index, displacement in enumerate(displacements):
            if displacement >= W:
                break  # no column has a match; the channel stays 0
            # left x in [d, W) meets right x - d in [0, W - d); the first d columns: no match.
            product = left[..., displacement:] * right[..., : W - displacement]
            output[:, index, :, displacement:] = product.mean(
                dim=1
            )  # (B, C, H, W-d) -> (B, H, W-d)
        ctx.save_for_backward(left, right)
        ctx.displacements = displacements
        return output

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        left, right = ctx.saved_tensors
        B, C, H, W = left.shape
        grad_left = torch.zeros_like(left) if ctx.needs_input_grad[0] else None
        grad_right = torch.zeros_like(right) if ctx.needs_input_grad[1] else None
        for index, displacement in enumerate(ctx.displacements):
            if displacement >= W:
                break
            # (B, H, W - d) -> (B, 1, H, W - d), broadcast over channels.
            grad = grad_output[:, index : index + 1, :, displacement:] / C
            if grad_left is not None:
                grad_left[..., displacement:].addcmul_(grad, right[..., : W - displacement])
            if grad_right is not None:
                grad_right[..., : W - displacement].addcmul_(grad, left[..., displacement:])
        return grad_left, grad_right, None, None


class Correlation1D(nn.Module):
    """Module form of :func:`correlation_1d` (no parameters)."""

    def __init__(self, max_displacement: int, *, stride: int = 1) -> None:
        super().__init__()
        self.max_displacement = max_displacement
        self.stride = stride

    def forward(self, left_features: torch.Tensor, right_features: torch.Tensor) -> torch.Tensor:
        return correlation_1d(
            left_features, right_features, self.max_displacement, stride=self.stride
        )

    def extra_repr(self) -> str:
        return f"max_displacement={self.max_displacement}, stride={self.stride}"
