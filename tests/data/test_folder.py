"""StereoFolder on fake trees: plain layout, the Scene Flow sample layout, bad roots."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.data import StereoFolder
from crfstereo.errors import InputError
from crfstereo.io import write_kitti_disparity, write_pfm

HEIGHT, WIDTH = 3, 4


def _rgb(path, seed, suffix=".png"):
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(seed).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path.with_suffix(suffix))


def test_pairs_with_pfm_png_and_missing_disparity(tmp_path):
    _rgb(tmp_path / "left/a", 0)
    _rgb(tmp_path / "right/a", 1)
    _rgb(tmp_path / "left/b", 2, ".jpg")
    _rgb(tmp_path / "right/b", 3, ".jpg")
    _rgb(tmp_path / "left/c", 4)
    _rgb(tmp_path / "right/c", 5, ".jpg")
    (tmp_path / "disparity").mkdir()
    pfm = np.full((HEIGHT, WIDTH), 2.5, np.float32)
    pfm[0, 0] = np.inf
    write_pfm(tmp_path / "disparity/a.pfm", pfm)
    write_kitti_disparity(tmp_path / "disparity/b.png", np.full((HEIGHT, WIDTH), 7.75))
    dataset = StereoFolder(tmp_path, max_disparity=16)
    assert dataset.names == ["a", "b", "c"]
    first, second, third = dataset[0], dataset[1], dataset[2]
    assert first.name == f"{tmp_path.name}/a" and first.max_disparity == 16
    assert not first.valid_mask[0, 0, 0] and int(first.valid_mask.sum()) == HEIGHT * WIDTH - 1
    assert float(first.disparity[0, 0, 0]) == 0.0 and float(first.disparity[0, 1, 1]) == 2.5
    assert float(second.disparity.min()) == 7.75 and bool(second.valid_mask.all())
    assert third.disparity is None and third.valid_mask is None
    assert third.left.shape == (3, HEIGHT, WIDTH)


def test_8_bit_disparity_needs_a_scale(tmp_path):
    _rgb(tmp_path / "left/a", 0)
    _rgb(tmp_path / "right/a", 1)
    (tmp_path / "disparity").mkdir()
    Image.fromarray(np.full((HEIGHT, WIDTH), 12, np.uint8)).save(tmp_path / "disparity/a.png")
    with pytest.raises(InputError, match="8-bit disparity PNG whose scale is unknown"):
        StereoFolder(tmp_path)[0]
    np.testing.assert_allclose(StereoFolder(tmp_path, disparity_scale=4)[0].disparity, 3.0)


def test_scene_flow_sample_layout_is_detected(tmp_path):
    _rgb(tmp_path / "images/left/0", 0)
    _rgb(tmp_path / "images/right/0", 1)
    (tmp_path / "disparity/left").mkdir(parents=True)
    (tmp_path / "disparity/right").mkdir(parents=True)
    write_pfm(tmp_path / "disparity/left/0.pfm", np.full((HEIGHT, WIDTH), 4.0, np.float32))
    write_pfm(tmp_path / "disparity/right/0.pfm", np.full((HEIGHT, WIDTH), 9.0, np.float32))
    sample = StereoFolder(tmp_path)[0]
    np.testing.assert_array_equal(sample.disparity.numpy(), 4.0)  # left-referenced GT
    explicit = StereoFolder(
        tmp_path, left_dir="images/left", right_dir="images/right", disparity_dir="disparity/left"
    )
    assert explicit.names == ["0"]


def test_wrong_root_and_missing_right_view(tmp_path):
    (tmp_path / "lefts").mkdir()
    with pytest.raises(
        InputError,
        match=r"expected .*/left and .*/right with NAME.png\|jpg images for a stereo "
        "folder; found folders: lefts",
    ):
        StereoFolder(tmp_path)
    (tmp_path / "left").mkdir()
    (tmp_path / "right").mkdir()
    with pytest.raises(InputError, match="expected images NAME.png|jpg in .*left.*is empty"):
        StereoFolder(tmp_path)
    _rgb(tmp_path / "left/x", 0)
    with pytest.raises(InputError, match=r"expected a right view .*right/x.png\|jpg for"):
        StereoFolder(tmp_path)


def test_split_file(tmp_path):
    for name in ("a", "b", "c"):
        _rgb(tmp_path / "left" / name, 0)
        _rgb(tmp_path / "right" / name, 1)
    (tmp_path / "split.txt").write_text("c\na\n")
    assert StereoFolder(tmp_path, split=tmp_path / "split.txt").names == ["a", "c"]
    with pytest.raises(InputError, match="stereo folder has no predefined 'val' split"):
        StereoFolder(tmp_path, split="val")


def _mask(path, mask):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mask.astype(np.uint8) * 255).save(path)


def test_left_right_masks_are_read_with_each_pair_and_cropped_with_it(tmp_path):
    from crfstereo.data import crop

    for name, seed in (("a", 0), ("b", 2)):
        _rgb(tmp_path / f"left/{name}", seed)
        _rgb(tmp_path / f"right/{name}", seed + 1)
    masks = {"a": np.eye(HEIGHT, WIDTH, dtype=bool), "b": np.ones((HEIGHT, WIDTH), bool)}
    for name, mask in masks.items():
        _mask(tmp_path / f"lr_mask/{name}.png", mask)
    dataset = StereoFolder(tmp_path, left_right_mask_dir="lr_mask")
    assert dataset.problems == {}
    first = dataset[0]
    assert first.left_right_mask.dtype == torch.bool and first.left_right_mask.shape == (1, 3, 4)
    assert np.array_equal(first.left_right_mask[0].numpy(), masks["a"])
    cut = crop(first, 1, 1, 2, 3)
    assert np.array_equal(cut.left_right_mask[0].numpy(), masks["a"][1:3, 1:4])
    assert StereoFolder(tmp_path)[0].left_right_mask is None  # only when asked


def test_a_missing_or_misfit_left_right_mask_is_named(tmp_path):
    for name, seed in (("a", 0), ("b", 2)):
        _rgb(tmp_path / f"left/{name}", seed)
        _rgb(tmp_path / f"right/{name}", seed + 1)
    _mask(tmp_path / "lr_mask/a.png", np.ones((HEIGHT + 1, WIDTH), bool))
    dataset = StereoFolder(tmp_path, left_right_mask_dir="lr_mask")
    problem = dataset.problems[f"{tmp_path.name}/b"]
    assert "lr_mask/b.png" in problem and "--lr-mask-tolerance" in problem
    with pytest.raises(InputError, match="left-right mask of the image size"):
        dataset[0]
    with pytest.raises(InputError, match="lr_mask/b.png"):
        dataset[1]
