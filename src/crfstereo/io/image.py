"""Reading images into one float layout.

:func:`read_image` returns a NumPy ``(H, W, C)`` float32 array in ``[0, 1]`` with ``C = 1`` (grey)
or ``C = 3`` (RGB): 8-bit files are divided by 255, 16-bit files by 65535, an alpha channel is
dropped and palette images are converted to RGB. :func:`image_to_tensor` turns that into the
``(3, H, W)`` tensor the dataset readers return (grey repeated to 3 channels). See
``docs/conventions.md``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from crfstereo.errors import InputError

__all__ = ["read_image", "image_to_tensor"]


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        reason = "it is a directory" if path.is_dir() else "no such file"
        raise InputError(f"cannot read '{path}' as an image: {reason}")
    try:
        image = Image.open(path)
        image.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise InputError(f"cannot read '{path}' as an image: {error}") from error
    return image


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an 8/16-bit grey, grey+alpha, RGB, RGBA or palette image.

    Args:
        path: any format Pillow reads (PNG, PPM/PGM, JPEG, TIFF, ...).

    Returns:
        ``(H, W, C)`` float32 in ``[0, 1]``, ``C = 1`` for grey files and ``C = 3`` otherwise.

    Raises:
        InputError: missing file, not an image, or an unsupported mode (e.g. float images).
    """
    path = Path(path)
    image = _open(path)
    mode = image.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        array = np.asarray(image, dtype=np.uint16).astype(np.float32) / 65535.0
    elif mode == "I":
        # 16-bit PNGs open as 32-bit "I" in some Pillow versions; values must still be 16-bit.
        values = np.asarray(image)
        if values.size and (values.min() < 0 or values.max() > 65535):
            raise InputError(
                f"cannot read '{path}' as an image: 32-bit integer pixels outside [0, 65535]; "
                "fix by saving it as an 8- or 16-bit image"
            )
        array = values.astype(np.float32) / 65535.0
    elif mode in ("1", "L", "LA", "La"):
        array = np.asarray(image.convert("L"), dtype=np.uint8).astype(np.float32) / 255.0
    elif mode in ("RGB", "RGBA", "RGBa", "P", "PA", "CMYK", "YCbCr", "LAB", "HSV", "RGBX"):
        array = np.asarray(image.convert("RGB"), dtype=np.uint8).astype(np.float32) / 255.0
    else:
        raise InputError(
            f"cannot read '{path}' as an image: unsupported pixel mode {mode!r}; "
            "fix by saving it as an 8- or 16-bit grey or RGB image"
        )
    if array.ndim == 2:
        array = array[:, :, None]
    return np.ascontiguousarray(array, dtype=np.float32)


def image_to_tensor(array: np.ndarray) -> torch.Tensor:
    """``(H, W)``, ``(H, W, 1)`` or ``(H, W, 3)`` array -> ``(3, H, W)`` float32 tensor.

    Grey images are repeated to 3 channels; values are copied as they are (no rescaling).
    """
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3 or array.shape[2] not in (1, 3):
        raise InputError(
            f"expected an (H, W), (H, W, 1) or (H, W, 3) image array, got shape "
            f"{tuple(array.shape)}; fix by dropping alpha or batch dimensions"
        )
    tensor = torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))  # (C, H, W)
    if tensor.shape[0] == 1:
        tensor = tensor.expand(3, -1, -1)
    return tensor.contiguous()
