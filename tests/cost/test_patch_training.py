"""MC-CNN patch training: sampling, hinge loss, determinism, resume, output file."""

from __future__ import annotations

import pytest
import torch

from crfstereo.cost.mccnn import MCCNNConfig
from crfstereo.cost.patch_training import (
    PatchTrainingConfig,
    hinge_loss,
    prepare_pairs,
    sample_patch_batch,
    train_mccnn,
)
from crfstereo.cost.weights import load_mccnn
from crfstereo.data.sample import StereoSample
from crfstereo.errors import InputError

SHIFT = 4


def _shifted_pair(seed: int = 0, height: int = 40, width: int = 80) -> StereoSample:
    """Random texture; left (x) == right (x - SHIFT): constant disparity SHIFT.

    The right image is the left one rolled, so both have the same mean and std (and the same
    normalised grey values).
    """
    generator = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, height // 2, width // 2, generator=generator)
    # Smooth texture (correlated over ~2 px) so that sub-pixel positive offsets stay similar.
    left = torch.nn.functional.interpolate(coarse, size=(height, width), mode="bilinear")[0]
    right = left.roll(-SHIFT, dims=-1)
    disparity = torch.full((1, height, width), float(SHIFT))
    valid = torch.ones(1, height, width, dtype=torch.bool)
    return StereoSample(left.contiguous(), right.contiguous(), disparity, valid, f"shift/{seed}")


def _tiny_config(**changes) -> PatchTrainingConfig:
    values = dict(
        network=MCCNNConfig(num_layers=2, num_features=8),
        batch_pairs=8,
        epochs=2,
        steps_per_epoch=3,
        lr_drop_epoch=1,
        checkpoint_every=2,
    )
    values.update(changes)
    return PatchTrainingConfig(**values)


def test_hinge_loss_values():
    left = torch.tensor([[1.0, 0.0]])
    assert hinge_loss(left, left, torch.tensor([[0.0, 1.0]])).item() == 0.0  # 0 - 1 + 0.2 < 0
    assert hinge_loss(left, torch.tensor([[0.0, 1.0]]), left).item() == pytest.approx(1.2)


@pytest.mark.parametrize("kind", ["kitti", "middlebury"])
def test_batch_shapes_and_positive_closer_than_negative(kind):
    config = _tiny_config(dataset_kind=kind, augment=False, batch_pairs=32)
    pairs = prepare_pairs([[_shifted_pair()]], patch_size=config.network.patch_size)
    batch = sample_patch_batch(pairs, config, torch.Generator().manual_seed(0))
    assert batch.left.shape == batch.positive.shape == batch.negative.shape == (32, 1, 5, 5)
    positive_error = (batch.left - batch.positive).abs().mean()
    negative_error = (batch.left - batch.negative).abs().mean()
    assert positive_error < 0.6 * negative_error


def test_zero_offset_positive_patch_equals_left_patch(monkeypatch):
    from crfstereo.cost import patch_training

    monkeypatch.setitem(patch_training.OFFSET_PRESETS, "middlebury", (0.0, 1.5, 6.0))
    config = _tiny_config(dataset_kind="middlebury", augment=False)
    pairs = prepare_pairs([[_shifted_pair()]], patch_size=config.network.patch_size)
    batch = sample_patch_batch(pairs, config, torch.Generator().manual_seed(1))
    assert torch.allclose(batch.left, batch.positive, atol=1e-5)


def test_sampling_is_deterministic_and_augmentation_changes_patches():
    config = _tiny_config()
    pairs = prepare_pairs([[_shifted_pair()]], patch_size=config.network.patch_size)
    first = sample_patch_batch(pairs, config, torch.Generator().manual_seed(5))
    again = sample_patch_batch(pairs, config, torch.Generator().manual_seed(5))
    assert torch.equal(first.left, again.left) and torch.equal(first.negative, again.negative)
    plain = sample_patch_batch(pairs, _tiny_config(augment=False), torch.Generator().manual_seed(5))
    assert not torch.allclose(first.left, plain.left)


def test_resume_equals_uninterrupted_run(tmp_path):
    datasets = [[_shifted_pair(0), _shifted_pair(1)]]
    config = _tiny_config()
    straight, digest = train_mccnn(
        datasets, config=config, output=tmp_path / "a/net.safetensors", progress=False
    )
    train_mccnn(
        datasets,
        config=config,
        output=tmp_path / "b/net.safetensors",
        progress=False,
        max_steps=4,
    )
    resumed, resumed_digest = train_mccnn(
        datasets,
        config=config,
        output=tmp_path / "b/net.safetensors",
        progress=False,
        resume=True,
    )
    for key, value in straight.state_dict().items():
        assert torch.allclose(resumed.state_dict()[key], value, atol=1e-6), key
    loaded = load_mccnn(tmp_path / "a/net.safetensors")
    assert loaded.config == config.network
    assert len(digest) == 64 and len(resumed_digest) == 64


def test_fine_tuning_starts_from_the_given_network(tmp_path):
    start = load_mccnn("mccnn-fast-kitti2012")
    pair = _shifted_pair(0, height=48, width=96)
    # a wrong ground truth, so that the original network's hinge loss is not zero
    pair = StereoSample(pair.left, pair.right, pair.disparity + 7, pair.valid_mask, pair.name)
    datasets = [[pair]]
    config = _tiny_config(learning_rate=1e-3)  # its 2-layer network is replaced by the start's
    tuned, _ = train_mccnn(
        datasets,
        config=config,
        output=tmp_path / "tuned.safetensors",
        progress=False,
        max_steps=1,
        initial_weights="mccnn-fast-kitti2012",
    )
    assert tuned.config == start.config
    changes = [
        (tuned.state_dict()[key] - value).abs().max().item()
        for key, value in start.state_dict().items()
    ]
    # one SGD step of rate 1e-3 moves the original weights a little, and not to random ones
    assert 0 < max(changes) < 0.05
    assert load_mccnn(tmp_path / "tuned.safetensors").config == start.config


def test_training_lowers_the_loss(tmp_path):
    datasets = [[_shifted_pair(0)]]
    config = _tiny_config(
        augment=False,
        epochs=1,
        steps_per_epoch=30,
        batch_pairs=16,
        learning_rate=0.01,
        checkpoint_every=30,
    )
    pairs = prepare_pairs(datasets, patch_size=config.network.patch_size)
    batch = sample_patch_batch(pairs, config, torch.Generator().manual_seed(99))

    def loss_of(network):
        with torch.no_grad():
            descriptors = network(
                torch.cat([batch.left, batch.positive, batch.negative]),
                padding=0,
                normalize_input=False,
            )
        return hinge_loss(*descriptors.chunk(3)).item()

    from crfstereo.cost.mccnn import MCCNNFast

    torch.manual_seed(config.seed)
    before = loss_of(MCCNNFast(config.network))
    trained, _ = train_mccnn(
        datasets, config=config, output=tmp_path / "n.safetensors", progress=False
    )
    assert loss_of(trained) < before


def test_bad_config_and_data():
    with pytest.raises(InputError, match="dataset_kind"):
        PatchTrainingConfig(dataset_kind="sintel")
    with pytest.raises(InputError, match="batch_pairs"):
        PatchTrainingConfig(batch_pairs=0)
    no_truth = StereoSample(torch.rand(3, 20, 30), torch.rand(3, 20, 30), None, None, "x")
    with pytest.raises(InputError, match="ground-truth"):
        prepare_pairs([[no_truth]], patch_size=9)
