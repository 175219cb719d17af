"""Middlebury 2014 (MiddEval3) and 2001 / 2003 / 2005 / 2006 readers on fake trees."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from crfstereo.data import Middlebury2014, MiddleburyClassic
from crfstereo.data.middlebury import read_calibration
from crfstereo.errors import InputError
from crfstereo.io import write_pfm

HEIGHT, WIDTH = 4, 5


def _rgb(path, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(seed).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path)


def make_2014_scene(folder, seed=0, *, ndisp=70, gt=True, mask=True):
    _rgb(folder / "im0.png", seed)
    _rgb(folder / "im1.png", seed + 1)
    if ndisp is not None:
        (folder / "calib.txt").write_text(f"cam0=[1 0 2; 0 1 3; 0 0 1]\nndisp={ndisp}\nvmin=7\n")
    disparity = (np.random.default_rng(seed).random((HEIGHT, WIDTH)) * 60).astype(np.float32)
    disparity[0, 0] = np.inf
    if gt:
        write_pfm(folder / "disp0GT.pfm", disparity)
    occlusion = np.full((HEIGHT, WIDTH), 255, np.uint8)
    occlusion[1, :2] = 128
    occlusion[0, 0] = 0
    if mask:
        Image.fromarray(occlusion).save(folder / "mask0nocc.png")
    return disparity, occlusion


def test_2014_scene_folder_parent(tmp_path):
    disparity, occlusion = make_2014_scene(tmp_path / "trainingQ" / "Motorcycle")
    make_2014_scene(tmp_path / "trainingQ" / "Adirondack", seed=5, ndisp=None, mask=False)
    dataset = Middlebury2014(tmp_path / "trainingQ")
    assert dataset.names == ["Adirondack", "Motorcycle"]
    sample = dataset[1]
    assert sample.name == "middlebury2014/trainingQ/Motorcycle" and sample.max_disparity == 70
    valid = np.isfinite(disparity)
    np.testing.assert_array_equal(sample.valid_mask[0].numpy(), valid)
    np.testing.assert_array_equal(sample.disparity[0].numpy(), np.where(valid, disparity, 0))
    np.testing.assert_array_equal(sample.nonoccluded_mask[0].numpy(), occlusion == 255)
    other = dataset[0]
    assert other.max_disparity is None and other.nonoccluded_mask is None
    assert Middlebury2014(tmp_path / "trainingQ", max_disparity=100)[1].max_disparity == 100


def test_2014_grand_parent_picks_resolution_and_scene_itself(tmp_path):
    make_2014_scene(tmp_path / "trainingH" / "Motorcycle", ndisp=140)
    make_2014_scene(tmp_path / "trainingQ" / "Motorcycle", ndisp=70)
    dataset = Middlebury2014(tmp_path)
    assert dataset.scene_root == tmp_path / "trainingQ" and "trainingQ" in repr(dataset)
    assert Middlebury2014(tmp_path, resolution="H")[0].max_disparity == 140
    single = Middlebury2014(tmp_path / "trainingH" / "Motorcycle")
    assert len(single) == 1 and single[0].name == "middlebury2014/trainingH/Motorcycle"


def test_2014_test_scene_without_gt(tmp_path):
    make_2014_scene(tmp_path / "testQ" / "Australia", gt=False, mask=False)
    sample = Middlebury2014(tmp_path, subset="test")[0]
    assert sample.disparity is None and sample.max_disparity == 70


def test_2014_wrong_roots(tmp_path):
    (tmp_path / "trainingQ" / "Motorcycle").mkdir(parents=True)
    (tmp_path / "trainingQ" / "Motorcycle" / "im0.png").write_bytes(b"")
    with pytest.raises(
        InputError,
        match=r"expected scene folders with im0.png and im1.png in .* or in "
        r".*training\{Q,H,F\} for Middlebury 2014; found folders: trainingQ",
    ):
        Middlebury2014(tmp_path)
    with pytest.raises(InputError, match="trainingF"):
        Middlebury2014(tmp_path, resolution="F")
    with pytest.raises(InputError, match="expected resolution 'F', 'H' or 'Q'"):
        Middlebury2014(tmp_path, resolution="half")
    with pytest.raises(InputError, match="does not exist"):
        Middlebury2014(tmp_path / "nowhere")


def test_2014_bad_calibration(tmp_path):
    make_2014_scene(tmp_path / "Motorcycle")
    (tmp_path / "Motorcycle" / "calib.txt").write_text("ndisp=seventy\n")
    with pytest.raises(InputError, match="ndisp=<integer>.*calib.txt.*'seventy'"):
        Middlebury2014(tmp_path)
    (tmp_path / "Motorcycle" / "calib.txt").write_text("width=5\nndisp = 64\n")
    assert read_calibration(tmp_path / "Motorcycle" / "calib.txt")["ndisp"] == "64"
    assert Middlebury2014(tmp_path)[0].max_disparity == 64


def _classic_scene(folder, left, right, ground, values, seed=0):
    _rgb(folder / left, seed)
    _rgb(folder / right, seed + 1)
    if ground:
        Image.fromarray(values).save(folder / ground)


@pytest.mark.parametrize(
    ("year", "names", "scale", "max_disparity"),
    [
        (2001, ("left.png", "right.png", "ground.png"), 8, 32),
        (2001, ("im2.ppm", "im6.ppm", "disp2.pgm"), 8, 32),
        (2003, ("im2.png", "im6.png", "disp2.png"), 4, 64),
        (2005, ("view1.png", "view5.png", "disp1.png"), 3, 96),
        (2006, ("view1.png", "view5.png", "disp1.png"), 3, 96),
    ],
)
def test_classic_layouts_and_scales(tmp_path, year, names, scale, max_disparity):
    values = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)
    values[0, :3] = 0
    _classic_scene(tmp_path / "cones", *names, values)
    _classic_scene(tmp_path / "teddy", *names, values, seed=3)
    dataset = MiddleburyClassic(tmp_path, year=year)
    assert dataset.names == ["cones", "teddy"]
    sample = dataset[0]
    assert sample.name == f"middlebury{year}/cones" and sample.max_disparity == max_disparity
    np.testing.assert_array_equal(sample.valid_mask[0].numpy(), values > 0)
    np.testing.assert_allclose(sample.disparity[0].numpy(), values / scale, rtol=1e-6)
    single = MiddleburyClassic(tmp_path / "teddy", year=year)
    assert single.names == ["teddy"]


def test_classic_scale_override_and_missing_gt(tmp_path):
    values = np.full((HEIGHT, WIDTH), 10, np.uint8)
    _classic_scene(tmp_path / "Art", "view1.png", "view5.png", "disp1.png", values)
    _classic_scene(tmp_path / "Books", "view1.png", "view5.png", None, values)
    half = MiddleburyClassic(tmp_path, year=2005, scale=2)
    assert half.max_disparity == 144  # 96 at third size -> 96 * 3 / 2
    np.testing.assert_allclose(half[0].disparity.numpy(), 5.0)
    assert half[1].disparity is None
    assert MiddleburyClassic(tmp_path, year=2005, max_disparity=50)[0].max_disparity == 50


def test_classic_wrong_roots_and_options(tmp_path):
    (tmp_path / "cones").mkdir()
    (tmp_path / "cones" / "readme.txt").write_text("x")
    with pytest.raises(
        InputError,
        match=r"expected scene folders with im2.png \(left\), im6.png \(right\).*"
        "Middlebury 2003; found folders: cones",
    ):
        MiddleburyClassic(tmp_path, year=2003)
    _rgb(tmp_path / "cones" / "im2.png", 0)
    with pytest.raises(InputError, match=r"expected a right view .*cones/im6.png"):
        MiddleburyClassic(tmp_path, year=2003)
    with pytest.raises(InputError, match=r"expected a Middlebury year in \[2001, 2003, 2005"):
        MiddleburyClassic(tmp_path, year=2014)
    with pytest.raises(InputError, match="positive GT scale"):
        MiddleburyClassic(tmp_path, year=2003, scale=0)


def test_2014_samples_carry_the_calibration_of_calib_txt(tmp_path):
    make_2014_scene(tmp_path / "Motorcycle")
    assert Middlebury2014(tmp_path)[0].calibration is None  # cam0 but no baseline: no geometry
    (tmp_path / "Motorcycle" / "calib.txt").write_text(
        "cam0=[999.421 0 2; 0 999.421 1.5; 0 0 1]\ncam1=[999.421 0 34.778; 0 999.421 1.5; 0 0 1]\n"
        f"doffs=32.778\nbaseline=193.001\nwidth={WIDTH}\nheight={HEIGHT}\nndisp=70\n"
    )
    calibration = Middlebury2014(tmp_path)[0].calibration
    assert calibration.focal_length == 999.421 and calibration.baseline == pytest.approx(0.193001)
    assert (calibration.cx, calibration.cy, calibration.doffs) == (2.0, 1.5, 32.778)


def test_classic_pair_missing_its_right_view_fails_alone(tmp_path):
    for scene, seed in (("cones", 0), ("teddy", 2)):
        _rgb(tmp_path / scene / "im2.png", seed)
        _rgb(tmp_path / scene / "im6.png", seed + 1)
    (tmp_path / "teddy" / "im6.png").unlink()
    dataset = MiddleburyClassic(tmp_path, year=2003)
    assert dataset[0].name == "middlebury2003/cones"
    with pytest.raises(InputError, match=r"expected a right view .*teddy/im6.png"):
        dataset[1]
