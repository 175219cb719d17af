"""Portable Float Map (PFM) reading and writing.

Format (as written by the Middlebury and Scene Flow tools)::

    PF | Pf            "PF" = 3 channels (RGB), "Pf" = 1 channel
    W H                width and height in pixels
    scale              its sign gives the byte order: negative = little endian
    <float32 data>     W * H * C samples, rows stored bottom-to-top

Arrays in crfstereo are top-to-bottom, so :func:`read_pfm` flips the rows on reading and
:func:`write_pfm` flips them back. Both are exact: ``read_pfm(write_pfm(a)) == a`` bit for bit,
``inf`` and ``nan`` included.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from crfstereo.errors import InputError

__all__ = ["read_pfm", "write_pfm"]

_WHITESPACE = b" \t\r\n"


def _header_tokens(data: bytes, path: Path) -> tuple[list[bytes], int]:
    """The four header tokens (type, width, height, scale) and the offset just after the scale."""
    tokens: list[bytes] = []
    position = 0
    while len(tokens) < 4:
        while position < len(data) and data[position] in _WHITESPACE:
            position += 1
        start = position
        while position < len(data) and data[position] not in _WHITESPACE:
            position += 1
            if position - start > 32:  # no header token is this long: binary garbage
                break
        if position == start or position - start > 32:
            raise InputError(
                f"expected a PFM header 'Pf'/'PF', width, height and scale in '{path}', "
                f"got {data[:40]!r}; fix by passing a valid PFM file"
            )
        tokens.append(data[start:position])
    return tokens, position


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file into a top-to-bottom float32 array.

    Args:
        path: the ``.pfm`` file.

    Returns:
        ``(H, W)`` float32 for ``Pf`` files, ``(H, W, 3)`` for ``PF`` files, rows top-to-bottom,
        in native byte order.

    Raises:
        InputError: the file is missing, has a bad header or holds too few bytes.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputError(f"cannot read PFM file '{path}': {error.strerror or error}") from error
    tokens, end = _header_tokens(data, path)
    kind, width_token, height_token, scale_token = tokens
    if kind not in (b"PF", b"Pf"):
        raise InputError(
            f"expected a PFM header 'Pf' or 'PF' in '{path}', got {kind[:8]!r}; "
            "fix by passing a PFM file (or a PNG for KITTI / Middlebury ground truth)"
        )
    channels = 3 if kind == b"PF" else 1
    try:
        width, height = int(width_token), int(height_token)
        scale = float(scale_token)
    except ValueError as error:
        raise InputError(
            f"expected integer width and height and a float scale in the PFM header of '{path}', "
            f"got {width_token!r} {height_token!r} {scale_token!r}"
        ) from error
    if width <= 0 or height <= 0:
        raise InputError(f"expected a positive PFM size in '{path}', got {width}x{height}")
    if scale == 0.0 or not np.isfinite(scale):
        raise InputError(
            f"expected a non-zero finite PFM scale (its sign gives the byte order) in '{path}', "
            f"got {scale_token.decode(errors='replace')}"
        )
    count = width * height * channels
    # The header ends with one whitespace byte after the scale; some writers add spaces before it,
    # so the data is taken as the last 4*count bytes after checking that only whitespace precedes.
    data_start = len(data) - 4 * count
    if data_start < end + 1:
        raise InputError(
            f"PFM file '{path}' is truncated: its header says {width}x{height}x{channels} float32 "
            f"({4 * count} bytes), found {max(len(data) - end - 1, 0)} bytes of data"
        )
    if any(byte not in _WHITESPACE for byte in data[end:data_start]):
        raise InputError(
            f"PFM file '{path}' has {data_start - end} unexpected bytes between its header and its "
            f"{width}x{height}x{channels} float32 data; fix by rewriting it with a PFM writer"
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    array = np.frombuffer(data, dtype=dtype, count=count, offset=data_start)
    shape = (height, width) if channels == 1 else (height, width, 3)
    # PFM stores rows bottom-to-top.
    return np.ascontiguousarray(array.reshape(shape)[::-1]).astype(np.float32, copy=False)


def write_pfm(path: str | os.PathLike, array: np.ndarray, *, little_endian: bool = True) -> None:
    """Write a top-to-bottom ``(H, W)``, ``(H, W, 1)`` or ``(H, W, 3)`` array as PFM float32.

    Args:
        path: the output file (any suffix; ``.pfm`` by convention).
        array: image or disparity map; converted to float32 (``inf``/``nan`` kept as they are).
        little_endian: byte order of the data; the header's scale is ``-1.0`` for little endian,
            ``1.0`` for big endian.

    Raises:
        InputError: the array is not 2-D or ``(H, W, 1|3)``, or is empty.
    """
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)) or array.size == 0:
        raise InputError(
            f"expected an (H, W) or (H, W, 3) array to write as PFM to '{path}', "
            f"got shape {tuple(array.shape)}; fix by squeezing batch/channel dimensions"
        )
    height, width = array.shape[:2]
    kind = "PF" if array.ndim == 3 else "Pf"
    dtype = "<f4" if little_endian else ">f4"
    header = f"{kind}\n{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    body = np.ascontiguousarray(array[::-1], dtype=dtype).tobytes()
    Path(path).write_bytes(header + body)
