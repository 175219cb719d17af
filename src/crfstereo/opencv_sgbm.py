"""OpenCV's StereoSGBM as a pipeline: the classical baseline users reach for.

StereoSGBM (Hirschmüller's SGM with OpenCV's Birchfield–Tomasi block cost) computes its own cost,
so it takes no external volume. It lives in the dev extra (``opencv-python-headless``); building
the pipeline without it raises an error that says how to install it. Pixels SGBM leaves without a
disparity (left-right check, uniqueness, speckle filter) are filled from the nearest valid pixel
on the same row (left first, as KITTI's background interpolation), so the map is dense.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from crfstereo.errors import InputError

__all__ = ["OpenCVSGBM", "opencv_sgbm", "fill_invalid_along_rows"]


def fill_invalid_along_rows(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels with the nearest valid value to the left on the row, else to the
    right; rows without any valid pixel become 0. ``(H, W)`` float arrays."""
    height, width = disparity.shape
    columns = np.broadcast_to(np.arange(width), (height, width))
    last_left = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
    first_right = np.minimum.accumulate(np.where(valid, columns, width)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(height)[:, None]
    from_left = disparity[rows, np.clip(last_left, 0, width - 1)]
    from_right = disparity[rows, np.clip(first_right, 0, width - 1)]
    filled = np.where(last_left >= 0, from_left, np.where(first_right < width, from_right, 0.0))
    return np.where(valid, disparity, filled).astype(np.float32)


def _num_disparities(max_disparity: int) -> int:
    """SGBM's ``numDisparities``: ``max_disparity`` rounded up to a multiple of 16."""
    return 16 * int(np.ceil(max_disparity / 16))


def opencv_sgbm(
    left: np.ndarray, right: np.ndarray, max_disparity: int, *, block_size: int = 5
) -> np.ndarray:
    """StereoSGBM disparity ``(H, W)`` float32 for uint8 ``(H, W, 3)`` images.

    Settings: ``numDisparities`` = ``max_disparity`` rounded up to a multiple of 16 (results
    clipped to ``max_disparity - 1``), ``P1 = 8·3·b²``, ``P2 = 32·3·b²`` (OpenCV's documented
    choice), uniqueness 10, speckle window 100 / range 2, ``disp12MaxDiff`` 1, mode SGBM_3WAY.
    """
    try:
        import cv2
    except ImportError as error:
        raise InputError(
            "the opencv-sgbm pipeline needs OpenCV: pip install opencv-python-headless "
            "(or pip install 'crfstereo[dev]')"
        ) from error
    num_disparities = _num_disparities(max_disparity)
    if left.shape[1] <= num_disparities or left.shape != right.shape:
        # OpenCV fails on such images, and crashes the process (segfault) on some of them.
        raise InputError(
            f"expected two images of one size with width > {num_disparities} for OpenCV "
            f"StereoSGBM at max-disparity {max_disparity}, got {left.shape[:2]} and "
            f"{right.shape[:2]} (H, W); fix by a smaller --max-disparity or larger images"
        )
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disparities,
        blockSize=block_size,
        P1=8 * 3 * block_size**2,
        P2=32 * 3 * block_size**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    # OpenCV returns fixed point with 4 fractional bits; negative = no disparity.
    raw = matcher.compute(left, right).astype(np.float32) / 16.0
    valid = raw >= 0
    return np.clip(fill_invalid_along_rows(raw, valid), 0, max_disparity - 1)


class OpenCVSGBM(nn.Module):
    """``forward(left, right, max_disparity)``: ``(B, 3, H, W)`` in ``[0, 1]`` ->
    ``(B, 1, H, W)`` disparity, one image at a time through OpenCV on the CPU."""

    name = "opencv-sgbm"

    def __init__(self, *, block_size: int = 5) -> None:
        super().__init__()
        self.block_size = block_size

    def minimum_size(self, max_disparity: int):
        """Width above ``numDisparities`` (``max_disparity`` rounded up to a multiple of 16):
        found by trying, narrower images make OpenCV fail or crash."""
        from crfstereo.checks import SizeLimit

        count = _num_disparities(max_disparity)
        return SizeLimit(
            1,
            count + 1,
            f"OpenCV StereoSGBM searches numDisparities = max-disparity {max_disparity} rounded "
            f"up to a multiple of 16 = {count} and needs a wider image; a smaller "
            "--max-disparity lowers the limit",
        )

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> torch.Tensor:
        from crfstereo.checks import check_pair

        check_pair(
            left, right, max_disparity, minimum=self.minimum_size(max_disparity), pipeline=self.name
        )
        outputs = []
        for left_image, right_image in zip(left, right, strict=True):
            # (3, H, W) in [0, 1] -> (H, W, 3) uint8
            to_uint8 = lambda image: (  # noqa: E731
                (image.detach().cpu().permute(1, 2, 0).clamp(0, 1) * 255).round().byte().numpy()
            )
            disparity = opencv_sgbm(
                to_uint8(left_image),
                to_uint8(right_image),
                max_disparity,
                block_size=self.block_size,
            )
            outputs.append(torch.from_numpy(disparity))
        return torch.stack(outputs)[:, None].to(left.device)
