"""The photometric term of the CRF training (CRFTrainingConfig.photometric_weight) on tiny
inputs: the expected disparity it warps by, W = 0 changing nothing, the gradient reaching the
CRF and MC-CNN, and a few steps of a run on a folder with left-right masks."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.crf.mean_field import MeanFieldConfig
from crfstereo.data import build_dataset
from crfstereo.data.sample import collate_samples
from crfstereo.errors import InputError
from crfstereo.io import write_kitti_disparity
from crfstereo.losses import disparity_distribution_loss_from_logits
from crfstereo.readout import local_expectation
from crfstereo.training.crf import (
    CRFTrainingConfig,
    StereoCRFNet,
    _loss_fn,
    expected_disparity,
    train_stereo_crf,
)
from crfstereo.training.loop import TrainConfig

LABELS = 8


def _config(tmp_path, **changes):
    loop = TrainConfig(
        epochs=1, batch_size=1, crop=(24, 40), optimizer="adagrad", learning_rate=0.1,
        checkpoint_every=1, log_every=1, output_dir=str(tmp_path / "run"), tensorboard=False,
        seed=0,
    )  # fmt: skip
    config = CRFTrainingConfig(
        num_labels=LABELS,
        crf=MeanFieldConfig(num_iterations=2, unary_scale=10.0),
        crf_epochs=1,
        joint_epochs=0,
        loop=loop,
    )
    return replace(config, **changes)


@pytest.fixture
def folder(tmp_path):
    """Two synthetic pairs as a pseudo-label folder: left/, right/, disparity/ (half the ground
    truth, as sparse labels) and lr_mask/ (the non-occluded pixels)."""
    root = tmp_path / "pseudo"
    data = build_dataset(
        "synthetic", None, num_samples=2, height=28, width=44, max_disparity=LABELS, seed=3
    )
    for folder_name in ("left", "right", "disparity", "lr_mask"):
        (root / folder_name).mkdir(parents=True)
    for index in range(len(data)):
        sample = data[index]
        for view in ("left", "right"):
            array = (getattr(sample, view).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
            Image.fromarray(array).save(root / view / f"p{index}.png")
        disparity = sample.disparity[0].numpy().copy()
        disparity[::2] = np.inf  # every other row unlabelled
        write_kitti_disparity(root / "disparity" / f"p{index}.png", disparity)
        mask = sample.nonoccluded_mask[0].numpy().astype(np.uint8) * 255
        Image.fromarray(mask).save(root / "lr_mask" / f"p{index}.png")
    return root


def _batch(folder, **options):
    dataset = build_dataset("folder", folder, **options)
    return collate_samples([dataset[0]])


def test_expected_disparity_is_the_soft_argmax_or_a_window_around_the_argmax():
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 7, 3, 4, generator=generator, dtype=torch.float64)
    match_mask = torch.ones(1, 7, 1, 4, dtype=torch.bool)
    match_mask[..., 5:, :, 0] = False
    masked = logits.masked_fill(~match_mask, -1e9)
    q = torch.softmax(masked, dim=1)
    labels = torch.arange(7, dtype=torch.float64).view(1, 7, 1, 1)
    torch.testing.assert_close(expected_disparity(masked, match_mask), (q * labels).sum(1, True))
    argmax = masked.argmax(1, keepdim=True).double()
    torch.testing.assert_close(
        expected_disparity(masked, match_mask, radius=1),
        local_expectation(argmax, q, match_mask, radius=1),
    )
    logits = masked.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: expected_disparity(x, match_mask), (logits,))


def test_expected_disparity_over_all_labels_equals_the_all_label_window_of_local_expectation():
    # the fast all-label path against local_expectation's window centred on the middle label,
    # with unmasked logits (the mask renormalises) and a pixel without any match
    generator = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 9, 4, 6, generator=generator, dtype=torch.float64)
    match_mask = torch.arange(9).view(1, 9, 1, 1) <= torch.arange(6).view(1, 1, 1, 6) + 2
    match_mask = match_mask.expand(2, 9, 4, 6).clone()
    match_mask[1, :, 2, 3] = False
    centre = torch.full((2, 1, 4, 6), 4.0, dtype=torch.float64)
    expected = local_expectation(centre, torch.softmax(logits, 1), match_mask, radius=4)
    torch.testing.assert_close(expected_disparity(logits, match_mask), expected)
    assert expected_disparity(logits, match_mask)[1, 0, 2, 3] == 4.0


def test_weight_zero_is_the_supervised_loss_exactly(folder, tmp_path):
    batch = _batch(folder, left_right_mask_dir="lr_mask")
    model = StereoCRFNet(
        _model_network(), MeanFieldConfig(num_iterations=2, unary_scale=10.0), LABELS
    )
    config = _config(tmp_path)
    output = _loss_fn(config)(model, batch)
    assert isinstance(output, torch.Tensor)  # no logged values: the CSV keeps its columns
    logits, match_mask = model(batch["left"], batch["right"])
    expected = disparity_distribution_loss_from_logits(
        logits, batch["disparity"], batch["valid_mask"], kind="pl", entropy_weight=0.1,
        match_mask=match_mask,
    )  # fmt: skip
    assert float(output.detach()) == float(expected.detach())


def _model_network():
    from crfstereo.cost import load_mccnn

    return load_mccnn("mccnn-fast-kitti2012")


def test_the_photometric_term_reaches_the_crf_and_mccnn(folder, tmp_path):
    batch = _batch(folder, left_right_mask_dir="lr_mask")
    model = StereoCRFNet(
        _model_network(), MeanFieldConfig(num_iterations=2, unary_scale=10.0), LABELS
    )
    supervised = _loss_fn(_config(tmp_path))(model, batch).detach()
    total, values = _loss_fn(_config(tmp_path, photometric_weight=0.5))(model, batch)
    assert float(values["supervised"]) == pytest.approx(float(supervised), rel=1e-6)
    assert 0 < float(values["photometric"]) < 1
    assert float(total.detach()) == pytest.approx(
        float(supervised) + 0.5 * float(values["photometric"])
    )
    # the photometric term alone (no labels): its gradient reaches both parts of the network
    unlabelled = {**batch, "disparity": None, "valid_mask": None}
    alone, values = _loss_fn(_config(tmp_path, photometric_weight=1.0))(model, unlabelled)
    assert math.isnan(values["supervised"]) and float(alone.detach()) == float(
        values["photometric"]
    )
    alone.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and torch.count_nonzero(parameter.grad) > 0, name
    # a pair without a mask: the supervised term alone, the photometric column NaN
    plain = _batch(folder)
    loss, values = _loss_fn(_config(tmp_path, photometric_weight=0.5))(model, plain)
    assert math.isnan(values["photometric"]) and float(loss.detach()) == float(values["supervised"])


def _rows(path):
    with open(path, newline="") as stream:
        return [row for row in csv.DictReader(stream) if row.get("loss")]


def test_a_short_run_logs_the_photometric_column_and_weight_zero_matches_the_plain_data(
    folder, tmp_path
):
    masked = build_dataset("folder", folder, left_right_mask_dir="lr_mask")
    plain = build_dataset("folder", folder)
    train_stereo_crf(_config(tmp_path / "plain"), plain, progress=False)
    train_stereo_crf(_config(tmp_path / "zero"), masked, progress=False)
    before, zero = (_rows(tmp_path / name / "run/crf/log.csv") for name in ("plain", "zero"))
    assert [row["loss"] for row in zero] == [row["loss"] for row in before]  # bit for bit
    assert "photometric" not in zero[0]
    config = _config(tmp_path / "photo", photometric_weight=0.5, joint_epochs=1)
    model, results = train_stereo_crf(config, masked, progress=False)
    for stage in ("crf", "joint"):
        rows = _rows(tmp_path / "photo" / f"run/{stage}/log.csv")
        assert len(rows) == 2
        for row in rows:
            photometric, supervised = float(row["photometric"]), float(row["supervised"])
            assert 0 < photometric < 1 and math.isfinite(supervised)
            assert float(row["loss"]) == pytest.approx(supervised + 0.5 * photometric, rel=1e-5)
    assert [result.global_step for result in results] == [2, 2]  # each stage counts its own
    initial = _model_network().state_dict()
    assert any(
        not torch.equal(value, initial[key]) for key, value in model.network.state_dict().items()
    )


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"photometric_weight": -1.0}, "photometric_weight >= 0"),
        ({"photometric_weight": math.inf}, "photometric_weight >= 0"),
        ({"photometric_alpha": 1.5}, "photometric_alpha in"),
        ({"photometric_radius": -1}, "photometric_radius >= 0"),
    ],
)
def test_config_rejects_bad_photometric_settings(options, message):
    with pytest.raises(InputError, match=message):
        CRFTrainingConfig(**options)
