"""Pipeline stages: thin modules adapting each operator to the ``cost -> regularizer -> readout``
protocol of :class:`crfstereo.pipeline.StereoPipeline`.

- cost stages: ``forward(left, right, max_disparity) -> CostVolume``;
- regularizers: ``forward(volume, left, right) -> CostVolume``;
- read-outs: ``forward(volume, left, right) -> disparity (B, 1, H, W)``.

Every :class:`CostVolume` holds a **cost** (lower is better); see ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from crfstereo.cost.classical import census_cost
from crfstereo.crf.mean_field import cost_from_logits
from crfstereo.postprocess.subpixel import subpixel_enhancement
from crfstereo.readout import SUBPIXEL_METHODS, refine_subpixel, winner_take_all
from crfstereo.runtime.timing import stage

# The preset whose SGM penalties WinnerTakeAll's "sgm-window" read-out uses by default.
DEFAULT_SGM_PRESET = "kitti2015-fast"

__all__ = [
    "CostVolume",
    "CensusCostStage",
    "MCCNNCostStage",
    "CRFRegularizer",
    "WinnerTakeAll",
    "MCCNNPostProcessing",
]


@dataclass(frozen=True)
class CostVolume:
    """A left-referenced **cost** volume (lower is better) with its match mask.

    Attributes:
        cost: ``(B, D, H, W)``.
        match_mask: bool, broadcastable to ``cost``; True where ``x - d >= 0``.
        right_cost: the right-referenced volume ``(B, D, H, W)`` when a stage needs it (the
            left-right check), else ``None``.
        right_match_mask: its mask (True where ``x + d <= W - 1``).
        data_cost: the left matching **cost** before a regulariser changed ``cost`` (kept by
            :class:`CRFRegularizer` when a sub-pixel read-out needs it), else ``None``.
        marginals: the dense CRF's left marginals ``Q`` ``(B, D, H, W)`` (a score, higher is
            better) when a read-out needs them, else ``None``.
    """

    cost: torch.Tensor
    match_mask: torch.Tensor
    right_cost: torch.Tensor | None = None
    right_match_mask: torch.Tensor | None = None
    data_cost: torch.Tensor | None = None
    marginals: torch.Tensor | None = None

    @property
    def max_disparity(self) -> int:
        return self.cost.shape[1]

    def with_cost(self, cost: torch.Tensor, right_cost: torch.Tensor | None = None) -> CostVolume:
        return replace(self, cost=cost, right_cost=right_cost)


class CensusCostStage(nn.Module):
    """Census cost (``crfstereo.cost.classical``) as a pipeline cost stage."""

    def __init__(self, *, window: tuple[int, int] = (7, 9)) -> None:
        super().__init__()
        self.window = window

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> CostVolume:
        cost, match_mask = census_cost(left, right, max_disparity, window=self.window)
        return CostVolume(cost=cost, match_mask=match_mask)


class MCCNNCostStage(nn.Module):
    """MC-CNN cost ``-<P_L(p), P_R(p - d)>`` with the original border fix.

    Args:
        cost: a :class:`crfstereo.cost.MCCNNCost`.
        both_views: also compute the right-referenced volume (for the left-right check), from
            the same descriptor pass.
        engine: for both views, ``"auto"``, ``"numba"`` (one compiled pass for both volumes)
            or ``"torch"`` (:meth:`crfstereo.cost.MCCNNCost.both_costs`).
    """

    def __init__(self, cost: nn.Module, *, both_views: bool = False, engine: str = "auto") -> None:
        super().__init__()
        self.matching_cost = cost
        self.both_views = both_views
        self.engine = engine

    def minimum_size(self, max_disparity: int):
        """The smallest image: with the border fix, ``W > n`` (``n`` = half the patch, the
        columns the fix rewrites from column ``W-1-n``); without it any size."""
        from crfstereo.checks import SizeLimit

        config = getattr(self.matching_cost.network, "config", None)
        if not getattr(self.matching_cost, "border_fix", False) or config is None:
            return SizeLimit()
        patch, columns = config.patch_size, config.border_columns
        return SizeLimit(
            1,
            columns + 1,
            f"the MC-CNN cost's {patch}x{patch} patch: its border fix rewrites the last {columns} "
            f"columns from the one before them, so W >= {columns + 1}",
        )

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> CostVolume:
        if not self.both_views:
            result = self.matching_cost(left, right, max_disparity)
            return CostVolume(cost=result.cost, match_mask=result.match_mask)
        cost, right_cost, mask, right_mask = self.matching_cost.both_costs(
            left, right, max_disparity, engine=self.engine
        )
        return CostVolume(
            cost=cost, match_mask=mask, right_cost=right_cost, right_match_mask=right_mask
        )


class CRFRegularizer(nn.Module):
    """Dense CRF on the cost: similarity ``-cost`` -> marginals ``Q`` -> cost ``-log Q``.

    The next stage sees either ``-log Q`` (``output="negative_log_q"``, clamped at
    ``-log 1e-30`` so it stays finite) or ``-Q`` (``output="negative_q"``, in ``[-1, 0]``, the
    range of MC-CNN's own cost, so SGM's penalties keep their meaning). Both have the CRF's argmax
    as their argmin. The right-referenced volume, when present, is regularised with the right
    image as the appearance guide.

    Args:
        crf: a :class:`crfstereo.crf.MeanFieldCRF` (its ``num_labels`` must match the volume),
            called as ``crf(cost, image, match_mask, from_cost=True, lattice_buffers=...)``:
            the similarity ``-cost`` without a negated volume, the appearance lattice's
            buffers as :func:`crfstereo.runtime.lattice_buffers` says (default ``"auto"``:
            float16 in inference on the CPU), and with ``crf.label_mask(match_mask)`` giving
            the labels its output ranges over (the volume's masks for the next stages: every
            label with the CRF's ``unmatched="mean"``).
        output: ``"negative_log_q"`` or ``"negative_q"``.
        keep: also return the left matching cost as the CRF read it (``data_cost``: filled by
            :func:`crfstereo.crf.fill_unmatched` where the CRF keeps every label) and the
            marginals ``Q`` (``marginals``) in the :class:`CostVolume`, for a sub-pixel read-out
            that uses them (``"cost-parabola"``, ``"sgm-window"``, ``"expectation"``,
            ``"q-parabola"``).
        marginals: with ``keep``, whether ``Q`` is computed and passed on (default: ``keep``);
            False where the read-out uses the matching cost only (:func:`needs_crf_marginals`),
            one volume fewer.
    """

    OUTPUTS = ("negative_log_q", "negative_q")
    #: The name :class:`~crfstereo.pipeline.StereoPipeline` times this stage under.
    stage_name = "crf"

    def __init__(
        self,
        crf: nn.Module,
        *,
        output: str = "negative_log_q",
        keep: bool = False,
        marginals: bool | None = None,
    ):
        super().__init__()
        if output not in self.OUTPUTS:
            raise ValueError(f"expected output in {self.OUTPUTS}, got {output!r}")
        self.crf = crf
        self.output = output
        self.keep = keep
        self.marginals = keep if marginals is None else keep and marginals

    def _unary(self, cost: torch.Tensor, mask: torch.Tensor | None):
        """``(cost as the CRF reads it, mask to pass it)``: for a CRF that keeps every label
        (``unmatched="mean"``, :meth:`~crfstereo.crf.MeanFieldCRF.label_mask`) the cost is
        filled here, once, and passed without a mask, so the CRF does not fill it again."""
        if mask is None or self.crf.label_mask(mask) is mask:
            return cost, mask
        from crfstereo.crf.unmatched import fill_unmatched

        return fill_unmatched(cost, mask), None

    def _regularize(
        self, cost: torch.Tensor, image: torch.Tensor, mask: torch.Tensor | None, marginals: bool
    ):
        from crfstereo.runtime import lattice_buffers

        # the similarity -cost
        result = self.crf(cost, image, mask, from_cost=True, lattice_buffers=lattice_buffers())
        with stage("output"):  # 69 ≈ -log(1e-30); one fused pass on the CPU
            return cost_from_logits(
                result.logits, output=self.output, clamp=69.0, marginals=marginals
            )

    def forward(self, volume: CostVolume, left: torch.Tensor, right: torch.Tensor) -> CostVolume:
        data_cost, mask = self._unary(volume.cost, volume.match_mask)
        cost, q = self._regularize(data_cost, left, mask, self.marginals)
        right_cost = None
        if volume.right_cost is not None:
            right_unary, right_mask = self._unary(volume.right_cost, volume.right_match_mask)
            right_cost, _ = self._regularize(right_unary, right, right_mask, False)
        # with the CRF's unmatched="mean" its output ranges over every label
        masks = {
            "match_mask": self.crf.label_mask(volume.match_mask),
            "right_match_mask": self.crf.label_mask(volume.right_match_mask),
        }
        if not self.keep:
            return replace(volume.with_cost(cost, right_cost), **masks)
        return replace(
            volume, cost=cost, right_cost=right_cost, data_cost=data_cost, marginals=q, **masks
        )


def _check_subpixel(method: str | None) -> None:
    if method is not None and method not in SUBPIXEL_METHODS:
        raise ValueError(
            f"unknown sub-pixel method {method!r}; valid methods: {', '.join(SUBPIXEL_METHODS)}"
        )


def needs_crf_volumes(method: str | None) -> bool:
    """Whether the read-out ``method`` needs :class:`CostVolume`'s ``data_cost``/``marginals``."""
    return method in ("cost-parabola", "expectation", "q-parabola", "sgm-window")


def needs_crf_marginals(method: str | None) -> bool:
    """Whether the read-out ``method`` needs :class:`CostVolume`'s ``marginals`` ``Q``."""
    return method in ("expectation", "q-parabola")


def sgm_data_cost(volume: CostVolume, left: torch.Tensor, right: torch.Tensor, preset):
    """MC-CNN's SGM (four passes, the ``preset``'s penalties) on the left matching cost kept
    before the CRF (``volume.data_cost``): the ``"sgm-window"`` read-out's volume."""
    from crfstereo.cost.mccnn import normalize_grey
    from crfstereo.postprocess.presets import get_preset
    from crfstereo.sgm import semi_global_matching

    if volume.data_cost is None:
        raise ValueError("the 'sgm-window' read-out needs CRFRegularizer(keep=True) before it")
    preset = get_preset(preset) if isinstance(preset, str) else preset
    with stage("sgm"):  # crfstereo bench pipeline reports it as SGM time
        return semi_global_matching(
            volume.data_cost,
            penalties=preset.sgm_penalties(),
            match_mask=volume.match_mask,
            left_grey=normalize_grey(left),
            right_grey=normalize_grey(right),
            directions=4,
            reference="left",
        )


class WinnerTakeAll(nn.Module):
    """Read-out: winner-take-all on the cost, optionally with sub-pixel refinement.

    Args:
        subpixel: True (MC-CNN's parabola on the cost), False (integers), or a method of
            :data:`crfstereo.readout.SUBPIXEL_METHODS` (those reading a CRF's volumes need a
            :class:`CRFRegularizer` with ``keep=True`` before this stage).
        radius: window half-width in labels of the ``"expectation"`` and ``"sgm-window"``
            methods.
        preset: post-processing preset (or name) whose SGM penalties ``"sgm-window"`` uses.
    """

    def __init__(
        self, *, subpixel: bool | str = True, radius: int = 1, preset=DEFAULT_SGM_PRESET
    ) -> None:
        super().__init__()
        if not isinstance(subpixel, bool):
            _check_subpixel(subpixel)
        self.subpixel = subpixel
        self.radius = radius
        self.preset = preset

    def forward(self, volume: CostVolume, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        disparity = winner_take_all(volume.cost, volume.match_mask)
        if self.subpixel is True:
            return subpixel_enhancement(disparity, volume.cost, volume.match_mask)
        if self.subpixel is False:
            return disparity
        aggregated = None
        if self.subpixel == "sgm-window":
            aggregated = sgm_data_cost(volume, left, right, self.preset)
        return _refine(disparity, self.subpixel, volume, volume.cost, self.radius, aggregated)


def _refine(
    disparity, method: str, volume: CostVolume, cost, radius: int, aggregated=None
) -> torch.Tensor:
    return refine_subpixel(
        disparity,
        method,
        cost=cost,
        match_mask=volume.match_mask,
        data_cost=volume.data_cost,
        marginals=volume.marginals,
        aggregated_cost=aggregated,
        radius=radius,
    )


class MCCNNPostProcessing(nn.Module):
    """Read-out: MC-CNN's SGM and post-processing chain (:mod:`crfstereo.postprocess.chain`).

    Runs cross construction -> CBCA -> SGM -> CBCA -> WTA in both views -> left-right check ->
    fills -> subpixel -> median -> thresholded Gaussian, as the preset says; with ``post=False``
    only SGM and the integer WTA. SGM's penalties compare MC-CNN's normalised grey images.

    Args:
        preset: a :class:`crfstereo.postprocess.PostProcessingPreset` or its name.
        post: MC-CNN's post-processing on or off.
        sgm: run SGM (False: the post-processing alone, e.g. after the dense CRF).
        subpixel: ``None`` (MC-CNN's parabola with post-processing, integers without), or a
            method of :data:`crfstereo.readout.SUBPIXEL_METHODS` for the subpixel step (with
            ``post=False``: applied to the WTA map).
        radius: window half-width in labels of the ``"expectation"`` and ``"sgm-window"`` methods.
        engine: ``"auto"``, ``"numba"`` or ``"torch"`` for SGM and the compiled post-processing
            stages (:func:`crfstereo.postprocess.mccnn_stereo_method`).
    """

    def __init__(
        self,
        preset,
        *,
        post: bool = True,
        sgm: bool = True,
        subpixel: str | None = None,
        radius: int = 1,
        engine: str = "auto",
    ) -> None:
        super().__init__()
        from crfstereo.postprocess.presets import get_preset

        _check_subpixel(subpixel)
        self.preset = get_preset(preset) if isinstance(preset, str) else preset
        self.post = post
        self.sgm = sgm
        self.subpixel = subpixel
        self.radius = radius
        self.engine = engine

    @property
    def needs_right_view(self) -> bool:
        return self.post and self.preset.left_right_check

    def forward(self, volume: CostVolume, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        from crfstereo.cost.mccnn import normalize_grey
        from crfstereo.postprocess.chain import mccnn_stereo_method

        refine = None
        if self.subpixel is not None:
            aggregated = None
            if self.subpixel == "sgm-window":
                aggregated = sgm_data_cost(volume, left, right, self.preset)

            def refine(disparity, cost, match_mask):
                return _refine(disparity, self.subpixel, volume, cost, self.radius, aggregated)

        result = mccnn_stereo_method(
            volume.cost,
            volume.right_cost,
            volume.match_mask,
            volume.right_match_mask,
            normalize_grey(left),
            normalize_grey(right),
            preset=self.preset,
            post=self.post,
            sgm=self.sgm,
            subpixel=refine,
            engine=self.engine,
        )
        if not self.post and refine is not None:
            return refine(result.disparity, result.cost_left, volume.match_mask)
        return result.disparity
