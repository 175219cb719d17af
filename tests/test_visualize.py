"""Tests of the disparity colour map, the KITTI-style error map and PNG writing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.errors import InputError
from crfstereo.visualize import (
    ERROR_BUCKET_EDGES,
    ERROR_COLORS,
    colorize_disparity,
    error_map,
    normalized_error,
    save_png,
)


def _bucket_of(rgb: np.ndarray) -> np.ndarray:
    """Palette index of each pixel colour (fails if a colour is not in the palette)."""
    matches = (rgb[..., None, :] == ERROR_COLORS).all(-1)
    assert matches.any(-1).all(), "colour outside the error palette"
    return matches.argmax(-1)


def test_colorize_shape_dtype_and_invalid_black():
    disparity = np.tile(np.linspace(0.0, 40.0, 50), (7, 1)).astype(np.float32)
    disparity[0, 3] = np.nan
    valid = np.ones_like(disparity, dtype=bool)
    valid[2, :5] = False
    rgb = colorize_disparity(disparity, max_disparity=40, valid_mask=valid)
    assert rgb.shape == (7, 50, 3) and rgb.dtype == np.uint8
    assert (rgb[2, :5] == 0).all() and (rgb[0, 3] == 0).all()
    assert (rgb[3] != 0).any(-1)[1:].all()  # valid pixels with d > 0 are not black
    # Perceptual (magma): brightness increases with disparity along a row.
    luminance = rgb[4].astype(float) @ np.array([0.299, 0.587, 0.114])
    assert (np.diff(luminance) >= -1.0).all() and luminance[-1] > luminance[0] + 100


def test_colorize_accepts_torch_channel_first_and_default_range():
    disparity = torch.rand(1, 6, 9) * 30
    from_torch = colorize_disparity(disparity)
    from_numpy = colorize_disparity(disparity[0].numpy(), max_disparity=float(disparity.max()))
    np.testing.assert_array_equal(from_torch, from_numpy)
    saturated = colorize_disparity(np.full((2, 2), 100.0), max_disparity=10)
    np.testing.assert_array_equal(
        saturated, colorize_disparity(np.full((2, 2), 10.0), max_disparity=10)
    )


def test_colorize_bad_input():
    with pytest.raises(InputError, match="colormap name"):
        colorize_disparity(np.zeros((2, 2)), colormap="no-such-map")
    with pytest.raises(InputError, match="boolean valid_mask"):
        colorize_disparity(np.zeros((2, 2)), valid_mask=np.ones((2, 2)))
    with pytest.raises(InputError, match=r"\(H, W\) or \(1, H, W\)"):
        colorize_disparity(np.zeros((2, 2, 2)))
    with pytest.raises(InputError, match="max_disparity > 0"):
        colorize_disparity(np.zeros((2, 2)), max_disparity=-1)


def test_normalized_error_is_the_d1_ratio():
    ground_truth = np.array([[100.0, 10.0, 0.0, 20.0]])
    prediction = np.array([[104.0, 13.5, 1.5, np.inf]])
    expected = [min(4 / 3, 4 / 5), min(3.5 / 3, 3.5 / 0.5), 1.5 / 3, np.inf]
    np.testing.assert_allclose(normalized_error(prediction, ground_truth)[0], expected)
    assert normalized_error(np.zeros((1, 1)), np.zeros((1, 1)))[0, 0] == 0.0


def test_error_map_buckets_match_the_thresholds():
    ground_truth = np.full((1, 6), 20.0)  # 5 % of 20 = 1 px, so e = |Δ| / 3 throughout
    errors = np.array([0.0, 0.1, 2.9, 3.3, 50.0, np.nan])
    rgb = error_map(ground_truth + errors, ground_truth, np.ones((1, 6), dtype=bool))
    assert rgb.shape == (1, 6, 3) and rgb.dtype == np.uint8
    buckets = _bucket_of(rgb)[0]
    assert buckets[0] == 0  # exact: the best (dark blue) bucket
    assert buckets[1] == 0  # 0.1 / 3 < 1/16
    assert buckets[2] == 4  # 2.9 / 3 in [1/2, 1): the last "good" bucket
    assert buckets[3] == 5  # 3.3 / 3 in [1, 2): the first D1 outlier bucket
    assert buckets[4] == 9  # 50 / 3 > 16
    assert buckets[5] == 9  # no estimate: worst


def test_error_map_colour_is_monotonic_in_the_error():
    ground_truth = np.full((1, 2000), 60.0)
    errors = np.geomspace(1e-3, 200.0, 2000)
    rgb = error_map(ground_truth - errors, ground_truth, np.ones((1, 2000), dtype=bool))
    buckets = _bucket_of(rgb)[0]
    assert (np.diff(buckets) >= 0).all()
    assert set(buckets) == set(range(len(ERROR_COLORS)))
    assert len(ERROR_BUCKET_EDGES) == len(ERROR_COLORS) - 1
    # The palette runs blue to red: red channel up, blue channel down across the buckets.
    assert ERROR_COLORS[-1, 0] > ERROR_COLORS[0, 0] and ERROR_COLORS[-1, 2] < ERROR_COLORS[0, 2]


def test_error_map_invalid_black_and_occluded_darker():
    ground_truth = np.full((2, 3), 30.0)
    prediction = ground_truth + 0.5
    valid = np.array([[True, True, False], [True, True, True]])
    nonoccluded = np.array([[True, False, True], [True, True, True]])
    rgb = error_map(
        torch.from_numpy(prediction)[None], ground_truth, valid, nonoccluded_mask=nonoccluded
    )
    assert (rgb[0, 2] == 0).all()
    np.testing.assert_array_equal(rgb[0, 1], rgb[0, 0] // 2)
    np.testing.assert_array_equal(rgb[1, 0], rgb[0, 0])


def test_error_map_bad_input():
    with pytest.raises(InputError, match="same size"):
        error_map(np.zeros((2, 3)), np.zeros((2, 4)), np.ones((2, 4), bool))
    with pytest.raises(InputError, match="valid_mask"):
        error_map(np.zeros((2, 3)), np.zeros((2, 3)), None)
    with pytest.raises(InputError, match="boolean valid_mask"):
        error_map(np.zeros((2, 3)), np.zeros((2, 3)), np.ones((2, 3)))


def test_save_png_round_trip(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    path = save_png(tmp_path / "deep" / "image.png", rgb)
    np.testing.assert_array_equal(np.asarray(Image.open(path)), rgb)
    with pytest.raises(InputError, match="uint8"):
        save_png(tmp_path / "x.png", rgb.astype(np.float32))
    with pytest.raises(InputError, match=r"\(H, W, 3\)"):
        save_png(tmp_path / "x.png", np.zeros((2, 2, 4), np.uint8))
