"""Pseudo-labels: confident disparities of real pairs without ground truth, as training data.

A pair goes through MC-CNN's cost (and, for ``"crf-sgm"``, the dense CRF's ``-Q``), MC-CNN's
four-direction SGM in **both** views, winner-take-all and the parabola sub-pixel step; a left
pixel keeps its disparity only where three confidence measures agree (:class:`PseudoLabelConfig`,
thresholds chosen from the precision/density curves of every dev pair with ground truth,
``docs/training.md`` "Pseudo-labels"):

- **left-right check**: ``|d_L(x) - d_R(x - d_L(x))| <= lr_tolerance`` on the sub-pixel maps of
  both views;
- **cost margin**: the SGM-aggregated cost's second-best minimum at least two labels from the
  best, minus the best, is ``>= min_margin`` (an unambiguous minimum);
- **local agreement**: ``|d_L - median_5x5(d_L)| <= max_median_deviation`` (away from
  discontinuities and speckle).

:func:`pseudo_label_dataset` writes ``OUT/disparity/NAME.png`` (KITTI's 16-bit encoding,
``value / 256``, 0 = no label; ``NAME`` is the sample name with ``/`` as ``_``) and links (or
copies) of both views as ``OUT/left/NAME.EXT`` and ``OUT/right/NAME.EXT``, so that
``build_dataset("folder", OUT)`` (``--dataset folder --root OUT``) reads the result back as a
training set with sparse ground truth. It is resumable (a pair whose map exists is skipped),
writes atomically and reports bad pairs at the end instead of stopping.

With ``left_right_mask_tolerance`` set it also writes ``OUT/lr_mask/NAME.png`` (8-bit, 255 =
the pixel passes the left-right check alone at that tolerance, 0 = it does not): the denser
mask of the pixels seen consistently by both views, which a self-supervised photometric loss
uses (:mod:`crfstereo.losses.photometric`); ``build_dataset("folder", OUT,
left_right_mask_dir="lr_mask")`` yields it with each pair as ``StereoSample.left_right_mask``.
A rerun on a folder labelled without masks adds the masks and leaves the maps and views as they
are.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from crfstereo.errors import InputError

__all__ = [
    "PSEUDO_LABEL_PIPELINES",
    "ConfidenceFeatures",
    "PseudoLabelConfig",
    "PseudoLabelReport",
    "PseudoLabeler",
    "LEFT_RIGHT_MASK_DIR",
    "confident_mask",
    "left_right_mask",
    "pseudo_label_dataset",
]

PSEUDO_LABEL_PIPELINES = ("sgm", "crf-sgm")
LEFT_RIGHT_MASK_DIR = "lr_mask"  # OUT/lr_mask/NAME.png


@dataclass(frozen=True)
class PseudoLabelConfig:
    """What :func:`pseudo_label_dataset` runs and which pixels it keeps.

    Attributes:
        pipeline: ``"sgm"`` (MC-CNN–SGM) or ``"crf-sgm"`` (the CRF's ``-Q`` through SGM).
        weights: MC-CNN (or MC-CNN + CRF) weights; ``None``: the pipeline's default.
        preset: SGM penalties; ``None``: the one matching the weights.
        max_disparity: labels ``D``; ``None``: each pair's own, else 228 (KITTI).
        lr_tolerance: left-right agreement in pixels (sub-pixel maps of both views).
        min_margin: the SGM-aggregated cost's margin between the best and the second-best
            minimum (at least two labels away); 0 disables it.
        max_median_deviation: largest ``|d - median_5x5(d)|`` in pixels; ``inf`` disables it.
        left_right_mask_tolerance: when set, also write ``OUT/lr_mask/NAME.png``, the pixels
            with ``|d_L(x) - d_R(x - d_L)|`` at most this many pixels (the left-right check
            alone, no other measure; :func:`left_right_mask`); ``None``: no mask.

    The defaults (0.2 px, 0.75, 0.1 px) are the densest setting of the grid of
    ``tools/pseudo_label_curves.py`` with the highest 1-px precision at >= 40 % density on the
    four KITTI dev pairs (MC-CNN–SGM, ``mccnn-fast-kitti2012``): 44.4 % of the valid ground
    truth labelled, 92.75 % of the labels within 1 px and 99.66 % within 3 px (the left-right
    check alone at 0.5 px: 88.0 %, 88.72 %, 98.79 %).
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ...
    """

    pipeline: str = "sgm"
    weights: str | None = None
    preset: str | None = None
    max_disparity: int | None = None
    lr_tolerance: float = 0.2
    min_margin: float = 0.75
    max_median_deviation: float = 0.1
    left_right_mask_tolerance: float | None = None
    device: str | None = "auto"

    def __post_init__(self) -> None:
        if self.pipeline not in PSEUDO_LABEL_PIPELINES:
            raise InputError(
                f"expected a pseudo-label pipeline in {list(PSEUDO_LABEL_PIPELINES)}, got "
                f"{self.pipeline!r}"
            )
        if not self.lr_tolerance > 0:
            raise InputError(f"expected lr_tolerance > 0 px, got {self.lr_tolerance}")
        if self.min_margin < 0 or not self.max_median_deviation >= 0:
            raise InputError(
                f"expected min_margin >= 0 and max_median_deviation >= 0, got "
                f"{self.min_margin} and {self.max_median_deviation}"
            )
        if self.left_right_mask_tolerance is not None and not self.left_right_mask_tolerance > 0:
            raise InputError(
                "expected left_right_mask_tolerance > 0 px (or None for no mask), got "
                f"{self.left_right_mask_tolerance}"
            )


@dataclass(frozen=True)
class ConfidenceFeatures:
    """Per-pixel outputs of :class:`PseudoLabeler`, all ``(H, W)`` NumPy arrays of one pair.

    Attributes:
        disparity: left sub-pixel disparity (float32, pixels).
        lr_difference: ``|d_L(x) - d_R(x - d_L)|`` (inf where ``x - d_L`` leaves the image).
        margin: second-best minus best SGM-aggregated cost, the second at ``|d - d_best| >= 2``
            (inf where no other label has a match).
        median_deviation: ``|d_L - median_5x5(d_L)|``.
    """

    disparity: np.ndarray
    lr_difference: np.ndarray
    margin: np.ndarray
    median_deviation: np.ndarray


def confident_mask(features: ConfidenceFeatures, config: PseudoLabelConfig) -> np.ndarray:
    """``(H, W)`` bool: the pixels whose disparity :class:`PseudoLabelConfig` keeps."""
    return (
        (features.lr_difference <= config.lr_tolerance)
        & (features.margin >= config.min_margin)
        & (features.median_deviation <= config.max_median_deviation)
        & (features.disparity > 0)
    )


def left_right_mask(features: ConfidenceFeatures, tolerance: float) -> np.ndarray:
    """``(H, W)`` bool: the pixels whose left and right disparities agree within ``tolerance``
    pixels (the left-right check alone; False where ``x - d_L`` leaves the image)."""
    return features.lr_difference <= tolerance


def _cost_margin(cost: torch.Tensor, match_mask: torch.Tensor, best: torch.Tensor) -> np.ndarray:
    """Second-best minus best cost with the second at least two labels from ``best``."""
    B, D, H, W = cost.shape
    labels = torch.arange(D).view(1, D, 1, 1)
    near = (labels - best.long()).abs() <= 1  # (B, D, H, W) by broadcasting
    usable = match_mask.expand(B, D, H, W)
    inf = torch.tensor(float("inf"), dtype=cost.dtype)
    lowest = torch.where(usable, cost, inf).amin(dim=1, keepdim=True)
    second = torch.where(usable & ~near, cost, inf).amin(dim=1, keepdim=True)
    return (second - lowest)[0, 0].numpy()


def _lr_difference(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``|d_L(x) - d_R(round(x - d_L))|``; inf where ``x - d_L`` leaves the image."""
    H, W = left.shape
    columns = np.arange(W, dtype=np.float32)[None, :]
    target = np.rint(columns - left).astype(np.int64)
    inside = (target >= 0) & (target < W)
    rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
    difference = np.abs(left - right[rows, np.clip(target, 0, W - 1)])
    return np.where(inside, difference, np.inf).astype(np.float32)


class PseudoLabeler(nn.Module):
    """Both views' cost (+ CRF) -> SGM -> WTA -> parabola -> :class:`ConfidenceFeatures`.

    Args:
        config: the pipeline, weights and preset (thresholds are applied by
            :func:`confident_mask`, so one run can be scored at many thresholds).
    """

    def __init__(self, config: PseudoLabelConfig) -> None:
        super().__init__()
        from crfstereo.pipeline import _crf_parts, _crf_weights, _mccnn_cost, default_preset
        from crfstereo.postprocess.presets import get_preset

        self.config = config
        if config.pipeline == "sgm":
            self.cost, self.regularizer = _mccnn_cost(config.weights, both_views=True), None
            weights = config.weights
        else:
            weights = _crf_weights(config.weights)
            # -Q lies in MC-CNN's cost range, so the preset's SGM penalties keep their scale.
            self.cost, self.regularizer = _crf_parts(weights, both_views=True, output="negative_q")
        self.preset = get_preset(config.preset or default_preset(weights))

    @torch.inference_mode()
    def forward(
        self, left: torch.Tensor, right: torch.Tensor, max_disparity: int
    ) -> ConfidenceFeatures:
        """``(1, 3, H, W)`` pair in ``[0, 1]`` -> the features of its left view."""
        from scipy.ndimage import median_filter

        from crfstereo.checks import check_pair, minimum_image_size
        from crfstereo.cost.mccnn import normalize_grey
        from crfstereo.postprocess.subpixel import subpixel_enhancement
        from crfstereo.readout import winner_take_all
        from crfstereo.sgm import semi_global_matching

        if left.dim() != 4 or left.shape[0] != 1:
            raise InputError(f"expected one pair (1, 3, H, W), got {tuple(left.shape)}")
        check_pair(left, right, max_disparity, minimum=minimum_image_size(self.cost, max_disparity))
        volume = self.cost(left, right, max_disparity)
        if self.regularizer is not None:
            volume = self.regularizer(volume, left, right)
        grey = normalize_grey(left), normalize_grey(right)
        maps, aggregated = {}, {}
        for reference, cost, mask in (
            ("left", volume.cost, volume.match_mask),
            ("right", volume.right_cost, volume.right_match_mask),
        ):
            cost = semi_global_matching(
                cost,
                penalties=self.preset.sgm_penalties(),
                match_mask=mask,
                left_grey=grey[0],
                right_grey=grey[1],
                directions=4,
                reference=reference,
            )
            best = winner_take_all(cost, mask)
            maps[reference] = subpixel_enhancement(best, cost, mask)[0, 0].float().numpy()
            aggregated[reference] = (cost, mask, best)
        disparity = maps["left"]
        cost, mask, best = aggregated["left"]
        return ConfidenceFeatures(
            disparity=disparity,
            lr_difference=_lr_difference(disparity, maps["right"]),
            margin=_cost_margin(cost, mask, best),
            median_deviation=np.abs(disparity - median_filter(disparity, size=5, mode="nearest")),
        )


# --- a whole dataset ------------------------------------------------------------------------

DEFAULT_MAX_DISPARITY = 228


@dataclass
class PseudoLabelReport:
    """What :func:`pseudo_label_dataset` did: names written, skipped, failed (with reasons),
    the share of pixels labelled per written pair (``density``; with
    ``left_right_mask_tolerance``, also per pair whose mask was written: ``mask_density``, the
    share of pixels in the left-right mask, and ``label_density``, the share labelled by the
    thresholds, whether its map was written now or earlier), and the run's seconds."""

    total: int
    output_dir: Path
    written: list[str] = field(default_factory=list)
    density: dict[str, float] = field(default_factory=dict)
    mask_density: dict[str, float] = field(default_factory=dict)
    label_density: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    failed: list = field(default_factory=list)  # list[PairFailure]
    elapsed: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed

    def summary(self) -> str:
        labelled = ""
        if self.density:
            labelled = (
                f" (mean density {100 * np.mean(list(self.density.values())):.1f} % of pixels)"
            )
        masks = ""
        if self.mask_density:
            masks = (
                f", {len(self.mask_density)} left-right masks (mean density "
                f"{100 * np.mean(list(self.mask_density.values())):.1f} % of pixels, labels "
                f"{100 * np.mean(list(self.label_density.values())):.1f} %)"
            )
        return (
            f"{len(self.written)} written{labelled}{masks}, "
            f"{len(self.skipped)} already there, {len(self.failed)} failed of {self.total} "
            f"pairs in {self.elapsed:.1f} s -> {self.output_dir}/"
        )


def _file_name(name: str) -> str:
    return name.replace("/", "_")


def _pair_files(dataset, index: int) -> tuple[Path | None, Path | None]:
    """The left and right image files of item ``index`` where the reader knows them."""
    pairs = getattr(dataset, "pairs", None)
    if pairs is None or index >= len(pairs) or not hasattr(pairs[index], "left"):
        return None, None
    return pairs[index].left, pairs[index].right


def _place_view(source: Path | None, target_dir: Path, stem: str, image: torch.Tensor) -> None:
    """``target_dir/stem.EXT``: a symbolic link to ``source``, a copy where links fail, or
    ``image`` (``(3, H, W)`` in [0, 1]) written as PNG when the sample has no file."""
    from PIL import Image

    target_dir.mkdir(parents=True, exist_ok=True)
    target = target_dir / f"{stem}{source.suffix if source is not None else '.png'}"
    for stale in target_dir.glob(f"{stem}.*"):  # a link or copy of an earlier run
        stale.unlink()
    if source is None:
        array = (image.permute(1, 2, 0).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        Image.fromarray(array).save(target, format="PNG")
        return
    try:
        os.symlink(Path(source).resolve(), target)
    except OSError:
        shutil.copyfile(source, target)


def _write_mask_atomically(path: Path, mask: np.ndarray) -> None:
    """``mask`` ``(H, W)`` bool as an 8-bit PNG (255 = True), through a temporary name."""
    from PIL import Image

    from crfstereo.io._atomic import atomic_target

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_target(path) as temporary:
        Image.fromarray(mask.astype(np.uint8) * 255).save(temporary, format="PNG")


def pseudo_label_dataset(
    dataset,
    output_dir: str | Path,
    *,
    config: PseudoLabelConfig,
    progress: bool = True,
) -> PseudoLabelReport:
    """Write a pseudo-label map and links to both views for every pair of ``dataset``.

    Args:
        dataset: any crfstereo dataset (e.g. ``build_dataset("folder", "unlabeled/kitti")``).
        output_dir: ``OUT``; ``OUT/disparity``, ``OUT/left`` and ``OUT/right`` are created
            (and ``OUT/lr_mask`` with ``config.left_right_mask_tolerance``).
        config: pipeline, weights, labels and thresholds.
        progress: show a progress bar (stderr).

    Returns:
        :class:`PseudoLabelReport`; a pair that cannot be read or is refused (too small for
        ``D``, ...) is in ``failed`` and the run goes on.
    """
    from tqdm.auto import tqdm

    from crfstereo.data.iteration import PAIR_ERRORS, PairFailure, describe_error, load_sample
    from crfstereo.data.iteration import sample_names as names_of
    from crfstereo.predict import _output_folder, write_atomically
    from crfstereo.runtime.devices import resolve_device

    started = time.perf_counter()
    names = names_of(dataset)
    if not names:
        raise InputError("the dataset has no pairs to pseudo-label; check --root and --split")
    device = resolve_device(config.device)
    output_dir = _output_folder(output_dir)
    labeler = PseudoLabeler(config).to(device)
    report = PseudoLabelReport(total=len(names), output_dir=output_dir)
    bar = tqdm(names, desc="pseudo-label", unit="pair", disable=not progress, dynamic_ncols=True)
    for index, name in enumerate(bar):
        bar.set_postfix_str(name, refresh=False)
        stem = _file_name(name)
        path = output_dir / "disparity" / f"{stem}.png"
        mask_path = None
        if config.left_right_mask_tolerance is not None:
            mask_path = output_dir / LEFT_RIGHT_MASK_DIR / f"{stem}.png"
        if path.is_file() and (mask_path is None or mask_path.is_file()):
            report.skipped.append(name)
            continue
        sample, failure = load_sample(dataset, index, name)
        if failure is None:
            try:
                labels = config.max_disparity or sample.max_disparity or DEFAULT_MAX_DISPARITY
                features = labeler(
                    sample.left[None].to(device), sample.right[None].to(device), labels
                )
                mask = confident_mask(features, config)
                if mask_path is not None:
                    consistent = left_right_mask(features, config.left_right_mask_tolerance)
                    _write_mask_atomically(mask_path, consistent)
                    report.mask_density[name] = float(consistent.mean())
                    report.label_density[name] = float(mask.mean())
                if path.is_file():  # labelled by an earlier run: only its mask was missing
                    report.written.append(name)
                    continue
                for view, source in zip(
                    ("left", "right"), _pair_files(dataset, index), strict=True
                ):
                    _place_view(source, output_dir / view, stem, getattr(sample, view))
                path.parent.mkdir(parents=True, exist_ok=True)
                # KITTI 16-bit PNG, 0 (no label) where not finite; last: marks the pair done
                write_atomically(path, np.where(mask, features.disparity, np.inf))
            except PAIR_ERRORS as error:
                failure = PairFailure(name, describe_error(error))
        if failure is not None:
            report.failed.append(failure)
            continue
        report.written.append(name)
        report.density[name] = float(mask.mean())
    bar.close()
    report.elapsed = time.perf_counter() - started
    return report
