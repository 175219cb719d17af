"""MixtureDataset: deterministic by index, weights honoured, bad arguments refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crfstereo.data import MixtureDataset
from crfstereo.errors import InputError


class _Named(torch.utils.data.Dataset):
    def __init__(self, prefix: str, length: int) -> None:
        self.prefix, self.length = prefix, length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> str:
        return f"{self.prefix}{index}"


def test_items_depend_on_the_index_only():
    parts = [_Named("a", 5), _Named("b", 1000)]
    mixture = MixtureDataset(parts, [1, 3], length=50, seed=7)
    forward = [mixture[index] for index in range(50)]
    backward = [mixture[index] for index in reversed(range(50))][::-1]
    assert forward == backward
    other_seed = [MixtureDataset(parts, [1, 3], length=50, seed=8)[i] for i in range(50)]
    assert other_seed != forward


def test_each_epoch_draws_new_items_and_an_epoch_repeats_exactly():
    mixture = MixtureDataset([_Named("a", 10**9)], [1.0], length=20, seed=3)
    first = [mixture[index] for index in range(20)]
    mixture.set_epoch(1)
    second = [mixture[index] for index in range(20)]
    assert not set(first) & set(second)  # a stream of 10^9 items: no repeat across epochs
    mixture.set_epoch(0)
    assert [mixture[index] for index in range(20)] == first


def test_the_training_loop_passes_the_epoch_to_the_dataset():
    from crfstereo.training.loop import _CroppedDataset

    mixture = MixtureDataset([_Named("a", 10**9)], [1.0], length=4, seed=3)
    cropped = _CroppedDataset(mixture, crop=None, seed=0)
    cropped.set_epoch(5)
    assert mixture.epoch == 5 and cropped[0] == mixture[0]


def test_weights_set_the_share_of_each_part_not_its_length():
    mixture = MixtureDataset([_Named("a", 3), _Named("b", 10**9)], [0.5, 0.5], length=2000)
    share = np.mean([mixture.source(index)[0] == 0 for index in range(2000)])
    assert share == pytest.approx(0.5, abs=0.05)
    assert {mixture[index] for index in range(200) if mixture.source(index)[0] == 0} == {
        "a0",
        "a1",
        "a2",
    }


def test_zero_weight_parts_are_never_drawn():
    mixture = MixtureDataset([_Named("a", 3), _Named("b", 3)], [0.0, 1.0], length=100)
    assert all(mixture.source(index)[0] == 1 for index in range(100))
    with pytest.raises(IndexError, match="out of range"):
        mixture.source(100)


@pytest.mark.parametrize(
    ("parts", "weights", "length", "message"),
    [
        ([_Named("a", 1)], [1, 2], 3, "one weight per part"),
        ([_Named("a", 1)], [-1], 3, "non-negative weights"),
        ([_Named("a", 1)], [0], 3, "positive sum"),
        ([_Named("a", 0)], [1], 3, "non-empty parts"),
        ([_Named("a", 1)], [1], 0, "positive integer length"),
    ],
)
def test_bad_arguments(parts, weights, length, message):
    with pytest.raises(InputError, match=message):
        MixtureDataset(parts, weights, length=length)
