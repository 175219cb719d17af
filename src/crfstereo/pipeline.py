"""Stereo pipelines composed from injected parts, and the named builders behind ``--pipeline``.

A :class:`StereoPipeline` is ``cost -> [regularizer] -> readout``:

- ``cost(left, right, max_disparity) -> CostVolume`` (a **cost**, lower is better, plus match
  masks; optionally the right-referenced volume for the left-right check);
- ``regularizer(volume, left, right) -> CostVolume`` (dense CRF, SGM, ...; optional);
- ``readout(volume, left, right) -> disparity (B, 1, H, W)`` (winner-take-all, subpixel,
  MC-CNN post-processing).

Any part can be swapped for a tiny one in a test. :func:`build_pipeline` builds the named
pipelines of the CLI; :data:`PIPELINES` lists them. Layouts: ``docs/conventions.md``.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

import torch
from torch import nn

from crfstereo.checks import SizeLimit, check_pair, minimum_image_size
from crfstereo.errors import InputError
from crfstereo.runtime.timing import stage
from crfstereo.stages import (
    CensusCostStage,
    CostVolume,
    CRFRegularizer,
    MCCNNCostStage,
    MCCNNPostProcessing,
    WinnerTakeAll,
    needs_crf_marginals,
    needs_crf_volumes,
)

__all__ = [
    "CostVolume",
    "StereoPipeline",
    "PIPELINES",
    "build_pipeline",
    "pipeline_names",
    "check_pair",
    "minimum_image_size",
    "SizeLimit",
]


class StereoPipeline(nn.Module):
    """``cost -> [regularizer] -> readout``; see the module docstring.

    Example:
        >>> pipeline = StereoPipeline(cost=CensusCostStage(), readout=WinnerTakeAll())
        >>> left = torch.rand(1, 3, 32, 48); right = left.roll(-3, dims=-1)
        >>> pipeline(left, right, max_disparity=8).shape
        torch.Size([1, 1, 32, 48])
    """

    def __init__(
        self,
        *,
        cost: nn.Module,
        readout: nn.Module,
        regularizer: nn.Module | None = None,
        name: str = "custom",
    ) -> None:
        super().__init__()
        self.cost = cost
        self.regularizer = regularizer
        self.readout = readout
        self.name = name

    def minimum_size(self, max_disparity: int) -> SizeLimit:
        """The smallest image this pipeline accepts beyond ``W > max_disparity`` (which
        :func:`check_pair` asks of every pipeline): its cost stage's ``minimum_size``, else
        1 x 1."""
        return minimum_image_size(self.cost, max_disparity)

    def cost_volume(
        self, left: torch.Tensor, right: torch.Tensor, max_disparity: int
    ) -> CostVolume:
        """The (regularised) cost volume the read-out sees."""
        check_pair(
            left, right, max_disparity, minimum=self.minimum_size(max_disparity), pipeline=self.name
        )
        with stage("cost"):
            volume = self.cost(left, right, max_disparity)
        if self.regularizer is not None:
            with stage(getattr(self.regularizer, "stage_name", "regularizer")):
                volume = self.regularizer(volume, left, right)
        return volume

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> torch.Tensor:
        """``(B, 3, H, W)`` pair in ``[0, 1]`` -> ``(B, 1, H, W)`` left-referenced disparity.

        Each part runs as a :func:`crfstereo.runtime.timing.stage` (``"cost"``, the regularizer's
        ``stage_name`` or ``"regularizer"``, ``"readout"``): ``crfstereo bench pipeline``
        reads the times.
        """
        volume = self.cost_volume(left, right, max_disparity)
        with stage("readout"):
            return self.readout(volume, left, right)


@dataclass(frozen=True)
class PipelineSpec:
    """A named builder: ``build(weights=..., preset=..., post=...)`` returns an ``nn.Module``
    whose ``forward(left, right, max_disparity)`` gives ``(B, 1, H, W)`` disparity (a
    :class:`StereoPipeline` for every pipeline built from a cost volume)."""

    build: Callable[..., nn.Module]
    summary: str
    # Whether the default build works here (its optional dependency or shipped weights exist).
    available: Callable[[], bool] = lambda: True


def _build_census(*, weights: str | None = None, preset: str | None = None, post: bool = True):
    del weights, preset, post  # a training-free cost without post-processing
    return StereoPipeline(cost=CensusCostStage(), readout=WinnerTakeAll(), name="census")


DEFAULT_WEIGHTS = "mccnn-fast-kitti2012"
# The MC-CNN + CRF file the crf pipelines use without --weights: the CRF trained here
# (docs/training.md). An MC-CNN name such as mccnn-fast-kitti2012 instead runs that network
# with the calibrated CRF settings below.
DEFAULT_CRF_WEIGHTS = "crf-trained-kitti"
# The calibrated CRF settings (written by `crfstereo calibrate`).
DEFAULT_CRF_CONFIG = "crf-default.json"


def _mccnn_cost(weights: str | None, *, both_views: bool = False) -> MCCNNCostStage:
    from crfstereo.cost import MCCNNCost, load_mccnn

    network = load_mccnn(weights or DEFAULT_WEIGHTS)
    return MCCNNCostStage(MCCNNCost(network, border_fix=True), both_views=both_views)


def load_crf_config(path: str | None = None):
    """The :class:`~crfstereo.crf.MeanFieldConfig` in ``path`` (JSON, as written by
    ``crfstereo calibrate``), else the packaged default, else the paper's values."""
    from crfstereo.crf import MeanFieldConfig

    if path is None:
        packaged = resources.files("crfstereo") / "weights" / DEFAULT_CRF_CONFIG
        if not packaged.is_file():
            return MeanFieldConfig()
        text = packaged.read_text()
    else:
        try:
            text = open(path).read()
        except OSError as error:
            raise InputError(f"cannot read CRF config '{path}': {error.strerror}") from error
    try:
        values = json.loads(text)
        values = values.get("config", values)
        return MeanFieldConfig(**values)
    except (json.JSONDecodeError, TypeError) as error:
        raise InputError(f"'{path}' is not a CRF config JSON ({error})") from error


