"""Shared input conversion for the NumPy-facing functions (metrics, visualisation)."""

from __future__ import annotations

import numpy as np
import torch

from crfstereo.errors import InputError


def as_image_array(array: object, name: str) -> np.ndarray:
    """A NumPy ``(H, W)`` view of an ``(H, W)`` or ``(1, H, W)`` array or tensor.

    Raises:
        InputError: for other types or shapes.
    """
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    if not isinstance(array, np.ndarray):
        raise InputError(
            f"expected {name} as a numpy array or torch tensor, got {type(array).__name__}"
        )
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise InputError(
            f"expected {name} of shape (H, W) or (1, H, W), got {tuple(array.shape)}; "
            "fix by passing one image at a time"
        )
    return array
