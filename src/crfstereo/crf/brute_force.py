"""Brute-force dense Gaussian filter: the explicit ``N x N`` kernel, computed in row chunks.

``out_i = sum_j exp(-|f_i - f_j|^2 / 2) v_j`` (self term included) for features already divided
by their widths. Exact, ``O(N^2)``: the reference for tests and a fallback for tiny images.
"""

from __future__ import annotations

import torch
from torch import Tensor

from crfstereo.crf._checks import check_filter_pixels, check_filter_values
from crfstereo.errors import InputError

__all__ = ["BruteForceGaussian", "brute_force_gaussian_filter"]


def _check_features(features: Tensor) -> None:
    if not isinstance(features, Tensor) or features.ndim != 4 or not features.is_floating_point():
        raise InputError(
            "expected floating-point features of shape (B, F, H, W), got "
            f"{getattr(features, 'shape', type(features).__name__)}; fix by stacking the scaled "
            "feature maps along dim 1"
        )


class BruteForceGaussian:
    """Exact dense Gaussian filter over the pixels of each image (see module docstring).

    Args:
        features: ``(B, F, H, W)`` features divided by their widths.
        chunk_size: rows of the kernel matrix materialised at once (memory ``chunk_size * N``).
    """

    def __init__(self, features: Tensor, *, chunk_size: int = 1024) -> None:
        _check_features(features)
        B, F, H, W = features.shape
        self.batch_size, self.height, self.width = B, H, W
        self._points = features.permute(0, 2, 3, 1).reshape(B, H * W, F)  # (B, N, F)
        self.chunk_size = int(chunk_size)
        # k(f_i, f_i) = 1 exactly
        self.self_weight = torch.ones(B, H * W, 1, dtype=features.dtype, device=features.device)

    def filter_pixels(self, values: Tensor) -> Tensor:
        """``(B, N, C)`` -> ``(B, N, C)``; differentiable through autograd."""
        check_filter_pixels(values, self.batch_size, self.height, self.width)
        B, N, C = values.shape
        outputs = []
        for start in range(0, N, self.chunk_size):
            rows = self._points[:, start : start + self.chunk_size]  # (B, n, F)
            distance = torch.cdist(rows, self._points).square()  # (B, n, N)
            kernel = torch.exp(-0.5 * distance)
            outputs.append(torch.bmm(kernel, values))  # (B, n, C)
        return torch.cat(outputs, 1)

    def filter(self, values: Tensor) -> Tensor:
        """``(B, C, H, W)`` -> ``(B, C, H, W)``."""
        check_filter_values(values, self.batch_size, self.height, self.width)
        B, C, H, W = values.shape
        pixels = values.permute(0, 2, 3, 1).reshape(B, H * W, C)  # (B, C, H, W) -> (B, N, C)
        return self.filter_pixels(pixels).reshape(B, H, W, C).permute(0, 3, 1, 2)


def brute_force_gaussian_filter(values: Tensor, features: Tensor) -> Tensor:
    """Exact dense Gaussian filter ``(B, C, H, W) -> (B, C, H, W)`` (self included)."""
    return BruteForceGaussian(features).filter(values)
