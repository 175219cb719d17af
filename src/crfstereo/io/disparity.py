"""Disparity map files: KITTI 16-bit PNG, Middlebury PFM / 8-bit PNG, and dispatch by content.

Every reader returns ``(disparity, valid)``: ``(H, W)`` float32 pixels (left-referenced,
``x_right = x_left - d``) with 0 stored where ``valid`` (``(H, W)`` bool) is False. Sentinels
become the mask (KITTI and 8-bit PNG: 0 = unknown; PFM: non-finite = unknown). See
``docs/conventions.md``.

=====================  ==========================================  =========================
file                   decode                                      unknown
=====================  ==========================================  =========================
PFM (``Pf``)           float32 as stored                           non-finite (``inf``)
16-bit PNG (KITTI)     ``value / 256``                             ``value == 0``
8-bit PNG (Middlebury) ``value / scale`` (2001: 8, 2003 Q: 4, ...)  ``value == 0``
=====================  ==========================================  =========================
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

from crfstereo.errors import InputError
from crfstereo.io.image import decode_image
from crfstereo.io.pfm import read_pfm, write_pfm

__all__ = [
    "read_kitti_disparity",
    "write_kitti_disparity",
    "read_middlebury_disparity",
    "read_disparity",
    "write_disparity",
    "WRITE_SUFFIXES",
]

WRITE_SUFFIXES = (".pfm", ".png")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")


def _as_map(disparity: object, path: str | os.PathLike) -> np.ndarray:
    """Accept (H, W), (1, H, W), (1, 1, H, W) arrays or tensors; return an (H, W) array."""
    if hasattr(disparity, "detach"):
        disparity = disparity.detach().cpu().numpy()
    array = np.asarray(disparity)
    while array.ndim > 2 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2 or array.size == 0:
        raise InputError(
            f"expected an (H, W) disparity map to write to '{path}', got shape "
            f"{tuple(np.shape(disparity))}; fix by selecting one map of the batch"
        )
    return array


def _open_png(path: Path) -> Image.Image:
    if not path.is_file():
        raise InputError(f"cannot read disparity file '{path}': no such file")
    return decode_image(path, f"disparity file '{path}'")


def _sixteen_bit_values(image: Image.Image, path: Path) -> np.ndarray:
    values = np.asarray(image)
    if image.mode == "I" and values.size and (values.min() < 0 or values.max() > 65535):
        raise InputError(f"expected 16-bit values in KITTI disparity '{path}', got 32-bit ones")
    return values.astype(np.int64)


def read_kitti_disparity(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI 16-bit PNG disparity map: ``d = value / 256``, ``value == 0`` = no GT.

    Returns:
        ``(disparity, valid)``: ``(H, W)`` float32 and ``(H, W)`` bool.

    Raises:
        InputError: missing file, not a PNG, or not 16-bit single-channel.
    """
    path = Path(path)
    image = _open_png(path)
    if image.mode not in _SIXTEEN_BIT_MODES:
        raise InputError(
            f"expected a 16-bit single-channel PNG (KITTI disparity) in '{path}', got mode "
            f"{image.mode!r}; fix by passing a KITTI disparity PNG (8-bit Middlebury maps need a "
            "scale: use read_middlebury_disparity or --gt-scale)"
        )
    values = _sixteen_bit_values(image, path)
    valid = values > 0
    disparity = (values.astype(np.float32) / np.float32(256.0)) * valid
    return disparity.astype(np.float32), valid


def write_kitti_disparity(
    path: str | os.PathLike, disparity: np.ndarray, valid: np.ndarray | None = None
) -> None:
    """Write a KITTI 16-bit PNG: ``max(round(d * 256), 1)`` where valid, 0 elsewhere.

    Args:
        path: output ``.png``.
        disparity: ``(H, W)`` (or ``(1, H, W)``) pixels; array or tensor.
        valid: optional ``(H, W)`` bool; non-finite and negative disparities are invalid anyway.

    Raises:
        InputError: bad shape, or a valid disparity above 65535 / 256 (= 255.996 px).
    """
    array = _as_map(disparity, path).astype(np.float64)
    mask = np.isfinite(array) & (array >= 0)
    if valid is not None:
        valid_array = _as_map(valid, path).astype(bool)
        if valid_array.shape != array.shape:
            raise InputError(
                f"expected a valid mask of shape {array.shape} for '{path}', "
                f"got {valid_array.shape}"
            )
        mask &= valid_array
    scaled = np.where(mask, np.round(np.where(mask, array, 0.0) * 256.0), 0.0)
    if scaled.max(initial=0.0) > 65535:
        raise InputError(
            f"expected disparities below 256 px to write KITTI PNG '{path}', got "
            f"{array[mask].max():.3f}; fix by writing PFM instead (use a .pfm suffix)"
        )
    values = np.where(mask, np.maximum(scaled, 1.0), 0.0).astype(np.uint16)
    Image.fromarray(values).save(Path(path), format="PNG")


