"""From disparity to depth and to a coloured point cloud of the left camera.

A rectified pair with focal length ``f`` (pixels), baseline ``B`` (metres) and ``doffs`` (the
right principal point's column minus the left's, pixels) sees the left pixel ``(u, v)`` with
disparity ``d`` (``docs/conventions.md``: ``x_right = x_left - d``) at depth

    Z = f B / (d + doffs),

and at ``X = (u - cx) Z / f``, ``Y = (v - cy) Z / f_y`` in the left camera's frame: ``x`` to the
right, ``y`` down, ``z`` forward, metres (OpenCV's and KITTI's camera frame). The calibration
comes from :mod:`crfstereo.io.calibration`; files are written by
:func:`crfstereo.io.write_depth` (PFM or 16-bit PNG) and :func:`crfstereo.io.write_ply`.

Example:
    >>> import numpy as np
    >>> from crfstereo.io import StereoCalibration
    >>> calibration = StereoCalibration(focal_length=700.0, baseline=0.5, cx=1.0, cy=0.5)
    >>> disparity_to_depth(np.array([[35.0, 70.0, 0.0]], np.float32), calibration)
    array([[10.,  5., inf]], dtype=float32)
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from crfstereo.errors import InputError
from crfstereo.io.calibration import StereoCalibration, check_calibration
from crfstereo.io.depth import write_depth
from crfstereo.io.point_cloud import write_ply

__all__ = [
    "POINT_CLOUD_FRAME",
    "PointCloud",
    "disparity_to_depth",
    "disparity_to_points",
    "write_depth_and_points",
]

POINT_CLOUD_FRAME = "left camera frame: x right, y down, z forward, metres"


class PointCloud(NamedTuple):
    """Points of the pixels with a depth, in row-major pixel order.

    Attributes:
        points: ``(N, 3)`` float32 ``(x, y, z)`` in metres, left camera frame.
        colors: ``(N, 3)`` uint8 RGB of the left image, or ``None`` without an image.
        rows, columns: ``(N,)`` int64 pixel of each point (``v``, ``u``).
    """

    points: np.ndarray
    colors: np.ndarray | None
    rows: np.ndarray
    columns: np.ndarray


def _as_map(disparity: object) -> np.ndarray:
    if hasattr(disparity, "detach"):
        disparity = disparity.detach().cpu().numpy()
    array = np.asarray(disparity)
    while array.ndim > 2 and array.shape[0] == 1:
        array = array[0]  # (1, 1, H, W) or (1, H, W) -> (H, W)
    if array.ndim != 2 or array.size == 0:
        raise InputError(
            f"expected an (H, W) disparity map, got shape {tuple(np.shape(disparity))}; fix by "
            "selecting one map of the batch"
        )
    return array.astype(np.float32, copy=False)


def disparity_to_depth(
    disparity: np.ndarray,
    calibration: StereoCalibration,
    *,
    valid_mask: np.ndarray | None = None,
    min_depth: float | None = None,
    max_depth: float | None = None,
) -> np.ndarray:
    """Depth ``Z = f B / (d + doffs)`` of every pixel of a left-referenced disparity map.

    Args:
        disparity: ``(H, W)`` (or ``(1, H, W)``, ``(1, 1, H, W)``) pixels, array or tensor.
        calibration: the pair's; its image size, when it states one, must be ``W x H``.
        valid_mask: ``(H, W)`` bool, True where the disparity is known (default: all).
        min_depth, max_depth: metres; depths outside ``[min_depth, max_depth]`` become "no
            depth" (a range cut, e.g. to drop the far background from a point cloud).

    Returns:
        ``(H, W)`` float32 metres; ``inf`` (no depth) where the disparity is not finite, not
        valid, or ``d + doffs <= 0`` (no intersection in front of the camera), and outside the
        range.

    Raises:
        InputError: a calibration of another image size, a mask of another shape, or an empty
            or reversed range.
    """
    disparity = _as_map(disparity)
    height, width = disparity.shape
    calibration = check_calibration(calibration, height, width)
    if min_depth is not None and max_depth is not None and not min_depth < max_depth:
        raise InputError(
            f"expected min_depth < max_depth, got {min_depth} and {max_depth} (metres)"
        )
    denominator = disparity.astype(np.float64) + calibration.doffs
    known = np.isfinite(denominator) & (denominator > 0)
    if valid_mask is not None:
        valid_mask = np.asarray(valid_mask, dtype=bool)
        while valid_mask.ndim > 2 and valid_mask.shape[0] == 1:
            valid_mask = valid_mask[0]
        if valid_mask.shape != (height, width):
            raise InputError(
                f"expected a valid mask of the disparity's shape {(height, width)}, got "
                f"{valid_mask.shape}"
            )
        known &= valid_mask
    depth = np.full((height, width), np.inf)
    depth[known] = calibration.focal_length * calibration.baseline / denominator[known]
    if min_depth is not None:
        depth[depth < min_depth] = np.inf
    if max_depth is not None:
        depth[depth > max_depth] = np.inf
    return depth.astype(np.float32)


def _colors(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 of an ``(H, W)``, ``(H, W, 1|3|4)`` uint8 / uint16 / float image."""
    array = np.asarray(image)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[:2] != (height, width) or array.shape[2] not in (1, 3, 4):
        raise InputError(
            f"expected the left image as an ({height}, {width}[, 1|3|4]) array for the point "
            f"colours, got shape {np.shape(image)}"
        )
    array = array[..., :3]
    if array.shape[2] == 1:
        array = np.repeat(array, 3, axis=2)
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)
    if array.dtype == np.uint16:
        return (array // 257).astype(np.uint8)
    return np.round(np.clip(array.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def disparity_to_points(
    disparity: np.ndarray,
    calibration: StereoCalibration,
    image: np.ndarray | None = None,
    *,
    valid_mask: np.ndarray | None = None,
    min_depth: float | None = None,
    max_depth: float | None = None,
) -> PointCloud:
    """The 3-D point of every pixel with a depth, in the left camera frame.

    ``z = Z`` of :func:`disparity_to_depth`, ``x = (u - cx) z / f``, ``y = (v - cy) z / f_y``
    (``u`` the column, ``v`` the row, pixel centres at integers), so that each point projects
    back onto its pixel: ``u = f x / z + cx``, ``v = f_y y / z + cy``.

    Args:
        disparity, calibration, valid_mask, min_depth, max_depth: as for
            :func:`disparity_to_depth`.
        image: the left image, ``(H, W)`` or ``(H, W, 1|3|4)`` uint8, uint16 or float in
            ``[0, 1]``, for the points' colours; ``None``: no colours.

    Returns:
        :class:`PointCloud` of the ``N`` pixels with a depth, row-major.
    """
    disparity = _as_map(disparity)
    height, width = disparity.shape
    calibration = check_calibration(calibration, height, width)
    depth = disparity_to_depth(
        disparity,
        calibration,
        valid_mask=valid_mask,
        min_depth=min_depth,
        max_depth=max_depth,
    ).astype(np.float64)
    rows, columns = np.nonzero(np.isfinite(depth))
    z = depth[rows, columns]
    x = (columns - calibration.cx) * z / calibration.focal_length
    y = (rows - calibration.cy) * z / calibration.vertical_focal_length
    points = np.stack([x, y, z], axis=1).astype(np.float32)  # (N, 3)
    colors = None
    if image is not None:
        colors = _colors(image, height, width)[rows, columns]  # (H, W, 3) -> (N, 3)
    return PointCloud(points, colors, rows.astype(np.int64), columns.astype(np.int64))


def write_depth_and_points(
    disparity: np.ndarray,
    calibration: StereoCalibration,
    *,
    image: np.ndarray | None = None,
    depth_path: str | os.PathLike | None = None,
    point_cloud_path: str | os.PathLike | None = None,
    min_depth: float | None = None,
    max_depth: float | None = None,
) -> PointCloud | None:
    """Write the depth map (``.pfm`` metres / ``.png`` millimetres) and the PLY point cloud of
    a disparity map, each atomically; either path may be ``None``.

    Returns:
        The point cloud when one was written, else ``None``.
    """
    if depth_path is not None:
        depth = disparity_to_depth(disparity, calibration, min_depth=min_depth, max_depth=max_depth)
        write_depth(depth_path, depth)
    if point_cloud_path is None:
        return None
    cloud = disparity_to_points(
        disparity, calibration, image, min_depth=min_depth, max_depth=max_depth
    )
    write_ply(point_cloud_path, cloud.points, cloud.colors, comment=POINT_CLOUD_FRAME)
    return cloud
