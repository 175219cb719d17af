"""CRF figures: compatibility heat map, kernel weights, training curves; the plot command."""

import csv

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.cli import main
from crfstereo.crf import MeanFieldConfig, MeanFieldCRF
from crfstereo.errors import InputError
from crfstereo.plots import (
    crf_figures,
    plot_compatibility,
    plot_kernel_weights,
    plot_training_curves,
)


def _pixels(path):
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.int32)


def test_compatibility_heat_map_colours_follow_the_sign(tmp_path):
    matrix = -torch.eye(6)  # attractive diagonal, zero elsewhere
    pixels = _pixels(plot_compatibility(matrix, tmp_path / "mu.png"))
    # the diverging map is blue for negative, near white for zero, so the image holds
    # clearly blue pixels (b >> r) and near-white ones.
    blue = (pixels[..., 2] - pixels[..., 0]) > 80
    white = pixels.min(axis=-1) > 240
    assert blue.sum() > 100 and white.sum() > 100


def test_kernel_weights_and_bad_shapes(tmp_path):
    path = plot_kernel_weights(torch.linspace(1, 2, 10), np.ones(10), tmp_path / "w.png")
    assert Image.open(path).size[0] > 100
    with pytest.raises(InputError, match="square"):
        plot_compatibility(np.zeros((3, 4)), tmp_path / "bad.png")
    with pytest.raises(InputError, match=r"\(D,\) vector"):
        plot_kernel_weights(np.zeros((2, 2)), np.zeros(2), tmp_path / "bad.png")


def _write_log(path, rows):
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["epoch", "step", "split", "loss", "bad3"])
        writer.writeheader()
        writer.writerows(rows)


def test_training_curves_need_training_rows(tmp_path):
    rows = [{"epoch": 0, "step": s, "split": "train", "loss": 2 - 0.01 * s} for s in range(30)]
    rows.append({"epoch": 0, "step": 30, "split": "val", "bad3": 12.0})
    _write_log(tmp_path / "log.csv", rows)
    assert plot_training_curves(tmp_path / "log.csv", tmp_path / "c.png").is_file()
    _write_log(tmp_path / "empty.csv", [{"epoch": 0, "step": 1, "split": "val", "bad3": 1.0}])
    with pytest.raises(InputError, match="training rows"):
        plot_training_curves(tmp_path / "empty.csv", tmp_path / "c.png")
    with pytest.raises(InputError, match="no such file"):
        plot_training_curves(tmp_path / "missing.csv", tmp_path / "c.png")


def test_crf_figures_for_both_compatibilities(tmp_path):
    for kind in ("full", "toeplitz"):
        crf = MeanFieldCRF(MeanFieldConfig(compatibility=kind), num_labels=12)
        paths = crf_figures(crf, tmp_path / kind)
        assert [path.name for path in paths] == ["compatibility.png", "kernel_weights.png"]
    with pytest.raises(InputError, match="MeanFieldCRF"):
        crf_figures(torch.nn.Linear(2, 2), tmp_path)


def test_plot_command(tmp_path, capsys):
    assert main(["plot", "--labels", "16", "--output", str(tmp_path)]) == 0
    assert "compatibility.png" in capsys.readouterr().out
    assert (tmp_path / "kernel_weights.png").is_file()
    assert main(["plot", "--output", str(tmp_path)]) == 2
    assert main(["plot", "--weights", str(tmp_path / "none.safetensors")]) == 2
