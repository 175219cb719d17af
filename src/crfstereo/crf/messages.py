"""The pairwise kernels of the dense CRF: their feature maps and their normalised messages.

:func:`appearance_features` and :func:`smoothness_features` give the positions the Gaussian
filters act on (``docs/conventions.md``); :class:`_Kernel` turns one filter into the message of
step 1 of an iteration (``m(l) = sum_{j != i} k(f_i, f_j) Q_j(l)``, self excluded, normalised
``"symmetric"``, ``"row"`` or ``"none"``) in the pixel-major ``(B, N, D)`` layout of
:func:`crfstereo.crf.mean_field.mean_field`, which re-exports the feature functions.
"""

from __future__ import annotations

import torch
from torch import Tensor

from crfstereo.errors import InputError

__all__ = ["appearance_features", "smoothness_features"]

_DEGREE_FLOOR = 1e-2


def _pixel_grid(batch_size: int, height: int, width: int, like: Tensor) -> tuple[Tensor, Tensor]:
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return xs.expand(batch_size, 1, height, width), ys.expand(batch_size, 1, height, width)


def appearance_features(image: Tensor, *, theta_alpha: float, theta_beta: float) -> Tensor:
    """``(B, 3, H, W)`` image in ``[0, 1]`` -> ``(B, 5, H, W)`` bilateral features
    ``(x / theta_alpha, y / theta_alpha, 255 rgb / theta_beta)``."""
    B, _, H, W = image.shape
    xs, ys = _pixel_grid(B, H, W, image)
    return torch.cat([xs / theta_alpha, ys / theta_alpha, image * (255.0 / theta_beta)], 1)


def smoothness_features(image: Tensor, *, theta_gamma: float) -> Tensor:
    """``(B, C, H, W)`` -> ``(B, 2, H, W)`` features ``(x / theta_gamma, y / theta_gamma)``."""
    B, _, H, W = image.shape
    xs, ys = _pixel_grid(B, H, W, image)
    return torch.cat([xs / theta_gamma, ys / theta_gamma], 1)


def _masked_logit(dtype: torch.dtype) -> float:
    # large, negative and finite, with room so that subtracting a logit cannot overflow
    return max(torch.finfo(dtype).min / 4, -1e9)


class _Kernel:
    """One pairwise kernel: filter, self weight and normalisation, in pixel-major layout."""

    def __init__(self, gaussian, normalization: str, self_connection: bool, like: Tensor):
        self.gaussian = gaussian
        self.normalization = normalization
        self.self_weight = 0.0 if self_connection else gaussian.self_weight
        self.fused = None
        B, N = like.shape[:2]
        if normalization == "none":
            self.scale = None
            return
        ones = torch.ones(B, N, 1, dtype=like.dtype, device=like.device)
        with torch.no_grad():
            response = getattr(gaussian, "constant_response", None)  # the lattice has it
            if response is None:
                response = gaussian.filter_pixels(ones)
            degree = response - self.self_weight * ones  # (B, N, 1)
        # Floor: a pixel whose neighbours weigh less than 1/100 of itself in total is normalised
        # as if they weighed 1/100 (keeps the lattice's self-weight error from being amplified).
        degree = degree.clamp_min(_DEGREE_FLOOR)
        self.scale = degree.rsqrt() if normalization == "symmetric" else degree.reciprocal()
        if normalization == "symmetric":
            self.self_coefficient = self.self_weight * self.scale * self.scale  # (B, N, 1)
            if hasattr(gaussian, "scaled"):
                # n^-1/2 K n^-1/2 folded into the lattice's splat and slice weights
                self.fused = gaussian.scaled(self.scale)

    def __call__(self, q: Tensor, *, inplace: bool = False) -> Tensor:
        # q: (B, N, D) -> message (B, N, D), self excluded
        if self.fused is not None:
            message = self.fused.filter_pixels(q)
            if inplace:
                return message.addcmul_(q, self.self_coefficient, value=-1.0)
            return message - q * self.self_coefficient
        if self.normalization == "symmetric":
            filtered = self.gaussian.filter_pixels(q * self.scale)
            if inplace:  # no autograd: reuse buffers (the full-size volumes are 100s of MB)
                return filtered.mul_(self.scale).addcmul_(q, self.self_coefficient, value=-1.0)
            return filtered * self.scale - q * self.self_coefficient
        if inplace:
            message = self.gaussian.filter_pixels(q).sub_(q * self.self_weight)
            return message if self.scale is None else message.mul_(self.scale)
        message = self.gaussian.filter_pixels(q) - self.self_weight * q
        return message if self.scale is None else message * self.scale


def _can_fuse(kernels: list, energy: Tensor) -> bool:
    """Whether :func:`~crfstereo.crf._mean_field_numba.fused_mean_field` can run these
    kernels: CPU float32/float64, symmetric normalisation, a Numba lattice or the separable
    Gaussian for each, at least one Numba lattice."""
    from crfstereo.crf.separable import SeparableGaussian

    if energy.device.type != "cpu" or energy.dtype not in (torch.float32, torch.float64):
        return False
    lattices = 0
    for kernel, _ in kernels:
        if kernel.normalization != "symmetric":
            return False
        if kernel.fused is not None and getattr(kernel.fused, "_numba", None) is not None:
            lattices += 1
        elif not isinstance(kernel.gaussian, SeparableGaussian):
            return False
    return lattices > 0


def _label_weight(weight, D: int, like: Tensor, name: str) -> Tensor | None:
    if weight is None:
        return None
    weight = torch.as_tensor(weight, dtype=like.dtype, device=like.device)
    if weight.ndim == 0:
        return None if float(weight.detach()) == 0.0 else weight
    if weight.shape != (D,):
        raise InputError(
            f"expected {name} to be a scalar or a ({D},) tensor (one weight per label), got "
            f"shape {tuple(weight.shape)}"
        )
    return weight