class _LazyCRF(nn.Module):
    """A :class:`~crfstereo.crf.MeanFieldCRF` built for the label count of the first volume it
    sees (``--max-disparity`` is only known at run time)."""

    def __init__(self, config) -> None:
        super().__init__()
        self.config = config
        self.crfs = nn.ModuleDict()

    def forward(self, similarity, image, match_mask, **options):
        from crfstereo.crf import MeanFieldCRF

        key = str(similarity.shape[1])
        if key not in self.crfs:
            self.crfs[key] = MeanFieldCRF(self.config, num_labels=similarity.shape[1]).to(
                similarity.device
            )
        return self.crfs[key](similarity, image, match_mask, **options)

    def label_mask(self, match_mask):
        from crfstereo.crf.unmatched import output_label_mask

        return output_label_mask(self.config.unmatched, match_mask)


def _build_wta(*, weights: str | None = None, preset: str | None = None, post: bool = True):
    del preset, post  # raw cost: no SGM, no post-processing
    return StereoPipeline(
        cost=_mccnn_cost(weights), readout=WinnerTakeAll(subpixel=False), name="wta"
    )


class _TrainedCRF(nn.Module):
    """A trained CRF; a label count other than the trained one uses
    :meth:`~crfstereo.crf.MeanFieldCRF.with_num_labels` (Toeplitz compatibility only; a full
    matrix is a user error naming the trained count)."""

    def __init__(self, crf: nn.Module, source: str) -> None:
        super().__init__()
        self.crf = crf
        self.source = source
        self.resized = nn.ModuleDict()

    def forward(self, similarity, image, match_mask, **options):
        labels = similarity.shape[1]
        if labels == self.crf.num_labels:
            return self.crf(similarity, image, match_mask, **options)
        key = str(labels)
        if key not in self.resized:
            try:
                self.resized[key] = self.crf.with_num_labels(labels)
            except InputError as error:
                raise InputError(f"the CRF in '{self.source}': {error}") from error
        return self.resized[key](similarity, image, match_mask, **options)

    def label_mask(self, match_mask):
        return self.crf.label_mask(match_mask)


