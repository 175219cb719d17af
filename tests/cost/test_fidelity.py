"""Fidelity to the original MC-CNN program's own outputs (mccnn-reference, KITTI 2012 000000)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crfstereo.cost import MCCNNCost, load_mccnn
from crfstereo.io import image_to_tensor, read_disparity, read_image
from crfstereo.metrics import disparity_metrics
from crfstereo.readout import winner_take_all

MAX_DISPARITY = 70  # the reference was made with -disp_max 70


def _reference_map(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path), dtype=np.float64) * MAX_DISPARITY / 255 - 1


@pytest.mark.shared_data
def test_wta_reproduces_left_cnn_and_right_cnn(shared_data):
    folder = shared_data / "mccnn-reference"
    left = image_to_tensor(read_image(folder / "input/kittiL.png"))[None]
    right = image_to_tensor(read_image(folder / "input/kittiR.png"))[None]
    with torch.no_grad():
        volumes = MCCNNCost(load_mccnn("mccnn-fast-kitti2012")).both(left, right, MAX_DISPARITY)
    for view, name in ((volumes.left, "left_cnn"), (volumes.right, "right_cnn")):
        disparity = winner_take_all(view.cost, view.match_mask)[0, 0].numpy()
        reference = _reference_map(folder / f"output/{name}.png")
        agreement = (np.abs(disparity - reference) <= 1).mean() * 100
        assert agreement >= 99.0, f"{name}: {agreement:.2f} % within 1 px"
    left_disparity = winner_take_all(volumes.left.cost, volumes.left.match_mask)[0, 0].numpy()
    truth, valid = read_disparity(shared_data / "kitti2012/training/disp_occ/000000_10.png")
    bad3 = disparity_metrics(left_disparity, truth, valid).bad3
    assert 10.0 <= bad3 <= 11.0  # the reference output scores 10.5 %
