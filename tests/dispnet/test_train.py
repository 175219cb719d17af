from __future__ import annotations

import math

import pytest
import torch

from crfstereo.dispnet import (
    DatasetSpec,
    DispNetConfig,
    DispNetCorr1D,
    evaluate_dispnet,
    load_dispnet,
    save_dispnet_weights,
    train_dispnet,
)
from crfstereo.errors import InputError
from crfstereo.training import TrainConfig

TINY = DispNetConfig(max_displacement=4, width_multiplier=0.0625)
SYNTHETIC = DatasetSpec(
    "synthetic", None, {"num_samples": 4, "height": 48, "width": 80, "max_disparity": 12}
)


def _config(tmp_path, **changes):
    options = dict(
        epochs=2,
        batch_size=2,
        crop=(32, 64),
        learning_rate=1e-3,
        seed=0,
        checkpoint_every=100,
        log_every=1,
        output_dir=str(tmp_path / "run"),
        device="cpu",
        monitor="bad3",
    )
    options.update(changes)
    return TrainConfig(**options)


def test_train_dispnet_from_registry_names_and_reload(tmp_path):
    validation = DatasetSpec(
        "synthetic",
        None,
        {"num_samples": 2, "height": 48, "width": 80, "max_disparity": 12, "seed": 7},
    )
    result = train_dispnet(
        _config(tmp_path),
        train_datasets=[SYNTHETIC, SYNTHETIC],
        val_datasets=validation,
        model_config=TINY,
        progress=False,
    )
    assert result.global_step == 8 and result.epochs_completed == 2  # 8 pairs, batch 2
    rows = [row for row in result.log if row["split"] == "val"]
    assert len(rows) == 2 and {"bad1", "bad3", "d1", "epe"} <= set(rows[0])
    assert all(0 <= row["bad3"] <= 100 for row in rows)
    assert "epe_pr1" in result.log[0]

    model = load_dispnet(tmp_path / "run" / "best.pt")
    assert model.config == TINY and not model.training
    left, right = torch.rand(2, 1, 3, 40, 60)
    with torch.no_grad():
        torch.testing.assert_close(model(left, right), result.model.eval()(left, right))

    path = save_dispnet_weights(model, tmp_path / "dispnet.safetensors")
    again = load_dispnet(path)
    with torch.no_grad():
        torch.testing.assert_close(again(left, right), model(left, right))
    half = save_dispnet_weights(model, tmp_path / "half.safetensors", dtype=torch.float16)
    assert half.stat().st_size < 0.6 * path.stat().st_size
    small = load_dispnet(half)
    assert all(p.dtype == torch.float32 for p in small.parameters())
    for ours, theirs in zip(small.parameters(), model.parameters(), strict=True):
        torch.testing.assert_close(ours, theirs.half().float())

    # Resume after the end is a no-op that reproduces the same parameters.
    resumed = train_dispnet(
        _config(tmp_path),
        train_datasets=[SYNTHETIC, SYNTHETIC],
        model_config=TINY,
        resume=True,
        progress=False,
    )
    for key, value in resumed.model.state_dict().items():
        assert torch.equal(value, result.model.state_dict()[key])


def test_evaluate_dispnet_metrics_of_a_perfect_model():
    from crfstereo.data.synthetic import SyntheticStereo

    dataset = SyntheticStereo(num_samples=2, height=32, width=48, max_disparity=8)

    class Oracle(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.anchor = torch.nn.Parameter(torch.zeros(()))
            self.calls = 0

        def forward(self, left, right):
            sample = dataset[self.calls]
            self.calls += 1
            return sample.disparity[None]

    metrics = evaluate_dispnet(Oracle(), dataset)
    assert metrics["bad1"] == 0 and metrics["bad3"] == 0 and math.isclose(metrics["epe"], 0)


def test_load_dispnet_errors(tmp_path):
    with pytest.raises(InputError, match="missing.pt"):
        load_dispnet(tmp_path / "missing.pt")
    from crfstereo.training import save_checkpoint

    save_checkpoint(tmp_path / "other.pt", {"model": {}})
    with pytest.raises(InputError, match="model_config"):
        load_dispnet(tmp_path / "other.pt")
    with pytest.raises(InputError, match="config"):
        train_dispnet(
            _config(tmp_path),
            train_datasets=SYNTHETIC,
            model_config=DispNetConfig(),
            initial_weights=save_dispnet_weights(DispNetCorr1D(TINY), tmp_path / "t.safetensors"),
            progress=False,
        )


@pytest.mark.shared_data
def test_train_dispnet_on_the_real_dev_readers(shared_data, tmp_path):
    # Sparse KITTI LiDAR masks, dense FlyingThings3D and Middlebury of three sizes in one run.
    specs = [
        DatasetSpec("kitti2015", str(shared_data / "kitti2015")),
        DatasetSpec("flyingthings3d", str(shared_data / "flyingthings3d")),
        DatasetSpec("middlebury2003", str(shared_data / "middlebury2003-quarter")),
    ]
    config = _config(tmp_path, epochs=1, crop=(64, 128), log_every=1)
    result = train_dispnet(
        config,
        train_datasets=specs,
        val_datasets=specs[2],
        model_config=TINY,
        progress=False,
        max_val_pairs=1,
    )
    losses = [row["loss"] for row in result.log if "loss" in row]
    assert len(losses) == 3 and all(math.isfinite(loss) for loss in losses)
    assert math.isfinite(result.validation["epe"])


def test_loss_schedule_phases_by_step():
    from crfstereo.dispnet import DEFAULT_LOSS_WEIGHTS, coarse_to_fine_schedule, weights_at

    schedule = coarse_to_fine_schedule(100)
    assert [start for start, _ in schedule] == [0, 25, 50, 75]
    assert weights_at(schedule, 0)[5] == 1.0 and 0 < weights_at(schedule, 0)[0] < 0.25
    assert weights_at(schedule, 24) == weights_at(schedule, 0)
    assert weights_at(schedule, 25)[3] == 1.0 and weights_at(schedule, 50)[2] == 1.0
    assert weights_at(schedule, 99) == DEFAULT_LOSS_WEIGHTS
    with pytest.raises(InputError, match="starting at step 0"):
        weights_at([(5, DEFAULT_LOSS_WEIGHTS)], 6)
    with pytest.raises(InputError, match="total_steps"):
        coarse_to_fine_schedule(2)


def test_train_dispnet_takes_each_steps_loss_weights_from_the_schedule(tmp_path):
    # pr1-only weights in the first phase and pr6-only in the second: each logged loss equals
    # that step's weighted per-scale error, so the phase switch shows in the log
    first, second = (1.0, 0, 0, 0, 0, 0), (0, 0, 0, 0, 0, 1.0)
    result = train_dispnet(
        _config(tmp_path, epochs=1),
        train_datasets=SYNTHETIC,
        model_config=TINY,
        loss_schedule=[(0, first), (1, second)],
        progress=False,
    )
    rows = [row for row in result.log if row["split"] == "train" and "loss" in row]
    assert [row["step"] for row in rows] == [1, 2]
    assert math.isclose(rows[0]["loss"], rows[0]["epe_pr1"], rel_tol=1e-6)
    assert math.isclose(rows[1]["loss"], rows[1]["epe_pr6"], rel_tol=1e-6)
    assert not math.isclose(rows[1]["loss"], rows[1]["epe_pr1"], rel_tol=1e-3)
