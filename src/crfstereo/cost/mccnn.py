"""MC-CNN "fast" Siamese tower (Zbontar & LeCun 2016): one descriptor per pixel.

Architecture (DESIGN.md section 4): ``num_layers`` 3x3 convolutions of ``num_features`` maps,
zero padding 1 so the whole image goes through at once, ReLU after every convolution except the
last, then per-pixel L2 normalisation ``x / sqrt(sum_c x^2 + 1e-5)``. The similarity of two
descriptors is their dot product; MC-CNN's test-time *cost* is its negative (see
:mod:`crfstereo.cost.cost_volume` and ``docs/conventions.md``).

Input images are converted to luma ``Y = 0.299 R + 0.587 G + 0.114 B`` when they have three
channels and each image is normalised to zero mean and unit unbiased standard deviation of its
own pixels, as in the original program; this makes the network indifferent to the value range
(``[0, 1]`` or ``[0, 255]``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from crfstereo.errors import InputError

__all__ = ["MCCNNConfig", "MCCNNFast", "mccnn_descriptors", "normalize_grey", "to_grey"]

_LUMA = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class MCCNNConfig:
    """Configuration of the fast network, stored with its weights.

    Args:
        num_layers: convolution layers ``l1`` (4 for KITTI: 9x9 patch; 5 for Middlebury: 11x11).
        num_features: feature maps per layer ``fm`` (64 in the paper).
        kernel_size: convolution size ``ks`` (3).
        in_channels: channels the network sees (1: the normalised grey image).
        normalize_input: convert to grey and normalise each image to zero mean / unit std
            inside :meth:`MCCNNFast.forward` (set False when the caller already did it).
        epsilon: the constant in the L2 normalisation ``x / sqrt(sum x^2 + epsilon)``.
    """

    num_layers: int = 4
    num_features: int = 64
    kernel_size: int = 3
    in_channels: int = 1
    normalize_input: bool = True
    epsilon: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("num_layers", "num_features", "kernel_size", "in_channels"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(
                    f"expected a positive integer MCCNNConfig.{name}, got {value!r}; fix the config"
                )
        if self.kernel_size % 2 == 0:
            raise InputError(
                f"expected an odd MCCNNConfig.kernel_size (so padding keeps the image size), "
                f"got {self.kernel_size}; fix by using 3"
            )

    @property
    def patch_size(self) -> int:
        """Side of the receptive field: ``num_layers * (kernel_size - 1) + 1`` (9 or 11)."""
        return self.num_layers * (self.kernel_size - 1) + 1

    @property
    def border_columns(self) -> int:
        """Half the patch, the columns rewritten by the original border fix (4 or 5)."""
        return self.patch_size // 2

    def to_dict(self) -> dict[str, int | float | bool]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> MCCNNConfig:
        known = {name for name in cls.__dataclass_fields__}
        unknown = sorted(set(values) - known)
        if unknown:
            raise InputError(
                f"expected MCCNNConfig fields {sorted(known)}, got unknown {unknown}; fix the "
                "weights file's metadata"
            )
        return cls(**values)


def _check_image(image: torch.Tensor, name: str) -> None:
    if not isinstance(image, torch.Tensor) or image.ndim != 4:
        shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
        raise InputError(
            f"expected {name} of shape (B, C, H, W), got {shape}; fix by adding the batch "
            "dimension with image[None]"
        )
    if not image.is_floating_point():
        raise InputError(
            f"expected a floating-point {name}, got {image.dtype}; fix by image.float() / 255"
        )


def to_grey(image: torch.Tensor) -> torch.Tensor:
    """Luma ``Y = 0.299 R + 0.587 G + 0.114 B`` of an RGB image; grey images pass through.

    Args:
        image: (B, C, H, W) float, C = 1 or 3.

    Returns:
        (B, 1, H, W) grey image in the same value range.
    """
    _check_image(image, "image")
    B, C, H, W = image.shape
    if C == 1:
        return image
    if C != 3:
        raise InputError(
            f"expected a grey (C=1) or RGB (C=3) image, got C={C}; fix by dropping the alpha "
            "channel"
        )
    weights = image.new_tensor(_LUMA).view(1, 3, 1, 1)
    return (image * weights).sum(dim=1, keepdim=True)


def normalize_grey(image: torch.Tensor) -> torch.Tensor:
    """Grey image normalised per image to zero mean and unit unbiased standard deviation.

    This is MC-CNN's network input and also the intensity SGM's penalties compare, so SGM's
    threshold ``tau_so`` is in units of image standard deviations.

    Args:
        image: (B, C, H, W) float, C = 1 or 3, any value range.

    Returns:
        (B, 1, H, W): ``(Y - mean(Y)) / std(Y)`` for each image of the batch; a constant image
        becomes zeros (its std is replaced by 1).
    """
    grey = to_grey(image)
    B, _, H, W = grey.shape
    flat = grey.reshape(B, H * W)  # (B, 1, H, W) -> (B, H*W)
    mean = flat.mean(dim=1)
    std = flat.std(dim=1, unbiased=True) if H * W > 1 else torch.zeros_like(mean)
    std = torch.where(std > 0, std, torch.ones_like(std))
    return (grey - mean.view(B, 1, 1, 1)) / std.view(B, 1, 1, 1)


def _single_channel_conv_nhwc(
    image: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, padding: int
) -> torch.Tensor:
    """Convolution of a one-channel image, written straight into NHWC memory.

    (B, 1, H, W) -> (B, F, H', W') with channels-last strides: one matrix product of the
    (H' W', k k) patches with the (k k, F) weights, instead of a convolution followed by a
    layout copy (a one-channel input is its own NHWC, so oneDNN would return NCHW).
    """
    B, _, H, W = image.shape
    num_features, _, k, _ = weight.shape
    out_height, out_width = H + 2 * padding - k + 1, W + 2 * padding - k + 1
    patches = F.unfold(image, k, padding=padding).transpose(1, 2)  # (B, H' W', k k)
    out = torch.addmm(bias, patches.reshape(-1, k * k), weight.reshape(num_features, -1).t())
    return out.view(B, out_height, out_width, num_features).permute(0, 3, 1, 2)


def mccnn_descriptors(
    image: torch.Tensor,
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    *,
    normalize_input: bool = True,
    epsilon: float = 1e-5,
    padding: int | None = None,
) -> torch.Tensor:
    """Functional fast tower: per-pixel L2-normalised descriptors.

    Args:
        image: (B, C, H, W) float.
        weights: convolution weights, each (F_out, F_in, k, k).
        biases: convolution biases, each (F_out,).
        normalize_input: apply :func:`normalize_grey` first.
        epsilon: L2 normalisation constant.
        padding: zero padding of each convolution; None: ``k // 2`` (test time, whole images);
            0: valid convolutions, as in patch training (a 9x9 patch gives one descriptor).

    Returns:
        (B, F, H', W') descriptors (H' = H with the default padding), unit L2 norm per pixel up
        to epsilon.
    """
    _check_image(image, "image")
    features = normalize_grey(image) if normalize_input else image
    if features.shape[1] != weights[0].shape[1]:
        raise InputError(
            f"expected an image with {weights[0].shape[1]} channel(s) for this network, got "
            f"{features.shape[1]}; fix by normalize_input=True or a grey image"
        )
    last = len(weights) - 1
    for index, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
        pad = weight.shape[-1] // 2 if padding is None else padding
        # NHWC (input and weights) lets oneDNN run the 64 -> 64 convolutions faster on CPU
        # (about 1.4x here) without reordering the weights at every call.
        if features.shape[1] == 1:
            features = _single_channel_conv_nhwc(features, weight, bias, pad)
        else:
            weight = weight.contiguous(memory_format=torch.channels_last)
            features = F.conv2d(features, weight, bias, padding=pad)
        if index < last:
            # In place is safe under autograd: a convolution's backward needs its input, not
            # its output; it saves one pass over the maps.
            features = F.relu_(features)
    squared_norm = torch.linalg.vector_norm(features, dim=1, keepdim=True).square()
    return features * torch.rsqrt(squared_norm + epsilon)


class MCCNNFast(nn.Module):
    """MC-CNN fast tower as a module; see :func:`mccnn_descriptors`.

    Args:
        config: the architecture (:class:`MCCNNConfig`).

    Example:
        >>> network = MCCNNFast(MCCNNConfig(num_layers=4))
        >>> network(torch.rand(1, 3, 20, 30)).shape
        torch.Size([1, 64, 20, 30])
    """

    def __init__(self, config: MCCNNConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else MCCNNConfig()
        layers = []
        in_channels = self.config.in_channels
        for _ in range(self.config.num_layers):
            layers.append(
                nn.Conv2d(
                    in_channels,
                    self.config.num_features,
                    self.config.kernel_size,
                    padding=self.config.kernel_size // 2,
                )
            )
            in_channels = self.config.num_features
        self.convolutions = nn.ModuleList(layers)

    def forward(
        self,
        image: torch.Tensor,
        *,
        padding: int | None = None,
        normalize_input: bool | None = None,
    ) -> torch.Tensor:
        """(B, C, H, W) image -> (B, num_features, H, W) unit-norm descriptors.

        ``padding`` and ``normalize_input`` override the defaults (see :func:`mccnn_descriptors`);
        patch training uses ``padding=0, normalize_input=False`` on patches of normalised images.
        """
        return mccnn_descriptors(
            image,
            [conv.weight for conv in self.convolutions],
            [conv.bias for conv in self.convolutions],
            normalize_input=self.config.normalize_input
            if normalize_input is None
            else normalize_input,
            epsilon=self.config.epsilon,
            padding=padding,
        )
