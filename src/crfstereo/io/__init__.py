"""File I/O: PFM, KITTI / Middlebury disparity maps, images, stereo calibrations, depth maps
and point clouds, as pure functions.

See ``docs/conventions.md`` for the layouts these functions return.
"""

from crfstereo.io.calibration import (
    StereoCalibration,
    check_calibration,
    read_calibration_file,
    read_kitti_calibration,
    read_middlebury_calibration,
)
from crfstereo.io.depth import DEPTH_SUFFIXES, read_depth, write_depth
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
from crfstereo.io.point_cloud import read_ply, write_ply

__all__ = [
    "DEPTH_SUFFIXES",
    "StereoCalibration",
    "WRITE_SUFFIXES",
    "check_calibration",
    "image_to_tensor",
    "read_calibration_file",
    "read_depth",
    "read_disparity",
    "read_image",
    "read_kitti_calibration",
    "read_kitti_disparity",
    "read_middlebury_calibration",
    "read_middlebury_disparity",
    "read_pfm",
    "read_ply",
    "write_depth",
    "write_disparity",
    "write_kitti_disparity",
    "write_pfm",
    "write_ply",
]