def read_middlebury_disparity(
    path: str | os.PathLike, *, scale: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read Middlebury ground truth: PFM (``inf`` = unknown) or 8-bit PNG ÷ ``scale`` (0 = unknown).

    Args:
        path: ``disp0GT.pfm`` (2014 / MiddEval3) or ``disp2.png`` / ``disp1.png`` / ``ground.png``.
        scale: required for PNG files: 8 (2001), 4 (2003 quarter), 3 (2005/2006 third), 2 (half),
            1 (full).

    Returns:
        ``(disparity, valid)``: ``(H, W)`` float32 and ``(H, W)`` bool.
    """
    path = Path(path)
    head = _read_head(path)
    if head.startswith((b"Pf", b"PF")):
        return _pfm_disparity(path)
    image = _open_png(path)
    return _eight_bit_disparity(image, path, scale)


def _read_head(path: Path) -> bytes:
    try:
        with open(path, "rb") as handle:
            return handle.read(8)
    except OSError as error:
        raise InputError(
            f"cannot read disparity file '{path}': {error.strerror or error}"
        ) from error


def _pfm_disparity(path: Path) -> tuple[np.ndarray, np.ndarray]:
    array = read_pfm(path)
    if array.ndim != 2:
        raise InputError(
            f"expected a single-channel PFM ('Pf') disparity map in '{path}', got 3 channels ('PF')"
        )
    valid = np.isfinite(array)
    return np.where(valid, array, 0.0).astype(np.float32), valid


def _eight_bit_disparity(
    image: Image.Image, path: Path, scale: float | None
) -> tuple[np.ndarray, np.ndarray]:
    if image.mode == "P":
        image = image.convert("L")
    if image.mode != "L":
        raise InputError(
            f"expected an 8-bit single-channel disparity PNG in '{path}', got mode {image.mode!r}"
        )
    if scale is None:
        raise InputError(
            f"'{path}' is an 8-bit disparity PNG whose scale is unknown; fix by giving it "
            "(--gt-scale / scale=: 8 for Middlebury 2001, 4 for 2003 quarter size, 3 for "
            "2005/2006 third size, 2 half, 1 full)"
        )
    if not scale > 0:
        raise InputError(f"expected a positive disparity scale for '{path}', got {scale}")
    values = np.asarray(image, dtype=np.uint8)
    valid = values > 0
    disparity = values.astype(np.float32) / np.float32(scale)
    return disparity.astype(np.float32), valid


def read_disparity(
    path: str | os.PathLike, *, scale: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read any supported disparity file, choosing the decoder from its content.

    PFM -> as stored, non-finite = unknown; 16-bit PNG -> KITTI (``/ 256``, 0 = unknown); 8-bit PNG
    -> ``/ scale``, 0 = unknown (``scale`` required). ``scale`` is ignored for PFM and 16-bit PNG.

    Returns:
        ``(disparity, valid)``: ``(H, W)`` float32 (0 where invalid) and ``(H, W)`` bool.
    """
    path = Path(path)
    head = _read_head(path)
    if head.startswith((b"Pf", b"PF")):
        return _pfm_disparity(path)
    if not head.startswith(_PNG_MAGIC):
        raise InputError(
            f"cannot read disparity file '{path}': expected PFM ('Pf' header) or PNG, got "
            f"{head!r}; fix by passing a .pfm or KITTI / Middlebury .png map"
        )
    image = _open_png(path)
    if image.mode in _SIXTEEN_BIT_MODES:
        return read_kitti_disparity(path)
    return _eight_bit_disparity(image, path, scale)


def write_disparity(path: str | os.PathLike, disparity: np.ndarray) -> None:
    """Write a left-referenced disparity map, format from the suffix.

    ``.pfm``: float32 PFM, non-finite values stored as ``inf`` (Middlebury's "unknown").
    ``.png``: KITTI 16-bit, non-finite or negative values stored as 0 (invalid).

    Args:
        path: output file ending in ``.pfm`` or ``.png``.
        disparity: ``(H, W)`` (or ``(1, H, W)``, ``(1, 1, H, W)``) array or tensor.
    """
    path = Path(path)
    array = _as_map(disparity, path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        array = array.astype(np.float32)
        write_pfm(path, np.where(np.isfinite(array), array, np.float32(np.inf)))
    elif suffix == ".png":
        write_kitti_disparity(path, array)
    else:
        raise InputError(
            f"expected a disparity output ending in {' or '.join(WRITE_SUFFIXES)}, got '{path}'; "
            "fix by choosing .pfm (float32) or .png (KITTI 16-bit)"
        )
