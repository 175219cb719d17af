"""Every real pair in ../shared/data loads with the right reader, with plausible ground truth.

Sizes and GT densities are the ones stated in ``../shared/data/DATA.md``. The warping check
samples the right image at ``x - d`` (``x_right = x_left - d``) and requires a clearly smaller
photometric error than at ``x`` (zero disparity): a wrong sign, scale or row order fails it.
"""

from __future__ import annotations

import pytest
import torch

from crfstereo.data import build_dataset

pytestmark = pytest.mark.shared_data

# folder, registry name, options, pairs, (height, width), GT density range (fraction; DATA.md
# rounds to whole percent, so its bounds are widened by 0.5 %), max disparity
REAL_DATASETS = [
    ("kitti2015", "kitti2015", {}, 2, (375, 1242), (0.185, 0.235), 228),
    ("kitti2012", "kitti2012", {}, 2, (370, 1226), (0.235, 0.365), 228),
    ("middlebury2014/trainingQ", "middlebury2014", {}, 1, (497, 741), (0.9, 1.0), 70),
    ("middlebury2014", "middlebury2014", {"resolution": "Q"}, 1, (497, 741), (0.9, 1.0), 70),
    ("middlebury2003-quarter", "middlebury2003", {}, 2, (375, 450), (0.9, 1.0), 64),
    ("middlebury2005-third", "middlebury2005", {}, 3, (370, 463), (0.9, 1.0), 96),
    ("middlebury2001", "middlebury2001", {}, 1, (383, 434), (0.9, 1.0), 32),
    ("middlebury2001/venus", "middlebury2001", {}, 1, (383, 434), (0.9, 1.0), 32),
    ("flyingthings3d", "flyingthings3d", {"letters": ("A", "B")}, 2, (540, 960), (0.99, 1.0), 256),
    ("sceneflow-sample", "folder", {}, 1, (540, 960), (0.99, 1.0), None),
]


def warp_right_to_left(right: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Right image sampled at ``(y, x - d)`` with linear interpolation along the row.

    ``right``: ``(3, H, W)``; ``disparity``: ``(1, H, W)`` -> ``(3, H, W)``.
    """
    _, _, width = right.shape
    columns = torch.arange(width, dtype=torch.float32).view(1, 1, width) - disparity
    columns = columns.clamp(0, width - 1)
    left_index = columns.floor().long().clamp(max=width - 2)
    fraction = columns - left_index
    rows = right.gather(2, left_index.expand(3, -1, -1))
    rows_next = right.gather(2, (left_index + 1).expand(3, -1, -1))
    return rows * (1 - fraction) + rows_next * fraction


@pytest.mark.parametrize(
    ("folder", "name", "options", "num_pairs", "size", "density", "max_disparity"),
    REAL_DATASETS,
    ids=[entry[0] for entry in REAL_DATASETS],
)
def test_real_pairs(shared_data, folder, name, options, num_pairs, size, density, max_disparity):
    dataset = build_dataset(name, shared_data / folder, **options)
    assert len(dataset) == num_pairs
    for sample in dataset:
        assert sample.left.shape == sample.right.shape == (3, *size)
        assert 0.0 <= float(sample.left.min()) and float(sample.left.max()) <= 1.0
        assert sample.max_disparity == max_disparity
        valid = sample.valid_mask[0]
        assert density[0] <= float(valid.float().mean()) <= density[1], sample.name
        disparity = sample.disparity
        assert bool((disparity[~sample.valid_mask] == 0).all())
        assert float(disparity[sample.valid_mask].min()) >= 0.0
        if sample.max_disparity is not None:
            assert float(disparity.max()) < sample.max_disparity, sample.name
        columns = torch.arange(size[1]).view(1, -1)
        inside = valid & (columns - disparity[0] >= 0)
        warped = warp_right_to_left(sample.right, disparity)
        error = (warped - sample.left).abs().mean(0)[inside].mean()
        zero_error = (sample.right - sample.left).abs().mean(0)[inside].mean()
        assert error < 0.6 * zero_error, (sample.name, float(error), float(zero_error))


def test_kitti2015_paper_split_on_real_pairs(shared_data):
    train = build_dataset("kitti2015", shared_data / "kitti2015", split="train")
    val = build_dataset("kitti2015", shared_data / "kitti2015", split="val")
    assert len(train) == 1 and len(val) == 1
    assert sorted(train.names + val.names) == ["000000_10", "000001_10"]


def test_middlebury2014_nonoccluded_mask(shared_data):
    sample = build_dataset("middlebury2014", shared_data / "middlebury2014")[0]
    nonoccluded = sample.nonoccluded_mask
    assert bool((nonoccluded <= sample.valid_mask).all())
    assert 0.5 < float(nonoccluded.float().mean()) < float(sample.valid_mask.float().mean())
