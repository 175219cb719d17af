"""Library entry points behind ``crfstereo predict`` and ``crfstereo demo``.

Images go in as files or arrays; a left-referenced disparity map (``docs/conventions.md``) comes
out. The CLI only parses arguments and calls these functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from crfstereo.errors import InputError
from crfstereo.pipeline import StereoPipeline, build_pipeline, check_pair

__all__ = ["predict_disparity", "predict_files", "PredictConfig", "array_to_batch"]


@dataclass(frozen=True)
class PredictConfig:
    """What ``crfstereo predict`` runs.

    Attributes:
        pipeline: pipeline name (``crfstereo.pipeline.PIPELINES``).
        max_disparity: number of disparity labels ``D`` (disparities ``0 … D-1``).
        weights: MC-CNN weights name or path; ``None`` = the pipeline's default.
        preset: SGM / post-processing parameter set; ``None`` = the pipeline's default.
        post: MC-CNN post-processing on (default) or off.
        device: ``"cpu"``, ``"cuda"``, ... ; ``None`` = CUDA when available, else CPU.
    """

    pipeline: str = "sgm"
    max_disparity: int = 128
    weights: str | None = None
    preset: str | None = None
    post: bool = True
    device: str | None = None


def array_to_batch(image: np.ndarray) -> torch.Tensor:
    """``(H, W)``, ``(H, W, 1)`` or ``(H, W, 3)`` array (uint8, uint16 or float in ``[0, 1]``)
    -> ``(1, 3, H, W)`` float32 tensor in ``[0, 1]``."""
    array = np.asarray(image)
    if array.dtype == np.uint8:
        array = array.astype(np.float32) / 255.0
    elif array.dtype == np.uint16:
        array = array.astype(np.float32) / 65535.0
    else:
        array = array.astype(np.float32)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4):
        raise InputError(f"expected an image array (H, W[, 1|3|4]), got shape {image.shape}")
    array = array[..., :3]
    if array.shape[2] == 1:
        array = np.repeat(array, 3, axis=2)
    return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))[None]


def _device(name: str | None) -> torch.device:
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@torch.inference_mode()
def predict_disparity(
    pipeline: StereoPipeline,
    left: torch.Tensor,
    right: torch.Tensor,
    max_disparity: int,
    *,
    device: str | None = None,
) -> torch.Tensor:
    """Run ``pipeline`` on a batch and return ``(B, 1, H, W)`` disparity on the CPU.

    Raises:
        InputError: bad shapes or ``max_disparity`` (see :func:`crfstereo.pipeline.check_pair`),
            or a pipeline that produced non-finite disparities.
    """
    check_pair(left, right, max_disparity)
    target = _device(device)
    pipeline = pipeline.to(target)
    disparity = pipeline(left.to(target), right.to(target), max_disparity).float().cpu()
    if not torch.isfinite(disparity).all():
        # A pipeline bug, not a user error: refuse to write a NaN map silently.
        raise RuntimeError(f"pipeline {pipeline.name!r} produced non-finite disparities")
    return disparity


def predict_files(
    left_path: str | Path,
    right_path: str | Path,
    output_path: str | Path,
    *,
    config: PredictConfig,
    color_path: str | Path | None = None,
) -> np.ndarray:
    """Read a pair, run the configured pipeline, write the disparity (and a colour PNG).

    Returns:
        The ``(H, W)`` float32 disparity that was written.
    """
    from crfstereo.io import read_image, write_disparity

    output_path = Path(output_path)
    if output_path.suffix.lower() not in (".pfm", ".png"):
        raise InputError(f"expected an output path ending in .pfm or .png, got '{output_path}'")
    # Build first: an unknown pipeline or weights name fails before any file is read.
    pipeline = build_pipeline(
        config.pipeline, weights=config.weights, preset=config.preset, post=config.post
    )
    left = array_to_batch(read_image(left_path))
    right = array_to_batch(read_image(right_path))
    if left.shape != right.shape:
        raise InputError(
            f"left '{left_path}' is {tuple(left.shape[-2:])} (H, W) but right '{right_path}' is "
            f"{tuple(right.shape[-2:])}; a rectified pair has one size"
        )
    disparity = predict_disparity(
        pipeline, left, right, config.max_disparity, device=config.device
    )[0, 0].numpy()
    output_path.parent.mkdir(parents=True, exist_ok=True)
    write_disparity(output_path, disparity)
    if color_path is not None:
        from crfstereo.visualize import colorize_disparity, save_png

        save_png(color_path, colorize_disparity(disparity, max_disparity=config.max_disparity))
    return disparity
