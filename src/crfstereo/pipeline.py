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

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import nn

from crfstereo.cost.classical import census_cost
from crfstereo.errors import InputError
from crfstereo.readout import parabola_subpixel, winner_take_all

__all__ = [
    "CostVolume",
    "StereoPipeline",
    "CensusCostStage",
    "WinnerTakeAll",
    "PIPELINES",
    "build_pipeline",
    "pipeline_names",
    "check_pair",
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
    """

    cost: torch.Tensor
    match_mask: torch.Tensor
    right_cost: torch.Tensor | None = None
    right_match_mask: torch.Tensor | None = None

    @property
    def max_disparity(self) -> int:
        return self.cost.shape[1]

    def with_cost(self, cost: torch.Tensor, right_cost: torch.Tensor | None = None) -> CostVolume:
        return replace(self, cost=cost, right_cost=right_cost)


def check_pair(left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> None:
    """Validate a batch of stereo pairs and the number of disparity labels.

    Raises:
        InputError: unless both are ``(B, 1|3, H, W)`` of one shape and ``0 < D < W``.
    """
    if left.dim() != 4 or left.shape[1] not in (1, 3):
        raise InputError(f"expected images of shape (B, 1 or 3, H, W), got {tuple(left.shape)}")
    if left.shape != right.shape:
        raise InputError(
            f"left and right images must have the same size, got {tuple(left.shape[-2:])} and "
            f"{tuple(right.shape[-2:])} (H, W); rectify and crop the pair to one size"
        )
    width = left.shape[-1]
    if not 0 < max_disparity < width:
        raise InputError(
            f"expected 0 < max-disparity < image width {width}, got {max_disparity}; pass the "
            "number of disparity labels to search (e.g. --max-disparity 128)"
        )


class CensusCostStage(nn.Module):
    """Census cost (``crfstereo.cost.classical``) as a pipeline cost stage."""

    def __init__(self, *, window: tuple[int, int] = (7, 9)) -> None:
        super().__init__()
        self.window = window

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> CostVolume:
        cost, match_mask = census_cost(left, right, max_disparity, window=self.window)
        return CostVolume(cost=cost, match_mask=match_mask)


class WinnerTakeAll(nn.Module):
    """Read-out: winner-take-all on the cost, optionally with parabola subpixel refinement."""

    def __init__(self, *, subpixel: bool = True) -> None:
        super().__init__()
        self.subpixel = subpixel

    def forward(self, volume: CostVolume, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        disparity = winner_take_all(volume.cost, volume.match_mask)
        if self.subpixel:
            disparity = parabola_subpixel(volume.cost, disparity, volume.match_mask)
        return disparity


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

    def cost_volume(
        self, left: torch.Tensor, right: torch.Tensor, max_disparity: int
    ) -> CostVolume:
        """The (regularised) cost volume the read-out sees."""
        check_pair(left, right, max_disparity)
        volume = self.cost(left, right, max_disparity)
        if self.regularizer is not None:
            volume = self.regularizer(volume, left, right)
        return volume

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> torch.Tensor:
        """``(B, 3, H, W)`` pair in ``[0, 1]`` -> ``(B, 1, H, W)`` left-referenced disparity."""
        volume = self.cost_volume(left, right, max_disparity)
        return self.readout(volume, left, right)


@dataclass(frozen=True)
class PipelineSpec:
    """A named builder: ``build(weights=..., preset=..., post=...)`` returns an ``nn.Module``
    whose ``forward(left, right, max_disparity)`` gives ``(B, 1, H, W)`` disparity (a
    :class:`StereoPipeline` for every pipeline built from a cost volume)."""

    build: Callable[..., nn.Module]
    summary: str


def _build_census(*, weights: str | None = None, preset: str | None = None, post: bool = True):
    del weights, preset, post  # a training-free cost without post-processing
    return StereoPipeline(cost=CensusCostStage(), readout=WinnerTakeAll(), name="census")


def _build_opencv_sgbm(*, weights: str | None = None, preset: str | None = None, post: bool = True):
    del weights, preset, post  # OpenCV's own cost, aggregation and filtering
    from crfstereo.opencv_sgbm import OpenCVSGBM

    return OpenCVSGBM()


PIPELINES: dict[str, PipelineSpec] = {
    "census": PipelineSpec(
        _build_census, "census cost + winner-take-all + subpixel (classical, no weights)"
    ),
    "opencv-sgbm": PipelineSpec(
        _build_opencv_sgbm, "OpenCV StereoSGBM, its own cost (classical baseline; dev extra)"
    ),
}


def pipeline_names() -> list[str]:
    return sorted(PIPELINES)


def build_pipeline(
    name: str, *, weights: str | None = None, preset: str | None = None, post: bool = True
) -> nn.Module:
    """Build a named pipeline (see :data:`PIPELINES`).

    Args:
        name: pipeline name, e.g. ``"wta"``, ``"crf"``, ``"sgm"``, ``"crf-sgm"``, ``"census"``.
        weights: MC-CNN weights name or ``.safetensors`` path (pipelines with an MC-CNN cost).
        preset: parameter set name for SGM and post-processing.
        post: MC-CNN post-processing on or off (pipelines without it ignore the flag).
    """
    if name not in PIPELINES:
        raise InputError(
            f"unknown pipeline {name!r}; valid pipelines: {', '.join(pipeline_names())}"
        )
    pipeline = PIPELINES[name].build(weights=weights, preset=preset, post=post)
    pipeline.eval()
    return pipeline
