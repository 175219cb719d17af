"""Self-supervised photometric loss: the left view rebuilt from the right by a disparity map.

For a left-referenced disparity ``d`` (``x_right = x_left - d``, ``docs/conventions.md``) the
left pixel ``(y, x)`` should look like the right image at ``(y, x - d)``. The right image is
sampled there by linear interpolation along the row (what ``grid_sample(mode="bilinear",
align_corners=True)`` does when the rows of the grid are the pixel rows), which is
differentiable in ``d``: ``d(warped)/d(d) = -(R[x0 + 1] - R[x0])`` at ``x0 = floor(x - d)``.
The reconstruction is compared with the left view by Monodepth's mix of SSIM and L1
[Godard, Mac Aodha & Brostow 2017, eq. 2]::

    pe(p) = alpha * (1 - SSIM(p)) / 2 + (1 - alpha) * mean_c |I_L(p) - I~_L(p)|,  alpha = 0.85

with SSIM on 3x3 windows (mean-pooled, the input padded by reflection as in Monodepth2,
``C1 = 0.01^2``, ``C2 = 0.03^2`` for images in ``[0, 1]``), averaged over the pixels of a given
bool mask (e.g. those passing a left-right check) whose sample lies inside the right image; with
the SSIM term, the samples of the whole 3x3 window must lie inside (a window reaching a sample
outside the right image compares the left view with a clamped, meaningless value).

Masking: the average is taken over *selected* pixels (never a multiply by zero), so a pixel
outside the mask adds no term. Its disparity still moves the 3x3 SSIM windows of its unmasked
neighbours, so its gradient is exactly zero only when no pixel of its 3x3 neighbourhood is in the
mask (or everywhere outside the mask with ``alpha = 0``, the L1 term alone).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from crfstereo.errors import InputError

__all__ = [
    "PhotometricLoss",
    "photometric_error",
    "photometric_loss",
    "structural_similarity",
    "warp_right_to_left",
]

SSIM_ALPHA = 0.85  # Godard et al. 2017
_C1, _C2 = 0.01**2, 0.03**2  # SSIM's stabilisers for a dynamic range of 1


def _check_images(left: torch.Tensor, right: torch.Tensor) -> None:
    for name, image in (("left", left), ("right", right)):
        if not isinstance(image, torch.Tensor) or image.dim() != 4:
            shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
            raise InputError(f"expected a {name} image of shape (B, C, H, W), got {shape}")
        if not image.is_floating_point():
            raise InputError(
                f"expected a floating-point {name} image in [0, 1], got {image.dtype}; fix by "
                "dividing 8-bit images by 255"
            )
    if left.shape != right.shape or left.dtype != right.dtype:
        raise InputError(
            f"expected left and right images of one shape and dtype, got {tuple(left.shape)} "
            f"{left.dtype} and {tuple(right.shape)} {right.dtype}"
        )


def _check_disparity(disparity: torch.Tensor, image: torch.Tensor) -> None:
    B, _, H, W = image.shape
    if not isinstance(disparity, torch.Tensor) or disparity.shape != (B, 1, H, W):
        shape = (
            tuple(disparity.shape)
            if isinstance(disparity, torch.Tensor)
            else type(disparity).__name__
        )
        raise InputError(
            f"expected a disparity of shape (B, 1, H, W) = {(B, 1, H, W)} for images "
            f"{tuple(image.shape)}, got {shape}"
        )
    if disparity.dtype != image.dtype:
        raise InputError(
            f"expected a disparity of the images' dtype {image.dtype}, got {disparity.dtype}; "
            "fix by casting one of them"
        )
    if W < 2:
        raise InputError(f"expected images at least 2 pixels wide to warp, got width {W}")


def warp_right_to_left(
    right: torch.Tensor, disparity: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The right image seen from the left view: ``warped[b, :, y, x] = right[b, :, y, x - d]``.

    Linear interpolation along the row, differentiable in ``right`` and ``disparity``; equal to
    ``F.grid_sample(right, grid, mode="bilinear", align_corners=True)`` with the grid at
    ``(x - d, y)`` for every sample inside the image.

    Args:
        right: ``(B, C, H, W)`` float image.
        disparity: ``(B, 1, H, W)`` left-referenced disparity in pixels, the image's dtype.

    Returns:
        ``(warped, inside)``: ``warped`` ``(B, C, H, W)``, and ``inside`` ``(B, 1, H, W)`` bool,
        True where ``0 <= x - d <= W - 1`` (elsewhere ``warped`` holds a clamped, meaningless
        value: leave those pixels out).

    Example:
        >>> right = torch.arange(5.0).view(1, 1, 1, 5)
        >>> warped, inside = warp_right_to_left(right, torch.full((1, 1, 1, 5), 1.5))
        >>> warped[inside].tolist()
        [0.5, 1.5, 2.5]
    """
    _check_images(right, right)
    _check_disparity(disparity, right)
    B, C, H, W = right.shape
    columns = torch.arange(W, device=right.device, dtype=right.dtype).view(1, 1, 1, W)
    source = columns - disparity  # (B, 1, H, W), x - d
    inside = (source >= 0) & (source <= W - 1)
    clamped = source.clamp(0, W - 1)
    lower = clamped.detach().floor().clamp(max=W - 2)  # the segment [x0, x0 + 1] holding x - d
    fraction = clamped - lower  # in [0, 1], carries the gradient to the disparity
    index = lower.long().expand(B, C, H, W)
    left_value = right.gather(3, index)
    right_value = right.gather(3, index + 1)
    warped = left_value + fraction * (right_value - left_value)
    return warped, inside