# The original program pairs each network with its own parameter column (DESIGN.md section 4).
PRESET_FOR_WEIGHTS = {
    "mccnn-fast-kitti2012": "kitti2012-fast",
    "mccnn-fast-middlebury": "middlebury-fast",
}
DEFAULT_PRESET = "kitti2015-fast"


def default_preset(weights: str | None) -> str:
    """The preset matching the ``weights``: a registry entry's ``preset`` (trained files record
    the preset of their MC-CNN, ``tools/ship_weights.py --preset``), else the original
    program's pairing above, else ``kitti2015-fast``."""
    from crfstereo.cost.weights import registry

    name = weights or DEFAULT_WEIGHTS
    return registry().get(name, {}).get("preset") or PRESET_FOR_WEIGHTS.get(name, DEFAULT_PRESET)


def _build_sgm(*, weights: str | None = None, preset: str | None = None, post: bool = True):
    readout = MCCNNPostProcessing(preset or default_preset(weights), post=post)
    return StereoPipeline(
        cost=_mccnn_cost(weights, both_views=readout.needs_right_view),
        readout=readout,
        name="sgm",
    )


def _crf_weights(weights: str | None) -> str | None:
    """``weights``, or :data:`DEFAULT_CRF_WEIGHTS` when none is given and it ships."""
    from crfstereo.cost.weights import list_weights

    if weights is None and DEFAULT_CRF_WEIGHTS in list_weights():
        return DEFAULT_CRF_WEIGHTS
    return weights


# The sub-pixel read-out of the crf pipelines without --subpixel (see crfstereo.readout and
# docs/crf.md "Sub-pixel read-outs"): "sgm-window" (k = 1), the lowest bad1 on the KITTI dev pairs
# with and without post-processing and lower than the former "parabola" on every dev set with
# post-processing. subpixel="parabola" gives the former crf pipeline, and for crf-sgm that
# parabola with post-processing, the integer WTA ("none") without.
DEFAULT_CRF_SUBPIXEL: dict[str, str | None] = {"crf": "sgm-window", "crf-sgm": "sgm-window"}
DEFAULT_SUBPIXEL_RADIUS = 1


def _crf_parts(
    weights: str | None,
    *,
    both_views: bool = False,
    output: str = "negative_log_q",
    subpixel: str | None = None,
):
    """``(cost stage, CRF regularizer)``: from an MC-CNN + CRF file written by
    ``crfstereo train`` (``weights`` names one), else the MC-CNN ``weights`` with the packaged
    calibrated CRF settings. The regulariser also passes on the matching cost and ``Q``
    where the sub-pixel read-out ``subpixel`` uses them (:func:`needs_crf_volumes`, ``Q`` only
    where :func:`needs_crf_marginals`)."""
    from crfstereo.cost.weights import resolve_weights
    from crfstereo.training.crf import is_stereo_crf_file, load_stereo_crf

    options = {"keep": needs_crf_volumes(subpixel), "marginals": needs_crf_marginals(subpixel)}
    path = None if weights is None else resolve_weights(weights)  # sha256 checked once
    if path is not None and is_stereo_crf_file(path):
        from crfstereo.cost import MCCNNCost

        model = load_stereo_crf(path)
        cost = MCCNNCostStage(MCCNNCost(model.network, border_fix=True), both_views=both_views)
        crf = _TrainedCRF(model.crf, str(weights))
        return cost, CRFRegularizer(crf, output=output, **options)
    crf = _LazyCRF(load_crf_config())
    cost = _mccnn_cost(weights, both_views=both_views)
    return cost, CRFRegularizer(crf, output=output, **options)


