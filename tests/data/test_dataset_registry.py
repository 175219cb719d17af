"""Dataset registry: names, options, errors."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from PIL import Image

from crfstereo.data import DATASETS, MiddleburyClassic, StereoFolder, build_dataset
from crfstereo.errors import InputError

NAMES = [
    "kitti2015",
    "kitti2012",
    "flyingthings3d",
    "middlebury2014",
    "middlebury2001",
    "middlebury2003",
    "middlebury2005",
    "middlebury2006",
    "eth3d",
    "folder",
    "synthetic",
]


def test_names():
    assert sorted(DATASETS) == sorted(NAMES)


def test_unknown_name_lists_valid_ones(tmp_path):
    with pytest.raises(InputError, match="unknown dataset 'kitti'; expected one of: kitti2015, "):
        build_dataset("kitti", tmp_path)


def test_builds_readers_with_options(tmp_path):
    for view, seed in (("left", 0), ("right", 1)):
        (tmp_path / view).mkdir()
        pixels = np.random.default_rng(seed).integers(0, 256, (3, 4, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(tmp_path / view / "a.png")
    dataset = build_dataset("folder", tmp_path, max_disparity=8)
    assert isinstance(dataset, StereoFolder) and dataset[0].max_disparity == 8
    scene = tmp_path / "scene"
    scene.mkdir()
    for name in ("im2.png", "im6.png"):
        (scene / name).write_bytes((tmp_path / "left" / "a.png").read_bytes())
    classic = build_dataset("MIDDLEBURY2003", scene)
    assert isinstance(classic, MiddleburyClassic) and classic.year == 2003
    with pytest.raises(InputError, match="unknown option.*year for dataset 'middlebury2003'"):
        build_dataset("middlebury2003", scene, year=2005)
    with pytest.raises(InputError, match="unknown option.*passes.*expected some of: split"):
        build_dataset("kitti2015", tmp_path, passes="final")
    with pytest.raises(InputError, match="needs a root folder"):
        build_dataset("kitti2015", None)
    with pytest.raises(InputError, match="for KITTI 2015"):
        build_dataset("kitti2015", tmp_path)


@pytest.mark.skipif(
    importlib.util.find_spec("crfstereo.data.synthetic") is None,
    reason="crfstereo.data.synthetic not written yet",
)
def test_synthetic_is_built_lazily_and_ignores_root():
    dataset = build_dataset(
        "synthetic", "ignored", num_samples=2, height=16, width=24, max_disparity=8, seed=0
    )
    assert len(dataset) == 2
    assert dataset[0].left.shape == (3, 16, 24)
