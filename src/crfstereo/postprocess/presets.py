"""MC-CNN fast post-processing presets (DESIGN.md section 4; the original program's values)."""

from __future__ import annotations

from dataclasses import dataclass

from crfstereo.errors import InputError
from crfstereo.sgm import MCCNNPenalties

__all__ = ["PostProcessingPreset", "PRESETS", "get_preset", "preset_names"]


@dataclass(frozen=True)
class PostProcessingPreset:
    """One column of MC-CNN's hyper-parameter table.

    Attributes:
        name: preset name.
        cbca_iterations_before / cbca_iterations_after: ``cbca_i1`` / ``cbca_i2``.
        cbca_max_arm_length / cbca_intensity_threshold: ``L1`` / ``tau1`` of the crosses.
        p1: ``pi1``. p2: ``pi2`` as the SGM kernel uses it (the program prints ``pi1 * pi2``).
        q1, q2: ``sgm_q1``, ``sgm_q2``. v: ``alpha1``. d_threshold: ``tau_so``.
        blur_sigma, blur_t: the thresholded Gaussian's width and threshold.
        left_right_check: run the left-right check and both fills (KITTI only in the original).
        max_disparity: default number of labels (``None``: per image, e.g. Middlebury ndisp).
    """

    name: str
    cbca_iterations_before: int
    cbca_iterations_after: int
    cbca_max_arm_length: int
    cbca_intensity_threshold: float
    p1: float
    p2: float
    q1: float
    q2: float
    v: float
    d_threshold: float
    blur_sigma: float
    blur_t: float
    left_right_check: bool
    max_disparity: int | None

    def sgm_penalties(self) -> MCCNNPenalties:
        """The SGM penalties of this preset."""
        return MCCNNPenalties(
            p1=self.p1, p2=self.p2, q1=self.q1, q2=self.q2, v=self.v, d_threshold=self.d_threshold
        )


PRESETS: dict[str, PostProcessingPreset] = {
    "kitti2015-fast": PostProcessingPreset(
        "kitti2015-fast", 0, 0, 0, 0.0, 2.3, 18.38, 3, 2, 1.25, 0.08, 4.64, 5, True, 228
    ),
    "kitti2012-fast": PostProcessingPreset(
        "kitti2012-fast", 0, 0, 0, 0.0, 4, 55.72, 3, 2.5, 1.5, 0.02, 7.74, 5, True, 228
    ),
    "middlebury-fast": PostProcessingPreset(
        "middlebury-fast", 0, 0, 0, 0.0, 2.3, 24.3, 4, 2, 1.5, 0.08, 6, 2, False, None
    ),
}


def preset_names() -> list[str]:
    """Valid preset names."""
    return sorted(PRESETS)


def get_preset(name: str) -> PostProcessingPreset:
    """The preset called ``name``; an unknown name lists the valid ones."""
    if name not in PRESETS:
        raise InputError(
            f"expected a post-processing preset in {preset_names()}, got {name!r}; fix the "
            "--preset option"
        )
    return PRESETS[name]
