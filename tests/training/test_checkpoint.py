from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from torch import nn

from crfstereo.errors import InputError
from crfstereo.training import (
    capture_rng_state,
    copy_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
    unwrap_model,
)


def test_save_load_round_trip(tmp_path):
    model = nn.Linear(3, 2)
    state = {"model": model.state_dict(), "epoch": 3, "config": {"crop": (4, 5)}, "log": []}
    path = save_checkpoint(tmp_path / "sub" / "checkpoint.pt", state)
    loaded = load_checkpoint(path)
    assert loaded["epoch"] == 3 and loaded["config"] == {"crop": (4, 5)}
    for key, value in model.state_dict().items():
        assert torch.equal(loaded["model"][key], value)
    # Only the final file remains: no temporary files left next to it.
    assert sorted(os.listdir(path.parent)) == ["checkpoint.pt"]


def test_failed_write_keeps_previous_checkpoint(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "checkpoint.pt", {"epoch": 1})

    def broken_save(state, stream):
        stream.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"epoch": 2})
    monkeypatch.undo()
    assert load_checkpoint(path)["epoch"] == 1
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt"]


def test_missing_checkpoint_names_file(tmp_path):
    with pytest.raises(InputError, match="nothing.pt"):
        load_checkpoint(tmp_path / "nothing.pt")


def test_corrupt_checkpoint_names_file(tmp_path):
    path = save_checkpoint(tmp_path / "checkpoint.pt", {"weights": torch.ones(1000)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="unreadable.*checkpoint.pt|checkpoint.pt.*unreadable"):
        load_checkpoint(path)


def test_non_dict_state_rejected(tmp_path):
    with pytest.raises(InputError, match="expected a dict"):
        save_checkpoint(tmp_path / "x.pt", [1, 2])


def test_rng_state_round_trip_through_file(tmp_path):
    import random

    torch.manual_seed(1)
    np.random.seed(2)  # noqa: NPY002
    random.seed(3)
    save_checkpoint(tmp_path / "rng.pt", {"rng": capture_rng_state()})
    expected = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    torch.rand(10)
    restore_rng_state(load_checkpoint(tmp_path / "rng.pt")["rng"])
    actual = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    assert torch.equal(expected[0], actual[0])
    np.testing.assert_array_equal(expected[1], actual[1])
    assert expected[2] == actual[2]


def test_unwrap_model_strips_wrappers():
    model = nn.Linear(2, 2)
    assert unwrap_model(nn.DataParallel(model)) is model
    assert unwrap_model(model) is model
    assert not any(key.startswith("module.") for key in unwrap_model(model).state_dict())


def test_copy_survives_replacing_the_source(tmp_path):
    source = save_checkpoint(tmp_path / "checkpoint.pt", {"epoch": 1})
    copy_checkpoint(source, tmp_path / "last.pt")
    save_checkpoint(source, {"epoch": 2})
    assert load_checkpoint(tmp_path / "last.pt")["epoch"] == 1
    assert load_checkpoint(source)["epoch"] == 2
    copy_checkpoint(source, tmp_path / "last.pt")  # overwrite an existing copy
    assert load_checkpoint(tmp_path / "last.pt")["epoch"] == 2
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt", "last.pt"]
