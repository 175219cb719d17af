"""MC-CNN's post-processing stages (one pure function each), presets and the whole chain.

See ``docs/sgm.md`` for the rules and the measured agreement with the original program.
"""

from crfstereo.postprocess.chain import (
    MCCNNStereoResult,
    mccnn_stereo_method,
)
from crfstereo.postprocess.cross import cross_arms, cross_based_cost_aggregation
from crfstereo.postprocess.fill import MISMATCH_DIRECTIONS, fill_mismatches, fill_occlusions
from crfstereo.postprocess.lr_check import MATCH, MISMATCH, OCCLUSION, left_right_check
from crfstereo.postprocess.presets import (
    PRESETS,
    PostProcessingPreset,
    get_preset,
    preset_names,
)
from crfstereo.postprocess.smoothing import (
    gaussian_window,
    median_filter,
    thresholded_gaussian_filter,
)
from crfstereo.postprocess.subpixel import subpixel_enhancement

__all__ = [
    "MATCH",
    "OCCLUSION",
    "MISMATCH",
    "MISMATCH_DIRECTIONS",
    "PRESETS",
    "PostProcessingPreset",
    "get_preset",
    "preset_names",
    "cross_arms",
    "cross_based_cost_aggregation",
    "left_right_check",
    "fill_occlusions",
    "fill_mismatches",
    "subpixel_enhancement",
    "median_filter",
    "thresholded_gaussian_filter",
    "gaussian_window",
    "MCCNNStereoResult",
    "mccnn_stereo_method",
]
