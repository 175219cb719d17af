"""Depth map files: PFM float32 metres (``inf`` = no depth) or 16-bit PNG millimetres (0 = none).

Written atomically (a temporary name, then a rename). Depth comes from
:func:`crfstereo.depth.disparity_to_depth`.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from PIL import Image

from crfstereo.errors import InputError
from crfstereo.io._atomic import atomic_target, write_bytes_atomically
from crfstereo.io.pfm import read_pfm, write_pfm

__all__ = ["DEPTH_SUFFIXES", "PNG_MAX_DEPTH", "read_depth", "write_depth"]

DEPTH_SUFFIXES = (".pfm", ".png")
# The largest depth a 16-bit PNG in millimetres holds.
PNG_MAX_DEPTH = 65.535


def _depth_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in DEPTH_SUFFIXES:
        raise InputError(
            f"expected a depth file ending in .pfm (float metres) or .png (16-bit millimetres), "
            f"got '{path}'"
        )
    return suffix


def write_depth(path: str | os.PathLike, depth: np.ndarray) -> None:
    """Write an ``(H, W)`` depth map in metres, format from the suffix.

    ``.pfm``: float32 metres, ``inf`` where there is no depth (non-finite or ``<= 0`` input).
    ``.png``: 16-bit millimetres, ``round(1000 Z)``, 0 where there is no depth; depths beyond
    :data:`PNG_MAX_DEPTH` (65.535 m) do not fit and are stored as 0 too (use PFM for them).

    Raises:
        InputError: another suffix, or not an ``(H, W)`` array.
    """
    path = Path(path)
    suffix = _depth_suffix(path)
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2 or depth.size == 0:
        raise InputError(
            f"expected an (H, W) depth map to write to '{path}', got shape {depth.shape}"
        )
    known = np.isfinite(depth) & (depth > 0)
    if suffix == ".pfm":
        with atomic_target(path) as temporary:
            write_pfm(temporary, np.where(known, depth, np.float32(np.inf)))
        return
    millimetres = np.round(np.where(known, depth, 0).astype(np.float64) * 1000.0)
    millimetres[millimetres > 65535] = 0
    buffer = io.BytesIO()
    Image.fromarray(millimetres.astype(np.uint16)).save(buffer, format="PNG")
    write_bytes_atomically(path, buffer.getvalue())


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """Read a depth file written by :func:`write_depth`: ``(H, W)`` float32 metres, ``inf``
    where there is no depth.

    Raises:
        InputError: a missing or unreadable file, another suffix, or a PNG that is not 16-bit.
    """
    path = Path(path)
    suffix = _depth_suffix(path)
    if not path.is_file():
        raise InputError(f"cannot read depth file '{path}': no such file")
    if suffix == ".pfm":
        depth = read_pfm(path)
        return np.where(np.isfinite(depth) & (depth > 0), depth, np.inf).astype(np.float32)
    try:
        with Image.open(path) as image:
            values = np.asarray(image)
    except OSError as error:
        raise InputError(f"cannot read depth file '{path}' as a PNG: {error}") from error
    if values.ndim != 2 or values.dtype not in (np.uint16, np.int32):
        raise InputError(
            f"expected a 16-bit grey PNG of millimetres in '{path}', got {values.dtype} values "
            f"of shape {values.shape}"
        )
    return np.where(values > 0, values / 1000.0, np.inf).astype(np.float32)
