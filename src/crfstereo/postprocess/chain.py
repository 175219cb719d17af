"""MC-CNN's whole stereo method after the matching cost, in the original program's order.

cross construction -> CBCA x ``cbca_i1`` -> SGM -> CBCA x ``cbca_i2`` -> WTA in both views ->
left-right check -> occlusion fill -> mismatch fill (these three with ``left_right_check``
presets: KITTI) -> subpixel enhancement -> 5x5 median -> thresholded Gaussian.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from crfstereo.errors import InputError
from crfstereo.postprocess.cross import cross_arms, cross_based_cost_aggregation
from crfstereo.postprocess.fill import fill_mismatches, fill_occlusions
from crfstereo.postprocess.lr_check import left_right_check
from crfstereo.postprocess.presets import PostProcessingPreset, get_preset
from crfstereo.postprocess.smoothing import median_filter, thresholded_gaussian_filter
from crfstereo.postprocess.subpixel import subpixel_enhancement
from crfstereo.readout import winner_take_all
from crfstereo.runtime.timing import stage
from crfstereo.sgm import semi_global_matching

__all__ = ["MCCNNStereoResult", "mccnn_stereo_method"]


class MCCNNStereoResult(NamedTuple):
    """Outputs of :func:`mccnn_stereo_method`; maps are ``(B, 1, H, W)``, ``None`` if skipped.

    Attributes:
        disparity: the final left-referenced disparity (float).
        wta_left: integer WTA after SGM, left view (the original's ``left.png``).
        wta_right: integer WTA after SGM, right-referenced (``right.png``); ``None`` with
            ``post=False`` or without the left-right check.
        labels: left-right labels (0 match, 1 occlusion, 2 mismatch) or ``None``.
        filled: disparity after the occlusion and mismatch fills, or ``None``.
        subpixel: after subpixel enhancement, or ``None``.
        median: after the 5x5 median, or ``None``.
        cost_left: ``(B, D, H, W)`` the final left cost volume (after SGM and CBCA).
    """

    disparity: torch.Tensor
    wta_left: torch.Tensor
    wta_right: torch.Tensor | None
    labels: torch.Tensor | None
    filled: torch.Tensor | None
    subpixel: torch.Tensor | None
    median: torch.Tensor | None
    cost_left: torch.Tensor


def _regularize(
    cost: torch.Tensor,
    match_mask: torch.Tensor | None,
    left_grey: torch.Tensor,
    right_grey: torch.Tensor,
    preset: PostProcessingPreset,
    reference: str,
    arms: tuple[torch.Tensor, torch.Tensor] | None,
    num_threads: int | None,
    sgm: bool = True,
    engine: str = "auto",
) -> torch.Tensor:
    for _ in range(preset.cbca_iterations_before):
        assert arms is not None
        with stage("cbca"):
            cost = cross_based_cost_aggregation(cost, *arms, reference=reference)
    if not sgm:
        return cost
    with stage("sgm"):
        cost = semi_global_matching(
            cost,
            penalties=preset.sgm_penalties(),
            match_mask=match_mask,
            left_grey=left_grey,
            right_grey=right_grey,
            directions=4,
            reference=reference,
            num_threads=num_threads,
            engine=engine,
        )
    for _ in range(preset.cbca_iterations_after):
        assert arms is not None
        with stage("cbca"):
            cost = cross_based_cost_aggregation(cost, *arms, reference=reference)
    return cost


def mccnn_stereo_method(
    cost_left: torch.Tensor,
    cost_right: torch.Tensor | None,
    match_mask_left: torch.Tensor | None,
    match_mask_right: torch.Tensor | None,
    left_grey: torch.Tensor,
    right_grey: torch.Tensor,
    *,
    preset: PostProcessingPreset | str,
    post: bool = True,
    num_threads: int | None = None,
    sgm: bool = True,
    subpixel: Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]
    | None = None,
    engine: str = "auto",
) -> MCCNNStereoResult:
    """MC-CNN's regularisation and post-processing on given cost volumes.

    Args:
        cost_left: ``(B, D, H, W)`` left-referenced **cost** (MC-CNN: ``-dot``, border-fixed).
        cost_right: ``(B, D, H, W)`` right-referenced cost; needed only when the preset runs the
            left-right check and ``post`` is True (may be ``None`` otherwise).
        match_mask_left, match_mask_right: bool masks broadcastable to the volumes.
        left_grey, right_grey: ``(B, 1, H, W)`` MC-CNN-normalised grey images
            (:func:`crfstereo.cost.mccnn.normalize_grey`); SGM's penalties compare them.
        preset: a :class:`PostProcessingPreset` or its name (``"kitti2012-fast"``, ...).
        post: False -> SGM and WTA only (no CBCA, no check, fills, subpixel or filters); the
            disparity is then the integer WTA map.
        num_threads: CPU threads for SGM (``None``: :func:`crfstereo.runtime.num_threads`).
        sgm: False skips SGM (e.g. after a dense CRF: MC-CNN–CRF with post-processing), keeping
            every other stage.
        subpixel: ``(disparity, final cost, match mask) -> refined disparity`` replacing MC-CNN's
            parabola (:func:`subpixel_enhancement`) in the subpixel step, e.g. a read-out of a
            dense CRF's output (:func:`crfstereo.readout.refine_subpixel`); ``None``: the parabola.
        engine: ``"auto"``, ``"numba"`` or ``"torch"`` for SGM and every stage with a compiled
            kernel (WTA, left-right check, mismatch fill, median, thresholded Gaussian);
            ``"torch"`` runs the PyTorch reference of each (``docs/sgm.md``).

    Returns:
        :class:`MCCNNStereoResult`.
    """
    if isinstance(preset, str):
        preset = get_preset(preset)
    if cost_left.dim() != 4:
        raise InputError(f"expected cost_left (B, D, H, W), got {tuple(cost_left.shape)}")
    B, D, H, W = cost_left.shape
    needs_right = post and preset.left_right_check
    if needs_right and cost_right is None:
        raise InputError(
            f"expected cost_right for preset {preset.name!r} (its left-right check needs both "
            "views), got None; fix by computing MCCNNCost(...).both(left, right, D)"
        )
    uses_cbca = post and (preset.cbca_iterations_before or preset.cbca_iterations_after)
    arms = None
    if uses_cbca:
        with stage("cross"):
            arms = tuple(
                cross_arms(
                    g,
                    max_arm_length=preset.cbca_max_arm_length,
                    intensity_threshold=preset.cbca_intensity_threshold,
                )
                for g in (left_grey, right_grey)
            )
    run = preset if post else _without_cbca(preset)
    final_left = _regularize(
        cost_left, match_mask_left, left_grey, right_grey, run, "left", arms, num_threads, sgm,
        engine,
    )  # fmt: skip
    with stage("wta"):
        wta_left = winner_take_all(final_left, match_mask_left, engine=engine)
    if not post:
        return MCCNNStereoResult(wta_left, wta_left, None, None, None, None, None, final_left)
    disparity = wta_left
    wta_right = labels = filled = None
    if preset.left_right_check:
        assert cost_right is not None
        final_right = _regularize(
            cost_right,
            match_mask_right,
            left_grey,
            right_grey,
            preset,
            "right",
            arms,
            num_threads,
            sgm,
            engine,
        )
        with stage("wta"):
            wta_right = winner_take_all(final_right, match_mask_right, engine=engine)
        with stage("left_right_check"):
            labels = left_right_check(wta_left, wta_right, max_disparity=D, engine=engine)
        with stage("fill_occlusions"):
            disparity = fill_occlusions(disparity, labels)
        with stage("fill_mismatches"):
            disparity = fill_mismatches(disparity, labels, engine=engine)
        filled = disparity
    refine = subpixel_enhancement if subpixel is None else subpixel
    with stage("subpixel"):
        subpixel = refine(disparity, final_left, match_mask_left)
    with stage("median"):
        median = median_filter(subpixel, kernel_size=5, engine=engine)
    with stage("thresholded_gaussian"):
        final = thresholded_gaussian_filter(
            median, sigma=preset.blur_sigma, threshold=preset.blur_t, engine=engine
        )
    return MCCNNStereoResult(
        final, wta_left, wta_right, labels, filled, subpixel, median, final_left
    )


def _without_cbca(preset: PostProcessingPreset) -> PostProcessingPreset:
    from dataclasses import replace

    return replace(preset, cbca_iterations_before=0, cbca_iterations_after=0)
