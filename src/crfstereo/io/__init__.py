"""File I/O: PFM, KITTI / Middlebury disparity maps and images, as pure functions.

See ``docs/conventions.md`` for the layouts these functions return.
"""

from crfstereo.io.disparity import (
    WRITE_SUFFIXES,
    read_disparity,
    read_kitti_disparity,
    read_middlebury_disparity,
    write_disparity,
    write_kitti_disparity,
)
from crfstereo.io.image import image_to_tensor, read_image
from crfstereo.io.pfm import read_pfm, write_pfm

__all__ = [
    "WRITE_SUFFIXES",
    "image_to_tensor",
    "read_disparity",
    "read_image",
    "read_kitti_disparity",
    "read_middlebury_disparity",
    "read_pfm",
    "write_disparity",
    "write_kitti_disparity",
    "write_pfm",
]
