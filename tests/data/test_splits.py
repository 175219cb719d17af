"""Seeded splits, the paper's split sizes, split files."""

from __future__ import annotations

import pytest

from crfstereo.data import (
    flyingthings3d_split,
    kitti_split,
    make_split,
    read_split_file,
    write_split_file,
)
from crfstereo.data.splits import paper_num_val, select_split
from crfstereo.errors import InputError

KITTI_NAMES = [f"{index:06d}_10" for index in range(200)]


def test_paper_sizes():
    train, val = kitti_split(KITTI_NAMES)
    assert len(val) == 40 and len(train) == 160
    assert sorted(train + val) == KITTI_NAMES
    names = [f"TRAIN/A/{index:04d}/0006" for index in range(2000)]
    train, val = flyingthings3d_split(names)
    assert len(val) == 100 and len(train) == 1900 and not set(train) & set(val)
    # small sets: a fifth, rounded up
    assert [paper_num_val(n, 40) for n in (1, 2, 5, 6, 194, 200, 1000)] == [1, 1, 1, 2, 39, 40, 40]
    assert len(kitti_split(KITTI_NAMES[:2])[1]) == 1


def test_seeded_and_order_independent():
    _, val = make_split(KITTI_NAMES, num_val=40, seed=3)
    assert make_split(list(reversed(KITTI_NAMES)), num_val=40, seed=3)[1] == val
    assert make_split(KITTI_NAMES, num_val=40, seed=4)[1] != val
    # adding pairs never moves an existing training pair into validation at the same val size
    grown = KITTI_NAMES + [f"{index:06d}_10" for index in range(200, 210)]
    grown_train, grown_val = make_split(grown, num_val=40, seed=3)
    assert set(grown_val) - set(val) <= set(grown) - set(KITTI_NAMES)


def test_make_split_bad_input():
    with pytest.raises(InputError, match=r"expected 0 <= num_val <= 2.*got 3"):
        make_split(["a", "b"], num_val=3)
    with pytest.raises(InputError, match="distinct pair names"):
        make_split(["a", "a"], num_val=1)
    assert make_split(["a", "b"], num_val=0) == (["a", "b"], [])


def test_split_file_round_trip(tmp_path):
    _, val = kitti_split(KITTI_NAMES)
    write_split_file(tmp_path / "val.txt", val, header="KITTI 2015 validation\nseed 0")
    text = (tmp_path / "val.txt").read_text()
    assert text.startswith("# KITTI 2015 validation\n# seed 0\n")
    assert read_split_file(tmp_path / "val.txt") == val
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    with pytest.raises(InputError, match="expected pair names .*empty.txt"):
        read_split_file(tmp_path / "empty.txt")
    with pytest.raises(InputError, match="cannot read split file"):
        read_split_file(tmp_path / "missing.txt")


def test_select_split_keeps_dataset_order_and_prefixes(tmp_path):
    (tmp_path / "s.txt").write_text("x/b  # comment\nc\n")
    assert select_split(["c", "a", "b"], tmp_path / "s.txt") == ["c", "b"]
    assert select_split(["c", "a"], "all") == ["c", "a"]
