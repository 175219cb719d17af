"""Figures of a CRF: the compatibility mu as a heat map (the paper's Figure 2), the per-label
kernel weights, and training curves from a training run's ``log.csv``.

Each function writes one PNG (matplotlib, Agg backend) and returns its path.

    crfstereo plot --weights runs/crf-train/model.safetensors --log runs/crf-train/crf/log.csv \\
        --output figures/
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import torch
from torch import nn

from crfstereo.errors import InputError

__all__ = [
    "crf_figures",
    "plot_compatibility",
    "plot_kernel_weights",
    "plot_training_curves",
    "read_training_log",
]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def _save(figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110, bbox_inches="tight")
    _pyplot().close(figure)
    return path


def plot_compatibility(
    matrix: torch.Tensor | np.ndarray,
    path: str | Path,
    *,
    title: str = "compatibility μ",
    max_offset: int = 16,
) -> Path:
    """Heat map of a ``(D, D)`` compatibility ``mu(i, j)`` (row i: label of the pixel, column j:
    label of its neighbours; negative entries, blue, lower the energy: they attract), beside the
    rows of three labels (near, middle and far end of the range) against the label difference
    ``j - i`` within ``max_offset``, where a banded prior's shape is visible."""
    values = matrix.detach().cpu().numpy() if isinstance(matrix, torch.Tensor) else matrix
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] != values.shape[1]:
        raise InputError(f"expected a square (D, D) compatibility, got shape {values.shape}")
    num_labels = values.shape[0]
    limit = float(np.abs(values).max()) or 1.0
    plt = _pyplot()
    figure, (heat, rows) = plt.subplots(
        1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": (1.15, 1)}
    )
    image = heat.imshow(values, cmap="RdBu_r", vmin=-limit, vmax=limit, interpolation="nearest")
    heat.set_xlabel("label j (disparity)")
    heat.set_ylabel("label i (disparity)")
    heat.set_title(title)
    figure.colorbar(image, ax=heat, shrink=0.85)
    for label in sorted({min(8, num_labels - 1), num_labels // 2, max(num_labels - 9, 0)}):
        offsets = np.arange(-max_offset, max_offset + 1)
        columns = label + offsets
        inside = (columns >= 0) & (columns < num_labels)
        rows.plot(offsets[inside], values[label, columns[inside]], marker=".", label=f"i = {label}")
    rows.axhline(0.0, color="black", lw=0.6)
    rows.set_xlabel("label difference j - i")
    rows.set_ylabel("μ(i, j)")
    rows.set_title("rows of μ near the diagonal")
    rows.legend()
    rows.grid(alpha=0.3)
    return _save(figure, path)


def plot_kernel_weights(
    appearance: torch.Tensor | np.ndarray,
    smoothness: torch.Tensor | np.ndarray,
    path: str | Path,
    *,
    title: str = "per-label kernel weights",
) -> Path:
    """The appearance (w1) and smoothness (w2) weights against the disparity label."""
    curves = []
    for name, values in (("appearance w1", appearance), ("smoothness w2", smoothness)):
        values = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else values
        values = np.atleast_1d(np.asarray(values, dtype=np.float64))
        if values.ndim != 1:
            raise InputError(f"expected a (D,) vector of {name} weights, got {values.shape}")
        curves.append((name, values))
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(6, 3.2))
    for name, values in curves:
        axis.plot(np.arange(values.size), values, label=name)
    axis.set_xlabel("disparity label")
    axis.set_ylabel("weight")
    axis.set_title(title)
    axis.legend()
    axis.grid(alpha=0.3)
    return _save(figure, path)


def read_training_log(path: str | Path) -> list[dict[str, str]]:
    """Rows of a training ``log.csv`` (:mod:`crfstereo.training`)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"expected a training log.csv at '{path}', got no such file")
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _series(rows: list[dict[str, str]], split: str, column: str) -> tuple[np.ndarray, np.ndarray]:
    steps, values = [], []
    for row in rows:
        if row.get("split") != split or not row.get(column):
            continue
        steps.append(float(row["step"]))
        values.append(float(row[column]))
    return np.asarray(steps), np.asarray(values)


def plot_training_curves(log: str | Path | list[dict[str, str]], path: str | Path) -> Path:
    """Training loss against the step (with the per-epoch mean when logged), and each logged
    validation metric (bad3, bad1) on a panel of its own, so that small changes stay visible."""
    rows = read_training_log(log) if isinstance(log, str | Path) else log
    steps, loss = _series(rows, "train", "loss")
    if steps.size == 0:
        raise InputError("expected training rows (split 'train' with a loss) in the log, got none")
    metrics = [m for m in ("bad3", "bad1") if _series(rows, "val", m)[0].size]
    plt = _pyplot()
    figure, axes = plt.subplots(1, 1 + len(metrics), figsize=(4.6 * (1 + len(metrics)), 3.4))
    axes = np.atleast_1d(axes)
    left = axes[0]
    left.plot(steps, loss, lw=0.8, alpha=0.5, label="loss (per logged step)")
    if loss.size >= 10:
        window = max(2, loss.size // 20)
        smooth = np.convolve(loss, np.ones(window) / window, mode="valid")
        left.plot(steps[window - 1 :], smooth, lw=1.8, label=f"mean of {window}")
    epoch_steps, epoch_loss = _series(rows, "train", "epoch_loss")
    if epoch_steps.size:
        left.plot(epoch_steps, epoch_loss, marker="o", lw=1.5, label="epoch mean")
    left.set_xlabel("step")
    left.set_ylabel("training loss")
    left.legend()
    left.grid(alpha=0.3)
    for axis, metric in zip(axes[1:], metrics, strict=True):
        val_steps, values = _series(rows, "val", metric)
        axis.plot(val_steps, values, marker="o", color="tab:red" if metric == "bad3" else None)
        axis.set_xlabel("step")
        axis.set_ylabel(f"validation {metric} (%)")
        axis.grid(alpha=0.3)
    figure.tight_layout(w_pad=2.0)
    return _save(figure, path)


def crf_figures(crf: nn.Module, output: str | Path, *, label: str = "learned") -> list[Path]:
    """``compatibility.png`` and ``kernel_weights.png`` of a
    :class:`~crfstereo.crf.MeanFieldCRF` in ``output``."""
    if not hasattr(crf, "compatibility") or not hasattr(crf, "appearance_weight"):
        raise InputError(f"expected a MeanFieldCRF, got {type(crf).__name__}")
    output = Path(output)
    num_labels = int(crf.appearance_weight.numel())
    with torch.no_grad():
        matrix = crf.compatibility.as_matrix(num_labels)
        kind = crf.config.compatibility
        return [
            plot_compatibility(
                matrix, output / "compatibility.png", title=f"{label} compatibility μ ({kind})"
            ),
            plot_kernel_weights(
                crf.appearance_weight,
                crf.smoothness_weight,
                output / "kernel_weights.png",
                title=f"{label} per-label kernel weights",
            ),
        ]