def _build_crf(
    *,
    weights: str | None = None,
    preset: str | None = None,
    post: bool = True,
    subpixel: str | None = None,
    subpixel_radius: int = DEFAULT_SUBPIXEL_RADIUS,
    sgm: bool = False,
):
    """The ``crf`` pipeline, or with ``sgm`` the ``crf-sgm`` one."""
    weights = _crf_weights(weights)
    subpixel = subpixel or DEFAULT_CRF_SUBPIXEL["crf-sgm" if sgm else "crf"]
    preset = preset or default_preset(weights)
    if sgm:
        readout = MCCNNPostProcessing(preset, post=post, subpixel=subpixel, radius=subpixel_radius)
        # -Q lies in MC-CNN's cost range, so the preset's SGM penalties keep their scale.
        cost, regularizer = _crf_parts(
            weights,
            both_views=readout.needs_right_view,
            output="negative_q",
            subpixel=subpixel,
        )
    elif not post:
        cost, regularizer = _crf_parts(weights, subpixel=subpixel)
        readout = WinnerTakeAll(subpixel=subpixel, radius=subpixel_radius, preset=preset)
    else:
        # MC-CNN's post-processing without SGM, on -log Q: left-right check and fills (KITTI
        # presets), the sub-pixel read-out, median, bilateral.
        readout = MCCNNPostProcessing(
            preset, post=True, sgm=False, subpixel=subpixel, radius=subpixel_radius
        )
        cost, regularizer = _crf_parts(
            weights, both_views=readout.needs_right_view, subpixel=subpixel
        )
    name = "crf-sgm" if sgm else "crf"
    return StereoPipeline(cost=cost, regularizer=regularizer, readout=readout, name=name)


def _build_opencv_sgbm(*, weights: str | None = None, preset: str | None = None, post: bool = True):
    del weights, preset, post  # OpenCV's own cost, aggregation and filtering
    from crfstereo.opencv_sgbm import OpenCVSGBM

    return OpenCVSGBM()


# The DispNetCorr1D weights the dispnet pipeline uses unless --weights names a file.
DEFAULT_DISPNET_WEIGHTS = "dispnet-corr1d.safetensors"


def _packaged(name: str):
    return resources.files("crfstereo") / "weights" / name


