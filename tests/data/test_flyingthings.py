"""FlyingThings3D reader on fake trees in tmp_path."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from crfstereo.data import FlyingThings3D
from crfstereo.errors import InputError
from crfstereo.io import write_pfm

HEIGHT, WIDTH = 3, 5


def _pair(root, passes, subset, letter, sequence, frame, seed, *, disparity=True):
    rng = np.random.default_rng(seed)
    for view in ("left", "right"):
        folder = root / passes / subset / letter / sequence / view
        folder.mkdir(parents=True, exist_ok=True)
        pixels = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / f"{frame}.png")
    values = (rng.random((HEIGHT, WIDTH)) * 50).astype(np.float32)
    if disparity:
        folder = root / "disparity" / subset / letter / sequence / "left"
        folder.mkdir(parents=True, exist_ok=True)
        write_pfm(folder / f"{frame}.pfm", values, little_endian=seed % 2 == 0)
    return values


def test_reads_pairs_across_letters_with_missing_letter(tmp_path):
    first = _pair(tmp_path, "frames_cleanpass", "TRAIN", "A", "0000", "0006", 0)
    _pair(tmp_path, "frames_cleanpass", "TRAIN", "B", "0749", "0015", 1)
    _pair(tmp_path, "frames_cleanpass", "TRAIN", "B", "0749", "0016", 2)
    dataset = FlyingThings3D(tmp_path)  # no letter C: fine
    assert dataset.names == ["TRAIN/A/0000/0006", "TRAIN/B/0749/0015", "TRAIN/B/0749/0016"]
    sample = dataset[0]
    assert sample.name == "flyingthings3d/TRAIN/A/0000/0006" and sample.max_disparity == 256
    assert sample.left.shape == (3, HEIGHT, WIDTH) and sample.disparity.shape == (1, HEIGHT, WIDTH)
    np.testing.assert_array_equal(sample.disparity[0].numpy(), first)
    assert bool(sample.valid_mask.all()) and sample.nonoccluded_mask is None
    assert FlyingThings3D(tmp_path, letters=("B",)).names == dataset.names[1:]


def test_final_pass_test_subset_and_split(tmp_path):
    for index in range(6):
        _pair(tmp_path, "frames_finalpass", "TEST", "C", f"{index:04d}", "0006", index)
    dataset = FlyingThings3D(tmp_path, passes="final", subset="TEST")
    assert len(dataset) == 6 and dataset.names[0] == "TEST/C/0000/0006"
    val = FlyingThings3D(tmp_path, passes="final", subset="TEST", split="val")
    train = FlyingThings3D(tmp_path, passes="final", subset="TEST", split="train")
    assert len(val) == 2 and len(train) == 4 and not set(val.names) & set(train.names)


def test_wrong_roots_and_missing_files(tmp_path):
    (tmp_path / "frames_cleanpass").mkdir()
    with pytest.raises(
        InputError,
        match="expected .*frames_cleanpass/TRAIN and .*disparity/TRAIN for "
        "FlyingThings3D.*found folders: frames_cleanpass",
    ):
        FlyingThings3D(tmp_path)
    _pair(tmp_path, "frames_cleanpass", "TRAIN", "A", "0000", "0006", 0, disparity=False)
    (tmp_path / "disparity" / "TRAIN").mkdir(parents=True)
    with pytest.raises(InputError, match="expected ground truth .*0000/left/0006.pfm"):
        FlyingThings3D(tmp_path)
    with pytest.raises(InputError, match=r"expected .*TRAIN/\{C\}/NNNN/\{left,right\}/FFFF.png"):
        FlyingThings3D(tmp_path, letters=("C",))
    with pytest.raises(InputError, match="frames_finalpass"):
        FlyingThings3D(tmp_path, passes="final")
    with pytest.raises(InputError, match="expected passes 'clean' or 'final'"):
        FlyingThings3D(tmp_path, passes="cleanpass")
    with pytest.raises(InputError, match="expected subset 'TRAIN' or 'TEST'"):
        FlyingThings3D(tmp_path, subset="train")
