"""Reading images into one float layout.

:func:`read_image` returns a NumPy ``(H, W, C)`` float32 array in ``[0, 1]`` with ``C = 1`` (grey)
or ``C = 3`` (RGB): 8-bit files are divided by 255, 16-bit files by 65535, an alpha channel is
dropped and palette images are converted to RGB. :func:`image_to_tensor` turns that into the
``(3, H, W)`` tensor the dataset readers return (grey repeated to 3 channels). See
``docs/conventions.md``.
"""

from __future__ import annotations

import os
import struct
import zlib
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
    return decode_image(path, f"'{path}'")


def decode_image(path: Path, described: str) -> Image.Image:
    """The file ``path`` opened and decoded by Pillow.

    Raises:
        InputError: ``cannot read <described> as an image: <why>`` for a file Pillow cannot
            decode (``described`` names the file, e.g. ``disparity file 'x.png'``).
    """
    try:
        image = Image.open(path)
        image.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise InputError(f"cannot read {described} as an image: {error}") from error
    return image


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_SIXTEEN_BIT_COLOR_TYPES = {2: 3, 4: 2, 6: 4}  # PNG colour type -> samples per pixel


def _sixteen_bit_png_channels(path: Path) -> int | None:
    """Samples per pixel of a 16-bit RGB / RGBA / grey+alpha PNG, else None.

    Pillow reduces these to 8 bits silently, so crfstereo decodes them itself.
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(33)
    except OSError:
        return None
    if len(head) < 33 or not head.startswith(_PNG_MAGIC) or head[12:16] != b"IHDR":
        return None
    bit_depth, color_type = head[24], head[25]
    if bit_depth != 16:
        return None
    return _SIXTEEN_BIT_COLOR_TYPES.get(color_type)


def _unfilter_row(kind: int, row: np.ndarray, previous: np.ndarray, bpp: int) -> np.ndarray:
    """Undo one PNG scanline filter (None, Sub, Up, Average, Paeth) on int64 bytes."""
    if kind == 0:
        return row
    if kind == 1:  # Sub: running sum along the row per byte position of a pixel
        return np.cumsum(row.reshape(-1, bpp), axis=0).reshape(-1) % 256
    if kind == 2:  # Up
        return (row + previous) % 256
    out = row.copy()
    for start in range(0, row.size, bpp):  # Average and Paeth depend on the reconstructed left
        left = out[start - bpp : start] if start else np.zeros(bpp, np.int64)
        up = previous[start : start + bpp]
        if kind == 3:
            predictor = (left + up) // 2
        else:
            upper_left = previous[start - bpp : start] if start else np.zeros(bpp, np.int64)
            estimate = left + up - upper_left
            distance_left = np.abs(estimate - left)
            distance_up = np.abs(estimate - up)
            distance_upper_left = np.abs(estimate - upper_left)
            predictor = np.where(
                (distance_left <= distance_up) & (distance_left <= distance_upper_left),
                left,
                np.where(distance_up <= distance_upper_left, up, upper_left),
            )
        out[start : start + bpp] = (row[start : start + bpp] + predictor) % 256
    return out


def _read_sixteen_bit_png(path: Path, channels: int) -> np.ndarray:
    """``(H, W, channels)`` uint16 samples of a non-interlaced 16-bit PNG."""
    data = path.read_bytes()
    position, idat, header = 8, [], None
    try:
        while position < len(data):
            (length,) = struct.unpack(">I", data[position : position + 4])
            kind = data[position + 4 : position + 8]
            body = data[position + 8 : position + 8 + length]
            if kind == b"IHDR":
                header = struct.unpack(">IIBBBBB", body)
            elif kind == b"IDAT":
                idat.append(body)
            elif kind == b"IEND":
                break
            position += 12 + length
        width, height, _, _, _, _, interlace = header
        if interlace:
            raise InputError(
                f"cannot read '{path}' as an image: interlaced 16-bit colour PNGs are not "
                "supported; fix by saving it without interlacing"
            )
        raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8)
    except (struct.error, TypeError, zlib.error) as error:
        raise InputError(f"cannot read '{path}' as an image: corrupt PNG ({error})") from error
    bpp = 2 * channels
    stride = width * bpp
    if raw.size != height * (stride + 1):
        raise InputError(f"cannot read '{path}' as an image: truncated PNG data")
    rows = raw.reshape(height, stride + 1).astype(np.int64)
    previous = np.zeros(stride, np.int64)
    decoded = np.empty((height, stride), np.uint8)
    for y in range(height):
        if rows[y, 0] > 4:
            raise InputError(f"cannot read '{path}' as an image: bad PNG filter {rows[y, 0]}")
        previous = _unfilter_row(int(rows[y, 0]), rows[y, 1:], previous, bpp)
        decoded[y] = previous
    return decoded.view(">u2").reshape(height, width, channels).astype(np.uint16)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an 8/16-bit grey, grey+alpha, RGB, RGBA or palette image.

    Args:
        path: any format Pillow reads (PNG, PPM/PGM, JPEG, TIFF, ...). 16-bit colour PNGs
            (which Pillow would cut to 8 bits) are decoded at full precision.

    Returns:
        ``(H, W, C)`` float32 in ``[0, 1]``, ``C = 1`` for grey files and ``C = 3`` otherwise.

    Raises:
        InputError: missing file, not an image, or an unsupported mode (e.g. float images).
    """
    path = Path(path)
    image = _open(path)
    channels = _sixteen_bit_png_channels(path)
    if channels is not None:
        samples = _read_sixteen_bit_png(path, channels).astype(np.float32) / 65535.0
        # (H, W, C): keep grey or RGB, drop alpha
        return np.ascontiguousarray(samples[:, :, :1] if channels == 2 else samples[:, :, :3])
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