class DispNetStage(nn.Module):
    """DispNetCorr1D as a pipeline: ``forward(left, right, max_disparity)`` -> its disparity
    clipped to ``[0, max_disparity - 1]`` (the network has no label range of its own)."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network
        self.name = "dispnet"

    def minimum_size(self, max_disparity: int) -> SizeLimit:
        """No limit beyond ``W > max_disparity``: the network pads its input to a multiple of
        64 (its six stride-2 stages) itself."""
        return SizeLimit()

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> torch.Tensor:
        check_pair(
            left, right, max_disparity, minimum=self.minimum_size(max_disparity), pipeline=self.name
        )
        return self.network(left, right).clamp(0, max_disparity - 1)


def _build_dispnet(*, weights: str | None = None, preset: str | None = None, post: bool = True):
    del preset, post  # DispNetCorr1D has no MC-CNN post-processing
    from crfstereo.cost.weights import list_weights, resolve_weights
    from crfstereo.dispnet.train import load_dispnet

    if weights is None:
        packaged = _packaged(DEFAULT_DISPNET_WEIGHTS)
        if not packaged.is_file():
            raise InputError(
                "no trained DispNetCorr1D ships with this installation; train one with "
                "`crfstereo train-dispnet` and pass --weights PATH"
            )
        weights = str(packaged)
    elif weights in list_weights("dispnet"):
        weights = str(resolve_weights(weights))  # sha256 verified
    return DispNetStage(load_dispnet(weights))


def _opencv_available() -> bool:
    from importlib.util import find_spec

    return find_spec("cv2") is not None


PIPELINES: dict[str, PipelineSpec] = {
    "wta": PipelineSpec(_build_wta, "MC-CNN cost + winner-take-all on the raw volume"),
    "crf": PipelineSpec(
        _build_crf,
        "MC-CNN cost + dense CRF (mean field) + argmax refined on MC-CNN's SGM-aggregated cost "
        "within +-1 label; with post: MC-CNN's post-processing (no SGM) on -log Q",
    ),
    "sgm": PipelineSpec(
        _build_sgm, "MC-CNN cost + SGM + MC-CNN post-processing (--no-post: SGM + WTA only)"
    ),
    "crf-sgm": PipelineSpec(
        functools.partial(_build_crf, sgm=True),
        "MC-CNN cost + dense CRF + SGM on -Q + MC-CNN post-processing, refined on MC-CNN's "
        "SGM-aggregated cost within +-1 label",
    ),
    "census": PipelineSpec(
        _build_census, "census cost + winner-take-all + subpixel (classical, no weights)"
    ),
    "opencv-sgbm": PipelineSpec(
        _build_opencv_sgbm,
        "OpenCV StereoSGBM, its own cost (classical baseline; dev extra)",
        _opencv_available,
    ),
    "dispnet": PipelineSpec(
        _build_dispnet,
        "DispNetCorr1D (Mayer et al. 2016), end-to-end disparity regression",
        lambda: _packaged(DEFAULT_DISPNET_WEIGHTS).is_file(),
    ),
}


def pipeline_names() -> list[str]:
    return sorted(PIPELINES)


def available_pipelines() -> list[str]:
    """Pipelines whose default build works in this installation."""
    return [name for name in pipeline_names() if PIPELINES[name].available()]


# Pipelines that take a sub-pixel read-out (``build_pipeline(..., subpixel=...)``).
SUBPIXEL_PIPELINES = ("crf", "crf-sgm")


def build_pipeline(
    name: str,
    *,
    weights: str | None = None,
    preset: str | None = None,
    post: bool = True,
    subpixel: str | None = None,
    subpixel_radius: int | None = None,
) -> nn.Module:
    """Build a named pipeline (see :data:`PIPELINES`).

    Args:
        name: pipeline name, e.g. ``"wta"``, ``"crf"``, ``"sgm"``, ``"crf-sgm"``, ``"census"``.
        weights: MC-CNN weights name or ``.safetensors`` path (pipelines with an MC-CNN cost).
        preset: parameter set name for SGM and post-processing.
        post: MC-CNN post-processing on or off (pipelines without it ignore the flag).
        subpixel: the CRF pipelines' sub-pixel read-out, one of
            :data:`crfstereo.readout.SUBPIXEL_METHODS` (default :data:`DEFAULT_CRF_SUBPIXEL`);
            other pipelines refuse it.
        subpixel_radius: window half-width in labels of ``subpixel="expectation"``.
    """
    if name not in PIPELINES:
        raise InputError(
            f"unknown pipeline {name!r}; valid pipelines: {', '.join(pipeline_names())}"
        )
    options = {}
    if subpixel is not None or subpixel_radius is not None:
        if name not in SUBPIXEL_PIPELINES:
            raise InputError(
                f"pipeline {name!r} has no choice of sub-pixel read-out; --subpixel applies to "
                f"{', '.join(SUBPIXEL_PIPELINES)}"
            )
        from crfstereo.readout import SUBPIXEL_METHODS

        if subpixel is not None and subpixel not in SUBPIXEL_METHODS:
            raise InputError(
                f"unknown sub-pixel read-out {subpixel!r}; valid: {', '.join(SUBPIXEL_METHODS)}"
            )
        if subpixel_radius is not None and subpixel_radius < 0:
            raise InputError(f"expected a sub-pixel radius >= 0 labels, got {subpixel_radius}")
        options = {"subpixel": subpixel}
        if subpixel_radius is not None:
            options["subpixel_radius"] = subpixel_radius
    pipeline = PIPELINES[name].build(weights=weights, preset=preset, post=post, **options)
    pipeline.eval()
    return pipeline
