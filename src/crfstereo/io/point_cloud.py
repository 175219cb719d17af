"""Point clouds as binary little-endian PLY: float ``x, y, z`` and uchar ``red, green, blue``.

The layout every viewer reads (MeshLab, CloudCompare, Open3D, Blender). Written atomically (a
temporary name, then a rename). Points come from :func:`crfstereo.depth.disparity_to_points`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from crfstereo.errors import InputError
from crfstereo.io._atomic import write_bytes_atomically

__all__ = ["read_ply", "write_ply"]

_VERTEX = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)
_PROPERTIES = [
    "property float x",
    "property float y",
    "property float z",
    "property uchar red",
    "property uchar green",
    "property uchar blue",
]


def write_ply(
    path: str | os.PathLike,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    *,
    comment: str | None = None,
) -> None:
    """Write ``points`` (and their colours) as a binary little-endian PLY file.

    Args:
        path: the output file (``.ply``).
        points: ``(N, 3)`` float coordinates.
        colors: ``(N, 3)`` uint8 RGB; ``None``: white.
        comment: one line stored in the header (e.g. the coordinate frame).

    Raises:
        InputError: wrong shapes, a suffix other than ``.ply``, or a comment with a newline.
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise InputError(f"expected a point cloud path ending in .ply, got '{path}'")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"expected (N, 3) points to write to '{path}', got {points.shape}")
    if colors is None:
        colors = np.full(points.shape, 255, np.uint8)
    colors = np.asarray(colors)
    if colors.shape != points.shape or colors.dtype != np.uint8:
        raise InputError(
            f"expected (N, 3) uint8 colours for {len(points)} points in '{path}', got "
            f"{colors.dtype} of shape {colors.shape}"
        )
    if comment is not None and ("\n" in comment or "\r" in comment):
        raise InputError(f"expected a one-line PLY comment, got {comment!r}")
    vertices = np.empty(len(points), _VERTEX)
    for axis, name in enumerate(("x", "y", "z")):
        vertices[name] = points[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertices[name] = colors[:, channel]
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {comment}"] if comment else []
    header += [f"element vertex {len(points)}", *_PROPERTIES, "end_header"]
    data = ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes()
    write_bytes_atomically(path, data)


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY file in :func:`write_ply`'s layout.

    Returns:
        ``(points, colors)``: ``(N, 3)`` float32 and ``(N, 3)`` uint8.

    Raises:
        InputError: a missing file, or another PLY layout (ASCII, big endian, other properties,
            faces); fix by converting it with a mesh tool.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"cannot read point cloud '{path}': no such file")
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(f"expected a PLY header 'ply ... end_header' in '{path}'")
    lines = [
        line
        for line in data[:end].decode("ascii", errors="replace").splitlines()
        if not line.startswith("comment")
    ]
    count_lines = [line for line in lines if line.startswith("element vertex ")]
    expected = ["ply", "format binary_little_endian 1.0", *count_lines[:1], *_PROPERTIES]
    if lines != expected:
        raise InputError(
            f"expected a binary little-endian PLY with float x, y, z and uchar red, green, blue "
            f"vertices only in '{path}', got the header {lines}"
        )
    count = int(count_lines[0].split()[2])
    body = data[end + len(b"end_header\n") :]
    if len(body) != count * _VERTEX.itemsize:
        raise InputError(
            f"PLY file '{path}' is truncated: {count} vertices need {count * _VERTEX.itemsize} "
            f"bytes, found {len(body)}"
        )
    vertices = np.frombuffer(body, _VERTEX, count=count)
    points = np.stack([vertices[name] for name in ("x", "y", "z")], axis=1).astype(np.float32)
    colors = np.stack([vertices[name] for name in ("red", "green", "blue")], axis=1)
    return points, colors