def structural_similarity(image: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """SSIM per pixel and channel on 3x3 windows (Monodepth's): ``(B, C, H, W)`` in ``[-1, 1]``.

    Means, variances and the covariance are 3x3 box averages of the reflection-padded inputs;
    ``SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x + s_y + C2))`` with
    ``C1 = 0.01^2``, ``C2 = 0.03^2`` (images in ``[0, 1]``).

    Args:
        image, other: ``(B, C, H, W)`` float, one shape and dtype, ``H, W >= 2``.
    """
    _check_images(image, other)
    if min(image.shape[-2:]) < 2:
        raise InputError(
            f"expected images of at least 2 x 2 pixels for 3x3 SSIM windows, got "
            f"{tuple(image.shape[-2:])}"
        )
    x = F.pad(image, (1, 1, 1, 1), mode="reflect")
    y = F.pad(other, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + _C1) * (sigma_x + sigma_y + _C2)
    return numerator / denominator


def _check_alpha(alpha: float) -> None:
    if not 0 <= alpha <= 1:
        raise InputError(f"expected the SSIM weight alpha in [0, 1], got {alpha}")


def photometric_error(
    left: torch.Tensor,
    right: torch.Tensor,
    disparity: torch.Tensor,
    *,
    alpha: float = SSIM_ALPHA,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel photometric error of the left view rebuilt from the right by ``disparity``.

    Args:
        left, right: ``(B, C, H, W)`` float images in ``[0, 1]``, ``H, W >= 2``.
        disparity: ``(B, 1, H, W)`` left-referenced disparity in pixels, the images' dtype.
        alpha: weight of the SSIM term (Godard et al.: 0.85); ``1 - alpha`` weighs the L1 term.

    Returns:
        ``(error, inside)``, both ``(B, 1, H, W)``: ``alpha (1 - SSIM) / 2 + (1 - alpha) L1``,
        each term averaged over the channels (SSIM's half clamped to ``[0, 1]``), and the bool
        mask of the pixels whose error is meaningful: their sample lies inside the right image,
        and for ``alpha > 0`` so do the samples of their whole 3x3 SSIM window.
    """
    _check_images(left, right)
    _check_disparity(disparity, left)
    _check_alpha(alpha)
    warped, inside = warp_right_to_left(right, disparity)
    l1 = (left - warped).abs().mean(dim=1, keepdim=True)
    if alpha == 0:
        return l1, inside
    dissimilarity = ((1 - structural_similarity(left, warped)) / 2).clamp(0, 1)
    error = alpha * dissimilarity.mean(dim=1, keepdim=True) + (1 - alpha) * l1
    # a 3x3 erosion of `inside` (max_pool pads with -inf: the image border is not "outside")
    outside_near = F.max_pool2d((~inside).to(left.dtype), 3, 1, padding=1) > 0
    return error, inside & ~outside_near


def photometric_loss(
    left: torch.Tensor,
    right: torch.Tensor,
    disparity: torch.Tensor,
    mask: torch.Tensor,
    *,
    alpha: float = SSIM_ALPHA,
) -> torch.Tensor:
    """Mean :func:`photometric_error` over the pixels of ``mask`` whose error is meaningful
    (their samples inside the right image, see there); a scalar (0, with a zero gradient, when
    no pixel qualifies).

    Args:
        left, right: ``(B, C, H, W)`` float images in ``[0, 1]``, ``H, W >= 2``.
        disparity: ``(B, 1, H, W)`` left-referenced disparity, the images' dtype (e.g. the
            CRF's expected disparity).
        mask: ``(B, 1, H, W)`` bool, True = use the pixel (e.g. a left-right check).
        alpha: weight of SSIM against L1 (0.85).

    Example:
        >>> right = torch.rand(1, 3, 8, 16, dtype=torch.float64)
        >>> left = torch.roll(right, 2, dims=3)  # x_right = x_left - 2
        >>> mask = torch.ones(1, 1, 8, 16, dtype=torch.bool)
        >>> disparity = torch.full((1, 1, 8, 16), 2.0, dtype=torch.float64)
        >>> float(photometric_loss(left, right, disparity, mask)) < 1e-12
        True
    """
    error, inside = photometric_error(left, right, disparity, alpha=alpha)
    B, _, H, W = left.shape
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        got = mask.dtype if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise InputError(f"expected a bool mask (True = use the pixel), got {got}")
    if mask.shape != (B, 1, H, W):
        raise InputError(
            f"expected a mask of shape (B, 1, H, W) = {(B, 1, H, W)}, got {tuple(mask.shape)}"
        )
    selected = mask & inside
    count = int(selected.sum())
    return error[selected].sum() / max(count, 1)


class PhotometricLoss(nn.Module):
    """:func:`photometric_loss` as a module: ``forward(left, right, disparity, mask)``.

    Args:
        alpha: weight of SSIM against L1 (Godard et al.: 0.85).
    """

    def __init__(self, *, alpha: float = SSIM_ALPHA) -> None:
        super().__init__()
        _check_alpha(alpha)
        self.alpha = alpha

    def forward(
        self,
        left: torch.Tensor,
        right: torch.Tensor,
        disparity: torch.Tensor,
        mask: torch.Tensor,
    ) -> torch.Tensor:
        return photometric_loss(left, right, disparity, mask, alpha=self.alpha)
