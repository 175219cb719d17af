"""The one record every dataset reader returns, and a collate function for batches.

See ``docs/conventions.md`` for layouts and the disparity sign.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from crfstereo.io.calibration import StereoCalibration

__all__ = ["StereoSample", "collate_samples"]


@dataclass(frozen=True)
class StereoSample:
    """A rectified stereo pair with optional left-referenced ground truth.

    Attributes:
        left: ``(3, H, W)`` float32 in ``[0, 1]`` (grey images are repeated to 3 channels).
        right: ``(3, H, W)`` float32 in ``[0, 1]``.
        disparity: ``(1, H, W)`` float32 pixels, ``x_right = x_left - d``; 0 where invalid, or
            ``None`` when the pair has no ground truth.
        valid_mask: ``(1, H, W)`` bool, True where ``disparity`` is known; ``None`` without GT.
        nonoccluded_mask: ``(1, H, W)`` bool, True where the pixel is valid and visible in the
            right view, when the dataset provides it; else ``None``.
        left_right_mask: ``(1, H, W)`` bool, True where an *estimated* disparity of the pair
            passes the left-right check (no ground truth needed: the mask a self-supervised
            photometric loss uses), when the reader is asked for it (``crfstereo
            pseudo-label --lr-mask-tolerance``, read back by the ``folder`` reader's
            ``left_right_mask_dir``); else ``None``.
        name: a stable identifier, e.g. ``"kitti2015/000000_10"``.
        max_disparity: the number of disparity labels the dataset prescribes for this pair
            (Middlebury ``calib.txt`` ``ndisp``), or ``None`` when it prescribes none.
        calibration: the rectified pair's focal length, baseline, principal point and
            ``doffs`` (:class:`crfstereo.io.StereoCalibration`, for depth and point clouds),
            when the dataset ships it (Middlebury 2014, ETH3D, KITTI with its calibration
            folder); else ``None``.
    """

    left: torch.Tensor
    right: torch.Tensor
    disparity: torch.Tensor | None
    valid_mask: torch.Tensor | None
    name: str
    nonoccluded_mask: torch.Tensor | None = None
    max_disparity: int | None = None
    calibration: StereoCalibration | None = None
    left_right_mask: torch.Tensor | None = None

    def __post_init__(self) -> None:
        # Internal invariant: readers build records, users do not; shapes must agree.
        _, height, width = self.left.shape
        assert self.right.shape[-2:] == (height, width), (self.left.shape, self.right.shape)
        if self.disparity is not None:
            assert self.disparity.shape == (1, height, width), self.disparity.shape
            assert self.valid_mask is not None and self.valid_mask.shape == (1, height, width)
        if self.left_right_mask is not None:
            assert self.left_right_mask.shape == (1, height, width), self.left_right_mask.shape

    @property
    def has_ground_truth(self) -> bool:
        return self.disparity is not None


# Fields that are not tensors: batched as one list entry per sample.
_LIST_FIELDS = ("name", "max_disparity", "calibration")


def collate_samples(samples: list[StereoSample]) -> dict[str, object]:
    """Stack samples of one size into a batch dict with the same field names.

    Tensor fields become ``(B, ...)`` tensors (or ``None`` if any sample lacks them); ``name``,
    ``max_disparity`` and ``calibration`` become lists. Use as
    ``DataLoader(..., collate_fn=collate_samples)``.
    """
    batch: dict[str, object] = {}
    for field in fields(StereoSample):
        values = [getattr(sample, field.name) for sample in samples]
        if field.name in _LIST_FIELDS:
            batch[field.name] = values
        elif any(value is None for value in values):
            batch[field.name] = None
        else:
            shapes = {tuple(value.shape) for value in values}
            if len(shapes) != 1:
                raise ValueError(
                    f"cannot batch samples of different sizes {sorted(shapes)} into one tensor; "
                    "crop them to one size first (e.g. crfstereo.data.random_crop) or use batch "
                    "size 1"
                )
            batch[field.name] = torch.stack(values)
    return batch
