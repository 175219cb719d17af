import numpy as np
import pytest
import torch

from crfstereo.opencv_sgbm import fill_invalid_along_rows
from crfstereo.pipeline import build_pipeline


def test_fill_takes_the_nearest_valid_pixel_to_the_left_else_right():
    disparity = np.array([[0, 5, 0, 0, 7, 0], [0, 0, 0, 0, 0, 0]], np.float32)
    valid = disparity > 0
    filled = fill_invalid_along_rows(disparity, valid)
    assert filled.tolist() == [[5, 5, 5, 5, 7, 7], [0, 0, 0, 0, 0, 0]]


@pytest.mark.peer
def test_opencv_sgbm_recovers_a_shift():
    pytest.importorskip("cv2", reason="opencv-python-headless (dev extra) is not installed")
    generator = torch.Generator().manual_seed(3)
    scene = torch.rand(1, 1, 60, 110, generator=generator).repeat(1, 3, 1, 1)
    left, right = scene[..., :100], scene[..., 6:106]
    disparity = build_pipeline("opencv-sgbm")(left, right, 16)
    assert disparity.shape == (1, 1, 60, 100) and torch.isfinite(disparity).all()
    assert ((disparity[..., 5:-5, 20:-5] - 6).abs() < 1).float().mean() > 0.9
