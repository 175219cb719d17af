"""Exact spatial Gaussian filter as a separable convolution (the smoothness kernel).

``out_i = sum_j exp(-|p_i - p_j|^2 / (2 theta^2)) v_j`` over pixel positions ``p`` (self term
included), truncated at ``radius = ceil(truncate * theta)`` pixels (default ``truncate = 4``: the
dropped tail weighs ``exp(-8) ~ 3e-4`` of the peak per axis). Pixels outside the image contribute
nothing (zero padding), exactly like the dense kernel restricted to the image. Computed as two 1-D
depthwise convolutions on a channels-last tensor, far cheaper than a 2-D lattice.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from crfstereo.crf._checks import check_filter_pixels, check_filter_values
from crfstereo.errors import InputError

__all__ = ["SeparableGaussian", "separable_gaussian_filter"]


def _gaussian_taps(theta: float, truncate: float, dtype: torch.dtype, device) -> Tensor:
    radius = max(1, math.ceil(truncate * theta))
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float64, device=device)
    return torch.exp(-0.5 * (offsets / theta) ** 2).to(dtype)


class SeparableGaussian:
    """Spatial Gaussian of width ``theta`` pixels on images of ``height x width`` pixels.

    Build it from spatial features ``(B, 2, H, W)`` = ``(x / theta, y / theta)`` (the common
    filter signature, see :mod:`crfstereo.crf.filtering`) or with :meth:`from_width`.
    """

    def __init__(self, features: Tensor, *, truncate: float = 4.0) -> None:
        if not isinstance(features, Tensor) or features.ndim != 4 or features.shape[1] != 2:
            raise InputError(
                "expected spatial features (B, 2, H, W) = (x / theta, y / theta), got "
                f"{getattr(features, 'shape', type(features).__name__)}; fix by using the "
                "'permutohedral' or 'brute-force' filter for other features"
            )
        B, _, H, W = features.shape
        if H < 2 and W < 2:
            raise InputError(f"expected an image of at least 2 pixels, got {H}x{W}")
        step = features[0, 0, 0, 1] - features[0, 0, 0, 0] if W > 1 else None
        if step is None or step <= 0:
            step = features[0, 1, 1, 0] - features[0, 1, 0, 0]
        theta = float(1.0 / step)
        ys, xs = torch.meshgrid(
            torch.arange(H, dtype=features.dtype, device=features.device),
            torch.arange(W, dtype=features.dtype, device=features.device),
            indexing="ij",
        )
        grid = torch.stack([xs, ys])[None] / theta
        if not torch.allclose(
            features - features[:, :, :1, :1], grid.expand_as(features), atol=1e-4
        ):
            raise InputError(
                "expected features that are the pixel grid divided by one width, (x / theta, "
                "y / theta), got something else; fix by using the 'permutohedral' filter"
            )
        self._init(B, H, W, theta, truncate, features.dtype, features.device)

    @classmethod
    def from_width(
        cls,
        batch_size: int,
        height: int,
        width: int,
        theta: float,
        *,
        truncate: float = 4.0,
        dtype: torch.dtype = torch.float32,
        device=None,
    ) -> SeparableGaussian:
        """Build directly from the width ``theta`` (pixels) and the image size."""
        if theta <= 0:
            raise InputError(f"expected a positive width theta, got {theta}")
        self = cls.__new__(cls)
        self._init(batch_size, height, width, float(theta), truncate, dtype, device)
        return self

    def _init(self, B, H, W, theta, truncate, dtype, device) -> None:
        self.batch_size, self.height, self.width = B, H, W
        self.theta = theta
        self.truncate = truncate
        self.dtype, self.device = dtype, device
        self._taps = _gaussian_taps(theta, truncate, dtype, device)
        self.self_weight = torch.ones((), dtype=dtype, device=device)  # k(p_i, p_i) = 1

    def _convolve(self, image: Tensor) -> Tensor:
        # image: (B, C, H, W), any memory format; depthwise 1-D convolutions along W then H
        C = image.shape[1]
        taps = self._taps.to(dtype=image.dtype, device=image.device)
        K = taps.numel()
        radius = K // 2
        horizontal = taps.view(1, 1, 1, K).expand(C, 1, 1, K)
        vertical = taps.view(1, 1, K, 1).expand(C, 1, K, 1)
        out = F.conv2d(image, horizontal, padding=(0, radius), groups=C)
        return F.conv2d(out, vertical, padding=(radius, 0), groups=C)

    def filter_pixels(self, values: Tensor) -> Tensor:
        """``(B, N, C)`` -> ``(B, N, C)`` (``N = H * W``, labels contiguous)."""
        check_filter_pixels(values, self.batch_size, self.height, self.width)
        B, N, C = values.shape
        # (B, N, C) -> (B, H, W, C) -> (B, C, H, W) in channels-last memory (no copy)
        image = values.reshape(B, self.height, self.width, C).permute(0, 3, 1, 2)
        out = self._convolve(image)
        # (B, C, H, W) -> (B, H, W, C) -> (B, N, C)
        return out.permute(0, 2, 3, 1).reshape(B, N, C)

    def filter(self, values: Tensor) -> Tensor:
        """``(B, C, H, W)`` -> ``(B, C, H, W)``."""
        check_filter_values(values, self.batch_size, self.height, self.width)
        return self._convolve(values)


def separable_gaussian_filter(values: Tensor, *, theta: float, truncate: float = 4.0) -> Tensor:
    """Exact spatial Gaussian of width ``theta`` pixels: ``(B, C, H, W) -> (B, C, H, W)``."""
    B, C, H, W = values.shape
    return SeparableGaussian.from_width(
        B, H, W, theta, truncate=truncate, dtype=values.dtype, device=values.device
    ).filter(values)
