"""Disparity files: KITTI 16-bit PNG, Middlebury PFM / 8-bit PNG, content dispatch, writers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.errors import InputError
from crfstereo.io import (
    read_disparity,
    read_kitti_disparity,
    read_middlebury_disparity,
    write_disparity,
    write_kitti_disparity,
    write_pfm,
)


def _representable(shape, seed=0):
    """Disparities on the 1/256 grid, in (0, 250]: exactly representable in KITTI PNG."""
    values = np.random.default_rng(seed).integers(1, 250 * 256, size=shape)
    return (values / 256.0).astype(np.float32)


def test_kitti_round_trip_is_exact_on_the_256th_grid(tmp_path):
    disparity = _representable((6, 9))
    valid = np.random.default_rng(1).random((6, 9)) > 0.3
    write_kitti_disparity(tmp_path / "d.png", disparity, valid)
    result, result_valid = read_kitti_disparity(tmp_path / "d.png")
    assert result.dtype == np.float32 and result_valid.dtype == bool
    np.testing.assert_array_equal(result_valid, valid)
    np.testing.assert_array_equal(result, np.where(valid, disparity, 0))


def test_kitti_writer_stores_rounded_values_at_least_one(tmp_path):
    disparity = np.array([[0.0, 0.001, 1.0, 2.0 + 1 / 512 + 1e-4, -1.0, np.inf, np.nan]])
    write_kitti_disparity(tmp_path / "d.png", disparity)
    image = Image.open(tmp_path / "d.png")
    assert image.mode.startswith("I;16")
    values = np.asarray(image).astype(int)
    # valid 0 -> 1 (max(round(0), 1)); 0.001 -> 1; 1.0 -> 256; 2.00205 -> 513; negative,
    # inf, nan -> 0 (invalid).
    np.testing.assert_array_equal(values, [[1, 1, 256, 513, 0, 0, 0]])
    disparity_read, valid = read_kitti_disparity(tmp_path / "d.png")
    np.testing.assert_array_equal(valid, [[True] * 4 + [False] * 3])


def test_kitti_writer_honours_valid_mask_and_accepts_tensors(tmp_path):
    disparity = torch.full((1, 2, 2), 3.5)
    valid = torch.tensor([[[True, False], [False, True]]])
    write_kitti_disparity(tmp_path / "d.png", disparity, valid)
    result, result_valid = read_kitti_disparity(tmp_path / "d.png")
    np.testing.assert_array_equal(result, [[3.5, 0], [0, 3.5]])
    np.testing.assert_array_equal(result_valid, valid[0].numpy())


def test_kitti_writer_rejects_too_large_disparities(tmp_path):
    with pytest.raises(InputError, match="below 256 px.*got 300.000.*pfm"):
        write_kitti_disparity(tmp_path / "d.png", np.array([[300.0, 1.0]]))
    write_kitti_disparity(tmp_path / "ok.png", np.array([[65535 / 256, 1.0]]))


def test_kitti_reader_rejects_8_bit_png(tmp_path):
    Image.fromarray(np.full((2, 2), 9, np.uint8)).save(tmp_path / "d8.png")
    with pytest.raises(InputError, match="16-bit single-channel PNG.*d8.png.*mode 'L'"):
        read_kitti_disparity(tmp_path / "d8.png")


def test_middlebury_pfm_inf_is_unknown(tmp_path):
    disparity = np.array([[1.5, np.inf], [0.0, 7.25]], dtype=np.float32)
    write_pfm(tmp_path / "d.pfm", disparity)
    result, valid = read_middlebury_disparity(tmp_path / "d.pfm")
    np.testing.assert_array_equal(valid, [[True, False], [True, True]])
    np.testing.assert_array_equal(result, [[1.5, 0.0], [0.0, 7.25]])


def test_middlebury_png_divided_by_scale_zero_unknown(tmp_path):
    Image.fromarray(np.array([[0, 4], [9, 255]], np.uint8)).save(tmp_path / "disp2.png")
    result, valid = read_middlebury_disparity(tmp_path / "disp2.png", scale=4)
    np.testing.assert_array_equal(result, np.array([[0, 1], [2.25, 63.75]], np.float32))
    np.testing.assert_array_equal(valid, [[False, True], [True, True]])
    with pytest.raises(InputError, match="disp2.png.*scale is unknown.*--gt-scale"):
        read_middlebury_disparity(tmp_path / "disp2.png")
    with pytest.raises(InputError, match="positive disparity scale"):
        read_middlebury_disparity(tmp_path / "disp2.png", scale=0)


def test_read_disparity_dispatches_on_content_not_suffix(tmp_path):
    disparity = _representable((3, 4))
    write_kitti_disparity(tmp_path / "kitti.png", disparity)
    (tmp_path / "kitti.bin").write_bytes((tmp_path / "kitti.png").read_bytes())
    np.testing.assert_array_equal(read_disparity(tmp_path / "kitti.bin")[0], disparity)
    write_pfm(tmp_path / "d.png", disparity)  # a PFM misnamed .png
    np.testing.assert_array_equal(read_disparity(tmp_path / "d.png")[0], disparity)
    Image.fromarray(np.array([[0, 8]], np.uint8)).save(tmp_path / "mb.png")
    result, valid = read_disparity(tmp_path / "mb.png", scale=8)
    np.testing.assert_array_equal(result, [[0, 1]])
    np.testing.assert_array_equal(valid, [[False, True]])
    with pytest.raises(InputError, match="8-bit disparity PNG.*--gt-scale"):
        read_disparity(tmp_path / "mb.png")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"hello world", "expected PFM .* or PNG"),
        (b"\x89PNG\r\n\x1a\n garbage", "as an image"),
    ],
)
def test_read_disparity_bad_files(tmp_path, content, message):
    (tmp_path / "bad.png").write_bytes(content)
    with pytest.raises(InputError, match=message) as error:
        read_disparity(tmp_path / "bad.png")
    assert "bad.png" in str(error.value)


def test_read_disparity_rejects_rgb_png_and_color_pfm(tmp_path):
    Image.fromarray(np.zeros((2, 2, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(InputError, match="single-channel disparity PNG.*rgb.png.*'RGB'"):
        read_disparity(tmp_path / "rgb.png", scale=1)
    write_pfm(tmp_path / "rgb.pfm", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(InputError, match="single-channel PFM.*rgb.pfm"):
        read_disparity(tmp_path / "rgb.pfm")


def test_missing_disparity_file(tmp_path):
    with pytest.raises(InputError, match="cannot read disparity file .*nope.pfm"):
        read_disparity(tmp_path / "nope.pfm")


def test_write_disparity_by_suffix(tmp_path):
    disparity = _representable((4, 5))
    disparity[0, 0] = np.nan
    disparity[1, 1] = -np.inf
    write_disparity(tmp_path / "out.pfm", disparity[None, None])
    result, valid = read_disparity(tmp_path / "out.pfm")
    assert not valid[0, 0] and not valid[1, 1] and valid.sum() == 18
    from crfstereo.io import read_pfm

    raw = read_pfm(tmp_path / "out.pfm")
    assert raw[0, 0] == np.inf and raw[1, 1] == np.inf  # non-finite stored as +inf
    np.testing.assert_array_equal(result[valid], disparity[valid])
    write_disparity(tmp_path / "out.png", torch.from_numpy(disparity))
    result, valid_png = read_disparity(tmp_path / "out.png")
    np.testing.assert_array_equal(valid_png, valid)
    np.testing.assert_array_equal(result[valid], disparity[valid])
    with pytest.raises(InputError, match=r"ending in \.pfm or \.png, got '.*out.tif'"):
        write_disparity(tmp_path / "out.tif", disparity)
    with pytest.raises(InputError, match=r"\(H, W\) disparity map"):
        write_disparity(tmp_path / "out.pfm", np.zeros((2, 3, 4)))
