"""Weights: safetensors round trip, shipped registry, converters, error messages."""

from __future__ import annotations

import json

import pytest
import torch

from crfstereo.cost.mccnn import MCCNNConfig, MCCNNFast
from crfstereo.cost.weights import (
    convert_cnes_state_dict,
    list_weights,
    load_mccnn,
    read_torch7_mccnn,
    registry,
    resolve_weights,
    save_mccnn,
)
from crfstereo.errors import InputError


def test_round_trip(tmp_path):
    torch.manual_seed(0)
    network = MCCNNFast(MCCNNConfig(num_layers=3, num_features=8))
    path = tmp_path / "net.safetensors"
    digest = save_mccnn(network, path, origin={"trained": "test"})
    again = save_mccnn(network, tmp_path / "again.safetensors", origin={"trained": "test"})
    assert digest == again  # reproducible bytes
    loaded = load_mccnn(path)
    assert loaded.config == network.config
    image = torch.rand(1, 3, 9, 11)
    assert torch.equal(loaded(image), network(image))


def test_registry_lists_shipped_weights_with_metadata():
    assert list_weights("mccnn") == ["mccnn-fast-kitti2012", "mccnn-fast-middlebury"]
    for name, entry in registry().items():
        assert entry["origin"]["license"] and entry["metrics"]
        if "preset" in entry:
            from crfstereo.postprocess.presets import PRESETS

            assert entry["preset"] in PRESETS, name
        kind = entry.get("kind", "mccnn")
        if kind == "dispnet":
            from crfstereo.dispnet.train import load_dispnet

            config = load_dispnet(resolve_weights(name)).config.to_dict()
            assert json.loads(json.dumps(config)) == entry["config"]
            continue
        network = load_mccnn(name)  # verifies the sha256
        config = entry["config"]["mccnn"] if kind == "mccnn+crf" else entry["config"]
        assert network.config == MCCNNConfig.from_dict(config)
        if kind == "mccnn":
            assert entry["metrics"]["wta_bad3_percent"]
    assert load_mccnn("mccnn-fast-kitti2012").config.num_layers == 4
    assert load_mccnn("mccnn-fast-middlebury").config.num_layers == 5


def test_unknown_name_lists_valid_names():
    with pytest.raises(InputError, match="mccnn-fast-kitti2012.*mccnn-fast-middlebury"):
        load_mccnn("mccnn-fast-kitti2015")


def test_wrong_architecture_names_expected_and_actual_shapes(tmp_path):
    path = tmp_path / "wrong.safetensors"
    save_mccnn(MCCNNFast(MCCNNConfig(num_layers=2, num_features=8)), path)
    # Claim a different architecture in the metadata than the tensors have.
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as handle:
        tensors = {key: handle.get_tensor(key) for key in handle.keys()}  # noqa: SIM118
        metadata = handle.metadata()
    metadata["config"] = json.dumps(MCCNNConfig(num_layers=2, num_features=16).to_dict())
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(
        InputError, match=r"convolutions.0.weight: expected \(16, 1, 3, 3\), got \(8, 1, 3, 3\)"
    ):
        load_mccnn(path)


def test_corrupt_and_foreign_files_name_the_file(tmp_path):
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(InputError, match="corrupt.safetensors"):
        load_mccnn(corrupt)
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"weight": torch.zeros(2)}, str(foreign))
    with pytest.raises(InputError, match="foreign.safetensors.*convert"):
        load_mccnn(foreign)
    with pytest.raises(InputError, match="no such file"):
        load_mccnn(tmp_path / "missing.safetensors")


@pytest.mark.shared_data
def test_shipped_weights_equal_fresh_conversion(shared_data):
    original, options = read_torch7_mccnn(
        shared_data / "weights/mccnn-original/net_kitti_fast_-a_train_all.t7"
    )
    assert options["pi2"] == 55.72
    cnes = convert_cnes_state_dict(shared_data / "weights/mccnn-cnes/mc_cnn_fast_mb_weights.pt")
    for converted, name in ((original, "mccnn-fast-kitti2012"), (cnes, "mccnn-fast-middlebury")):
        shipped = load_mccnn(name).state_dict()
        for key, value in converted.state_dict().items():
            assert torch.equal(shipped[key], value), key
