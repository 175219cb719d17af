"""KITTI 2015 / 2012 readers on fake trees in tmp_path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.data import KITTI2012, KITTI2015, StereoSample, collate_samples
from crfstereo.errors import InputError
from crfstereo.io import write_kitti_disparity

HEIGHT, WIDTH = 4, 6


def _image(path, seed, grey=False):
    path.parent.mkdir(parents=True, exist_ok=True)
    shape = (HEIGHT, WIDTH) if grey else (HEIGHT, WIDTH, 3)
    Image.fromarray(np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)).save(path)


def _disparity(path, seed, density=0.5):
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    disparity = rng.integers(1, 100 * 256, (HEIGHT, WIDTH)) / 256.0
    valid = rng.random((HEIGHT, WIDTH)) < density
    write_kitti_disparity(path, disparity, valid)
    return np.where(valid, disparity, 0).astype(np.float32), valid


def make_kitti2015(root, num_pairs=3, *, noc=True):
    truth = {}
    for index in range(num_pairs):
        stem = f"{index:06d}_10"
        _image(root / "training/image_2" / f"{stem}.png", index)
        _image(root / "training/image_3" / f"{stem}.png", 100 + index)
        _image(root / "training/image_2" / f"{index:06d}_11.png", 200 + index)  # no GT: ignored
        occ = _disparity(root / "training/disp_occ_0" / f"{stem}.png", index, 0.6)
        noc_truth = None
        if noc:
            noc_truth = _disparity(root / "training/disp_noc_0" / f"{stem}.png", 50 + index, 0.4)
        truth[stem] = (occ, noc_truth)
    return truth


def test_kitti2015_samples(tmp_path):
    truth = make_kitti2015(tmp_path)
    dataset = KITTI2015(tmp_path)
    assert len(dataset) == 3 and dataset.names == ["000000_10", "000001_10", "000002_10"]
    sample = dataset[1]
    assert isinstance(sample, StereoSample)
    assert sample.name == "kitti2015/000001_10" and sample.max_disparity == 228
    assert sample.left.shape == sample.right.shape == (3, HEIGHT, WIDTH)
    assert sample.left.dtype == torch.float32 and 0 <= sample.left.min() <= sample.left.max() <= 1
    expected_left = np.asarray(Image.open(tmp_path / "training/image_2/000001_10.png")) / 255.0
    torch.testing.assert_close(sample.left, torch.tensor(expected_left.transpose(2, 0, 1)).float())
    (occ, occ_valid), (_, noc_valid) = truth["000001_10"]
    assert sample.disparity.shape == sample.valid_mask.shape == (1, HEIGHT, WIDTH)
    assert sample.valid_mask.dtype == torch.bool
    np.testing.assert_array_equal(sample.disparity[0].numpy(), occ)
    np.testing.assert_array_equal(sample.valid_mask[0].numpy(), occ_valid)
    np.testing.assert_array_equal(sample.nonoccluded_mask[0].numpy(), noc_valid & occ_valid)
    batch = collate_samples([dataset[0], dataset[2]])
    assert batch["left"].shape == (2, 3, HEIGHT, WIDTH)
    assert batch["name"] == ["kitti2015/000000_10", "kitti2015/000002_10"]


def test_kitti2015_root_may_be_the_training_folder_and_noc_option(tmp_path):
    truth = make_kitti2015(tmp_path, 1)
    dataset = KITTI2015(tmp_path / "training", occlusion="noc")
    (_, _), (noc, noc_valid) = truth["000000_10"]
    np.testing.assert_array_equal(dataset[0].disparity[0].numpy(), noc)
    np.testing.assert_array_equal(dataset[0].valid_mask[0].numpy(), noc_valid)


def test_kitti2015_without_noc_has_no_nonoccluded_mask(tmp_path):
    make_kitti2015(tmp_path, 1, noc=False)
    assert KITTI2015(tmp_path)[0].nonoccluded_mask is None
    with pytest.raises(InputError, match="disp_noc_0 for KITTI 2015 with occlusion='noc'"):
        KITTI2015(tmp_path, occlusion="noc")


def test_kitti2015_paper_split_and_split_file(tmp_path):
    make_kitti2015(tmp_path, 5)
    train, val = KITTI2015(tmp_path, split="train"), KITTI2015(tmp_path, split="val")
    assert len(val) == 1 and len(train) == 4  # ceil(20 % of 5)
    assert set(train.names) | set(val.names) == set(KITTI2015(tmp_path).names)
    assert KITTI2015(tmp_path, split="val", seed=0).names == val.names
    (tmp_path / "mine.txt").write_text("# my pairs\nkitti2015/000003_10\n000001_10\n")
    assert KITTI2015(tmp_path, split=tmp_path / "mine.txt").names == ["000001_10", "000003_10"]
    (tmp_path / "bad.txt").write_text("000009_10\n")
    with pytest.raises(InputError, match="names 1 pairs not found in KITTI 2015: 000009_10"):
        KITTI2015(tmp_path, split=tmp_path / "bad.txt")
    with pytest.raises(InputError, match="expected split 'all', 'train', 'val' or a split file"):
        KITTI2015(tmp_path, split="validation")


def test_kitti2015_wrong_roots(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with pytest.raises(
        InputError,
        match=r"expected .*/training/image_2 with \*_10.png for KITTI 2015; "
        r"found folders: a, b",
    ):
        KITTI2015(tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        KITTI2015(tmp_path / "nowhere")
    (tmp_path / "training/image_2").mkdir(parents=True)
    with pytest.raises(InputError, match=r"image_2 with \*_10.png.*is empty"):
        KITTI2015(tmp_path)


def test_kitti2015_missing_files(tmp_path):
    make_kitti2015(tmp_path, 2)
    (tmp_path / "training/disp_occ_0/000001_10.png").unlink()
    dataset = KITTI2015(tmp_path)  # one bad pair: indexed, and refused when it is loaded
    assert len(dataset) == 2 and dataset[0].name == "kitti2015/000000_10"
    assert list(dataset.problems) == ["kitti2015/000001_10"]
    with pytest.raises(InputError, match="expected ground truth .*disp_occ_0/000001_10.png"):
        dataset[1]
    (tmp_path / "training/image_3/000000_10.png").unlink()  # no pair left: refused at once
    with pytest.raises(InputError, match="expected the right view .*image_3/000000_10.png"):
        KITTI2015(tmp_path)


def test_kitti2015_missing_ground_truth_folder_and_testing_subset(tmp_path):
    _image(tmp_path / "training/image_2/000000_10.png", 0)
    _image(tmp_path / "training/image_3/000000_10.png", 1)
    with pytest.raises(InputError, match="expected ground truth .*disp_occ_0.*subset='testing'"):
        KITTI2015(tmp_path)
    _image(tmp_path / "testing/image_2/000000_10.png", 0)
    _image(tmp_path / "testing/image_3/000000_10.png", 1)
    sample = KITTI2015(tmp_path, subset="testing")[0]
    assert sample.disparity is None and sample.valid_mask is None


def test_kitti2015_bad_options(tmp_path):
    make_kitti2015(tmp_path, 1)
    with pytest.raises(InputError, match="expected occlusion 'occ'.*got 'all'"):
        KITTI2015(tmp_path, occlusion="all")
    with pytest.raises(InputError, match="expected subset 'training' or 'testing'"):
        KITTI2015(tmp_path, subset="train")


def test_kitti2015_size_mismatch_is_reported(tmp_path):
    make_kitti2015(tmp_path, 1)
    Image.new("RGB", (WIDTH + 1, HEIGHT)).save(tmp_path / "training/image_3/000000_10.png")
    with pytest.raises(InputError, match="left and right images of one size"):
        KITTI2015(tmp_path)[0]


def test_kitti2012_colour_and_grey(tmp_path):
    for index in range(2):
        stem = f"{index:06d}_10"
        _image(tmp_path / "training/colored_0" / f"{stem}.png", index)
        _image(tmp_path / "training/colored_1" / f"{stem}.png", 10 + index)
        _image(tmp_path / "training/image_0" / f"{stem}.png", index, grey=True)
        _image(tmp_path / "training/image_1" / f"{stem}.png", 10 + index, grey=True)
        _disparity(tmp_path / "training/disp_occ" / f"{stem}.png", index)
    colour = KITTI2012(tmp_path)
    assert colour.color and len(colour) == 2 and colour[0].name == "kitti2012/000000_10"
    assert not torch.equal(colour[0].left[0], colour[0].left[1])
    grey = KITTI2012(tmp_path, color=False)[0]
    assert grey.left.shape == (3, HEIGHT, WIDTH)
    torch.testing.assert_close(grey.left[0], grey.left[2])
    assert grey.nonoccluded_mask is None


def test_kitti2012_grey_only_tree_and_wrong_root(tmp_path):
    _image(tmp_path / "training/image_0/000000_10.png", 0, grey=True)
    _image(tmp_path / "training/image_1/000000_10.png", 1, grey=True)
    _disparity(tmp_path / "training/disp_occ/000000_10.png", 0)
    assert KITTI2012(tmp_path).color is False
    with pytest.raises(InputError, match=r"expected .*training/colored_0 .*KITTI 2012"):
        KITTI2012(tmp_path / "training/image_0")


def _projection(focal, cx, cy, x):
    return f"{focal} 0 {cx} {-focal * x} 0 {focal} {cy} 0 0 0 1 0"


def test_kitti_samples_carry_the_calibration_folder(tmp_path):
    make_kitti2015(tmp_path, 2)
    assert KITTI2015(tmp_path)[0].calibration is None  # no calibration archive unpacked
    folder = tmp_path / "training/calib_cam_to_cam"
    folder.mkdir()
    (folder / "000000.txt").write_text(
        f"S_rect_02: {WIDTH} {HEIGHT}\n"
        f"P_rect_02: {_projection(700.0, 2.5, 1.5, -0.06)}\n"
        f"P_rect_03: {_projection(700.0, 2.5, 1.5, 0.48)}\n"
    )
    dataset = KITTI2015(tmp_path)
    calibration = dataset[0].calibration
    assert calibration.baseline == pytest.approx(0.54) and calibration.cx == 2.5
    assert (calibration.width, calibration.height) == (WIDTH, HEIGHT)
    assert dataset[1].calibration is None  # 000001.txt is missing: no calibration, no error
    batch = collate_samples([dataset[0], dataset[1]])
    assert batch["calibration"] == [calibration, None]


def test_kitti2012_grey_views_read_the_grey_pair_of_calib(tmp_path):
    for index, folder in enumerate(("image_0", "image_1")):
        _image(tmp_path / "training" / folder / "000000_10.png", index, grey=True)
    _disparity(tmp_path / "training/disp_occ/000000_10.png", 0)
    (tmp_path / "training/calib").mkdir()
    (tmp_path / "training/calib/000000.txt").write_text(
        "".join(
            f"P{camera}: {_projection(700.0, 2.0, 1.0, x)}\n"
            for camera, x in enumerate((0.0, 0.5, -0.06, 0.48))
        )
    )
    assert KITTI2012(tmp_path)[0].calibration.baseline == pytest.approx(0.5)


def test_a_missing_right_view_is_reported_by_the_batch_commands(tmp_path, capsys):
    from crfstereo.cli import main

    make_kitti2015(tmp_path / "kitti", 2)
    (tmp_path / "kitti/training/image_3/000001_10.png").unlink()
    arguments = ["--dataset", "kitti2015", "--root", str(tmp_path / "kitti")]
    status = main(
        ["--threads", "1", "predict", *arguments, "--output-dir", str(tmp_path / "out")]
        + ["--pipeline", "census", "--max-disparity", "4", "--device", "cpu"]
    )
    error = capsys.readouterr().err
    assert status == 1
    assert "failed pair kitti2015/000001_10: expected the right view" in error
    assert (tmp_path / "out/disp_0/000000_10.png").is_file()
    status = main(["evaluate", *arguments, "--predictions", str(tmp_path / "out")])
    error = capsys.readouterr().err
    assert status == 1
    assert "skipped pair kitti2015/000001_10: expected the right view" in error
