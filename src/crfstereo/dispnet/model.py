"""DispNetCorr1D (Mayer et al., CVPR 2016): encoder with 1-D correlation, six-scale decoder.

::

    left ─► conv1 ─► conv2 ─┬──────────► redir (1x1, 64) ─┐
    right ─► conv1 ─► conv2 ─┴► correlation_1d (41) ───────┴► conv3 ─► conv3_1 ─► ... ─► conv6_1
      (shared weights)          1/4 resolution, d = 0..40                                 │
                                                                                   pr6 (1/64)
    upconv5 + conv5_1 + up(pr6) ─► iconv5 ─► pr5 ─► ... ─► iconv1 ─► pr1 (1/2) ─► ×2 ─► disparity

``pr_k`` predicts the disparity at scale ``1 / 2**k`` **in pixels of that scale** (positive,
left-referenced, ``x_right = x_left - d``); the full-resolution output is ``pr1`` upsampled
bilinearly to the input size and multiplied by 2. Leaky ReLU (slope 0.1) follows every
convolution and up-convolution except the predictions and their upsampling.

Input normalisation: images in ``[0, 1]`` have the per-channel mean ``input_mean`` (RGB, the
FlowNet/DispNet data mean, default ``(0.411, 0.432, 0.450)``) subtracted and are then multiplied
by ``input_scale`` (default 1.0, so values lie in about ``[-0.45, 0.59]``, as in the Caffe model
that fed ``(image - mean) / 255`` from 8-bit inputs).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional

from crfstereo._config import JSONConfig
from crfstereo.dispnet.correlation import correlation_1d
from crfstereo.errors import InputError

__all__ = ["DispNetConfig", "DispNetCorr1D", "DispNetOutput"]

#: Scale factor of pr1 ... pr6 relative to the input.
PREDICTION_SCALES = (2, 4, 8, 16, 32, 64)


@dataclass(frozen=True)
class DispNetConfig(JSONConfig):
    """Hyper-parameters of :class:`DispNetCorr1D` (saved with its checkpoints).

    Attributes:
        max_displacement: largest displacement of the correlation at 1/4 resolution (40 in the
            paper, i.e. about 160 px at full resolution); gives ``max_displacement + 1`` channels.
        width_multiplier: scales every layer's channel count (1.0 = the paper's network; smaller
            values give fast test-sized networks).
        negative_slope: of the leaky ReLUs (0.1).
        input_mean: RGB mean subtracted from ``[0, 1]`` images.
        input_scale: factor applied after subtracting the mean.
    """

    max_displacement: int = 40
    width_multiplier: float = 1.0
    negative_slope: float = 0.1
    input_mean: tuple[float, float, float] = (0.411, 0.432, 0.450)
    input_scale: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.max_displacement, int) or self.max_displacement < 1:
            raise InputError(
                f"expected max_displacement a positive integer, got {self.max_displacement!r}"
            )
        if not self.width_multiplier > 0:
            raise InputError(f"expected width_multiplier > 0, got {self.width_multiplier!r}")
        if len(self.input_mean) != 3:
            raise InputError(f"expected 3 RGB input_mean values, got {self.input_mean!r}")


@dataclass
class DispNetOutput:
    """What :class:`DispNetCorr1D` returns in training mode.

    Attributes:
        disparity: ``(B, 1, H, W)`` full-resolution disparity (from pr1, not clamped).
        predictions: ``(pr1, ..., pr6)``, ``pr_k`` of shape ``(B, 1, H_pad / 2**k, W_pad / 2**k)``
            in pixels of its scale, where ``(H_pad, W_pad)`` is the input padded on the bottom and
            right to multiples of 64.
        scales: ``(2, 4, 8, 16, 32, 64)``, the downsampling factor of each prediction.
    """

    disparity: torch.Tensor
    predictions: tuple[torch.Tensor, ...]
    scales: tuple[int, ...] = PREDICTION_SCALES


class DispNetCorr1D(nn.Module):
    """DispNetCorr1D stereo network.

    ``forward(left, right)`` takes ``(B, 3, H, W)`` images in ``[0, 1]`` of any size (padded
    internally to multiples of 64 by edge replication on the bottom and right, and cropped back).

    - ``model.eval()``: returns the ``(B, 1, H, W)`` left-referenced disparity, clamped at 0.
    - ``model.train()``: returns a :class:`DispNetOutput` with the six predictions for
      :func:`~crfstereo.dispnet.multiscale_loss`.

    Example:
        >>> model = DispNetCorr1D(DispNetConfig(max_displacement=4, width_multiplier=0.125)).eval()
        >>> model(torch.rand(1, 3, 50, 70), torch.rand(1, 3, 50, 70)).shape
        torch.Size([1, 1, 50, 70])
    """

    def __init__(self, config: DispNetConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or DispNetConfig()

        def width(channels: int) -> int:
            return max(1, round(channels * config.width_multiplier))

        slope = config.negative_slope

        def conv(inputs: int, outputs: int, kernel: int, stride: int = 1) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(inputs, outputs, kernel, stride=stride, padding=kernel // 2),
                nn.LeakyReLU(slope),
            )

        def upconv(inputs: int, outputs: int) -> nn.Sequential:
            return nn.Sequential(
                nn.ConvTranspose2d(inputs, outputs, 4, stride=2, padding=1), nn.LeakyReLU(slope)
            )

        c1, c2, c3, c4, c5, c6 = (width(n) for n in (64, 128, 256, 512, 512, 1024))
        redirect = width(64)
        correlation = config.max_displacement + 1
        self.conv1 = conv(3, c1, 7, 2)
        self.conv2 = conv(c1, c2, 5, 2)
        self.redirect = conv(c2, redirect, 1)
        self.conv3 = conv(correlation + redirect, c3, 5, 2)
        self.conv3_1 = conv(c3, c3, 3)
        self.conv4 = conv(c3, c4, 3, 2)
        self.conv4_1 = conv(c4, c4, 3)
        self.conv5 = conv(c4, c5, 3, 2)
        self.conv5_1 = conv(c5, c5, 3)
        self.conv6 = conv(c5, c6, 3, 2)
        self.conv6_1 = conv(c6, c6, 3)

        # Decoder: (features from below, skip features) at scales 1/32 ... 1/2.
        decoder_widths = [width(n) for n in (512, 256, 128, 64, 32)]
        skips = [c5, c4, c3, c2, c1]
        self.upconvs = nn.ModuleList()
        self.iconvs = nn.ModuleList()
        self.upsample_predictions = nn.ModuleList()
        self.predictions = nn.ModuleList([nn.Conv2d(c6, 1, 3, padding=1)])  # pr6
        below = c6
        for out_channels, skip in zip(decoder_widths, skips, strict=True):
            self.upconvs.append(upconv(below, out_channels))
            self.upsample_predictions.append(nn.ConvTranspose2d(1, 1, 4, stride=2, padding=1))
            self.iconvs.append(conv(out_channels + 1 + skip, out_channels, 3))
            self.predictions.append(nn.Conv2d(out_channels, 1, 3, padding=1))
            below = out_channels
        self.register_buffer(
            "input_mean", torch.tensor(config.input_mean).view(1, 3, 1, 1), persistent=False
        )
        self._initialise()

    def _initialise(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
                nn.init.kaiming_normal_(module.weight, a=self.config.negative_slope)
                nn.init.zeros_(module.bias)
        for prediction in self.predictions:
            nn.init.normal_(prediction.weight, std=1e-3)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor | DispNetOutput:
        _check_images(left, right)
        B, _, H, W = left.shape
        padded_height, padded_width = -(-H // 64) * 64, -(-W // 64) * 64
        padding = (0, padded_width - W, 0, padded_height - H)
        scale = self.config.input_scale
        # (B, 3, H, W) -> (2B, 3, H_pad, W_pad): both views through the shared layers at once.
        images = torch.cat([left, right], dim=0)
        images = (images - self.input_mean.to(images.dtype)) * scale
        images = functional.pad(images, padding, mode="replicate")

        conv1 = self.conv1(images)
        conv2 = self.conv2(conv1)
        conv1_left, conv2_left = conv1[:B], conv2[:B]
        correlation = correlation_1d(conv2[:B], conv2[B:], self.config.max_displacement)
        features = torch.cat([self.redirect(conv2_left), correlation], dim=1)
        conv3 = self.conv3_1(self.conv3(features))
        conv4 = self.conv4_1(self.conv4(conv3))
        conv5 = self.conv5_1(self.conv5(conv4))
        below = self.conv6_1(self.conv6(conv5))

        prediction = self.predictions[0](below)
        predictions = [prediction]
        skips = [conv5, conv4, conv3, conv2_left, conv1_left]
        for index, skip in enumerate(skips):
            upsampled = self.upsample_predictions[index](prediction)
            below = self.iconvs[index](
                torch.cat([self.upconvs[index](below), upsampled, skip], dim=1)
            )
            prediction = self.predictions[index + 1](below)
            predictions.append(prediction)

        # pr1 is at 1/2 resolution in half-resolution pixels: double size and value.
        full = 2 * functional.interpolate(
            predictions[-1],
            size=(padded_height, padded_width),
            mode="bilinear",
            align_corners=False,
        )
        disparity = full[..., :H, :W]
        if not self.training:
            return disparity.clamp(min=0)
        return DispNetOutput(disparity=disparity, predictions=tuple(reversed(predictions)))


def _check_images(left: torch.Tensor, right: torch.Tensor) -> None:
    if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
        raise InputError(
            f"expected left and right images of one shape (B, 3, H, W), got "
            f"{tuple(left.shape)} and {tuple(right.shape)}; fix by repeating grey images to 3 "
            "channels and passing a batch dimension"
        )
    if not left.is_floating_point():
        raise InputError(
            f"expected float images in [0, 1], got dtype {left.dtype}; fix by dividing 8-bit "
            "images by 255"
        )
