"""Input checks shared by the Gaussian filter implementations."""

from __future__ import annotations

from torch import Tensor

from crfstereo.errors import InputError


def check_filter_values(values: Tensor, batch_size: int, height: int, width: int) -> None:
    """Raise :class:`InputError` unless ``values`` is ``(batch_size, C, height, width)``."""
    if not isinstance(values, Tensor) or values.ndim != 4:
        raise InputError(
            "expected values of shape (B, C, H, W), got "
            f"{getattr(values, 'shape', type(values).__name__)}"
        )
    B, _, H, W = values.shape
    if (B, H, W) != (batch_size, height, width):
        raise InputError(
            f"expected values with batch and size {(batch_size, height, width)} (those of the "
            f"filter's features), got {(B, H, W)}; fix by building the filter from features of "
            "the same image"
        )


def check_filter_pixels(
    values: Tensor, batch_size: int, height: int, width: int, *, fix: str = ""
) -> None:
    """Raise :class:`InputError` unless ``values`` ``(B, N, C)`` holds ``batch_size`` images of
    ``height * width`` pixels (``fix``, e.g. ``"; fix by ..."``, ends the message)."""
    B, N, _ = values.shape
    if (B, N) != (batch_size, height * width):
        raise InputError(
            f"expected values for {batch_size} image(s) of {height}x{width} pixels, got batch "
            f"{B} with {N} pixels{fix}"
        )
