"""Crops on :class:`StereoSample` for training and batching.

Both views and all ground-truth fields are cut at the same window. A left-referenced disparity is
unchanged by a common crop (``x_right = x_left - d`` holds in the cropped coordinates too); some
matches then fall outside the right crop, as at any image border.
"""

from __future__ import annotations

import dataclasses

import torch

from crfstereo.data.sample import StereoSample
from crfstereo.errors import InputError
from crfstereo.io.calibration import check_calibration

__all__ = ["crop", "random_crop", "center_crop"]


def _check_size(sample: StereoSample, height: int, width: int) -> tuple[int, int]:
    _, image_height, image_width = sample.left.shape
    if not (0 < height <= image_height and 0 < width <= image_width):
        raise InputError(
            f"expected a crop of 1..{image_height} x 1..{image_width} (the size of "
            f"'{sample.name}'), got {height} x {width}; fix by choosing a smaller crop"
        )
    return image_height, image_width


def crop(sample: StereoSample, top: int, left: int, height: int, width: int) -> StereoSample:
    """Cut the window ``[top:top+height, left:left+width]`` from every tensor of ``sample``; a
    calibration's principal point moves with the window (``cx - left``, ``cy - top``)."""
    image_height, image_width = _check_size(sample, height, width)
    if not (0 <= top <= image_height - height and 0 <= left <= image_width - width):
        raise InputError(
            f"expected the crop window inside the {image_height} x {image_width} image of "
            f"'{sample.name}', got top={top}, left={left}, size {height} x {width}"
        )
    changes = {}
    for field in (
        "left",
        "right",
        "disparity",
        "valid_mask",
        "nonoccluded_mask",
        "left_right_mask",
    ):
        value = getattr(sample, field)
        if value is not None:
            changes[field] = value[..., top : top + height, left : left + width].contiguous()
    if sample.calibration is not None:
        calibration = check_calibration(
            sample.calibration,
            image_height,
            image_width,
            source=f"the calibration of '{sample.name}'",
        )
        changes["calibration"] = dataclasses.replace(
            calibration,
            cx=calibration.cx - left,
            cy=calibration.cy - top,
            width=width,
            height=height,
        )
    return dataclasses.replace(sample, **changes)


def random_crop(
    sample: StereoSample,
    height: int,
    width: int,
    generator: torch.Generator | None = None,
) -> StereoSample:
    """A ``height x width`` window at a uniformly random position (drawn from ``generator``)."""
    image_height, image_width = _check_size(sample, height, width)
    top = int(torch.randint(0, image_height - height + 1, (1,), generator=generator))
    left = int(torch.randint(0, image_width - width + 1, (1,), generator=generator))
    return crop(sample, top, left, height, width)


def center_crop(sample: StereoSample, height: int, width: int) -> StereoSample:
    """The centred ``height x width`` window (the extra pixel, if odd, goes to the bottom/right)."""
    image_height, image_width = _check_size(sample, height, width)
    return crop(sample, (image_height - height) // 2, (image_width - width) // 2, height, width)
