from __future__ import annotations

import csv

import pytest
import torch
from tiny_training import TinyStereoNet, tiny_evaluate, tiny_loss, tiny_samples

from crfstereo.errors import InputError
from crfstereo.training import TrainConfig, load_checkpoint, train


class SimulatedKill(RuntimeError):
    pass


def _config(tmp_path, name, **changes):
    options = {
        "epochs": 3,
        "batch_size": 2,
        "crop": (8, 8),
        "learning_rate": 0.01,
        "optimizer": "adam",
        "seed": 5,
        "checkpoint_every": 2,
        "log_every": 1,
        "output_dir": str(tmp_path / name),
        "device": "cpu",
    }
    options.update(changes)
    return TrainConfig(**options)


def _fresh_model():
    torch.manual_seed(0)
    return TinyStereoNet(dropout=0.3)  # dropout: the resumed run must restore the torch RNG


def _run(config, *, resume=False, callback=None, model=None):
    samples = tiny_samples(10)  # 5 steps per epoch at batch 2
    return train(
        model or _fresh_model(),
        tiny_loss,
        samples,
        config=config,
        val_dataset=tiny_samples(2, seed=9),
        evaluate_fn=tiny_evaluate,
        resume=resume,
        progress=False,
    )


def _assert_same_parameters(first, second):
    first, second = first.state_dict(), second.state_dict()
    assert first.keys() == second.keys()
    for key in first:
        assert torch.equal(first[key], second[key]), key


@pytest.mark.parametrize("kill_at", [7, 10, 11])
def test_killed_and_resumed_run_equals_uninterrupted_run(tmp_path, kill_at):
    # kill_at 7: mid-epoch, one step after a checkpoint (step 7 is replayed); 10: on the last
    # batch of epoch 2 right after its step checkpoint, before validation; 11: first step of
    # epoch 3, right after the epoch-end checkpoint.
    reference = _run(_config(tmp_path, "uninterrupted"))

    config = _config(tmp_path, "killed")
    samples = tiny_samples(10)

    def kill(info):
        if info.global_step == kill_at:
            raise SimulatedKill(f"killed after step {info.global_step}")

    with pytest.raises(SimulatedKill):
        train(
            _fresh_model(),
            tiny_loss,
            samples,
            config=config,
            val_dataset=tiny_samples(2, seed=9),
            evaluate_fn=tiny_evaluate,
            callback=kill,
            progress=False,
        )
    # A fresh process would rebuild the model with other weights and another RNG state.
    torch.manual_seed(123)
    resumed = _run(config, resume=True, model=TinyStereoNet(dropout=0.3))

    assert resumed.global_step == reference.global_step == 15
    _assert_same_parameters(resumed.model, reference.model)
    assert resumed.log == reference.log
    with open(tmp_path / "killed" / "log.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == len(reference.log)
    assert [row["step"] for row in rows] == [str(row["step"]) for row in reference.log]


def test_max_steps_stops_and_resume_continues(tmp_path):
    reference = _run(_config(tmp_path, "uninterrupted"))
    stopped = _run(_config(tmp_path, "stopped", max_steps=8))
    assert stopped.stopped_early and stopped.global_step == 8
    checkpoint = load_checkpoint(tmp_path / "stopped" / "checkpoint.pt")
    assert (checkpoint["epoch"], checkpoint["step_in_epoch"], checkpoint["global_step"]) == (
        1,
        3,
        8,
    )
    resumed = _run(_config(tmp_path, "stopped"), resume=True)
    _assert_same_parameters(resumed.model, reference.model)


def test_checkpoint_contents_and_files(tmp_path):
    result = _run(_config(tmp_path, "run"))
    folder = tmp_path / "run"
    assert {"checkpoint.pt", "last.pt", "best.pt", "log.csv"} <= {p.name for p in folder.iterdir()}
    checkpoint = load_checkpoint(folder / "checkpoint.pt")
    assert TrainConfig.from_dict(checkpoint["config"]) == _config(tmp_path, "run")
    assert (checkpoint["epoch"], checkpoint["step_in_epoch"], checkpoint["global_step"]) == (
        3,
        0,
        15,
    )
    assert not any(key.startswith("module.") for key in checkpoint["model"])
    assert {"torch", "numpy", "python"} <= set(checkpoint["ranks"][0]["rng"])
    best = load_checkpoint(folder / "best.pt")
    epe = [row["epe"] for row in result.log if row["split"] == "val"]
    assert len(epe) == 3
    assert best["best_metric"] == min(epe) == result.best_metric
    assert best["best_epoch"] == epe.index(min(epe))


def test_loss_decreases_on_a_fixed_problem(tmp_path):
    config = _config(
        tmp_path, "fit", epochs=1, batch_size=1, crop=None, learning_rate=0.02, checkpoint_every=99
    )
    torch.manual_seed(0)
    samples = tiny_samples(4) * 10  # 40 steps on the same four pairs
    result = train(TinyStereoNet(), tiny_loss, samples, config=config, progress=False)
    losses = [row["loss"] for row in result.log if "loss" in row]
    assert losses[-1] < 0.7 * losses[0]


def test_data_order_depends_on_seed_and_epoch(tmp_path):
    seen = {}

    def record(model, batch):
        seen.setdefault(config.seed, []).append(tuple(batch["name"]))
        return tiny_loss(model, batch)

    for seed in (1, 2):
        config = _config(tmp_path, f"seed{seed}", seed=seed, epochs=2, batch_size=5)
        train(TinyStereoNet(), record, tiny_samples(10), config=config, progress=False)
    first, second = seen[1], seen[2]
    assert first != second  # another seed, another order
    assert first[:2] != first[2:]  # another epoch, another order
    assert sorted(sum(first[:2], ())) == sorted(f"tiny/{i}" for i in range(10))


@pytest.mark.parametrize("optimizer", ["adagrad", "sgd", "adam"])
def test_each_optimizer_runs(tmp_path, optimizer):
    config = _config(tmp_path, optimizer, optimizer=optimizer, epochs=1)
    result = train(TinyStereoNet(), tiny_loss, tiny_samples(4), config=config, progress=False)
    assert result.global_step == 2


def test_refuses_existing_checkpoint_without_resume(tmp_path):
    config = _config(tmp_path, "run", epochs=1)
    train(TinyStereoNet(), tiny_loss, tiny_samples(4), config=config, progress=False)
    with pytest.raises(InputError, match="resume=True"):
        train(TinyStereoNet(), tiny_loss, tiny_samples(4), config=config, progress=False)


def test_resume_rejects_changed_config(tmp_path):
    train(
        TinyStereoNet(),
        tiny_loss,
        tiny_samples(4),
        config=_config(tmp_path, "run", epochs=1),
        progress=False,
    )
    changed = _config(tmp_path, "run", epochs=2, learning_rate=0.5)
    with pytest.raises(InputError, match="learning_rate"):
        train(
            TinyStereoNet(), tiny_loss, tiny_samples(4), config=changed, resume=True, progress=False
        )


def test_bad_config_values():
    with pytest.raises(InputError, match="optimizer one of adagrad, sgd, adam"):
        TrainConfig(optimizer="rmsprop")
    with pytest.raises(InputError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(InputError, match="crop"):
        TrainConfig(crop=(8,))
    with pytest.raises(InputError, match="unknown"):
        TrainConfig.from_dict({"epoch": 3})


def test_too_few_samples_and_small_images(tmp_path):
    with pytest.raises(InputError, match="at least batch_size"):
        train(
            TinyStereoNet(),
            tiny_loss,
            tiny_samples(1),
            config=_config(tmp_path, "a"),
            progress=False,
        )
    with pytest.raises(InputError, match="crop"):
        train(
            TinyStereoNet(),
            tiny_loss,
            tiny_samples(4),
            config=_config(tmp_path, "b", crop=(64, 64)),
            progress=False,
        )


class _ReaderWithAMissingFile(torch.utils.data.Dataset):
    """A reader's surface: items, plus the ``problems`` of crfstereo.data.PairDataset."""

    def __init__(self, samples) -> None:
        self.samples = samples
        self.problems = {"kitti2015/000001_10": "expected the right view image_3/000001_10.png"}

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index):
        return self.samples[index]


def test_a_training_pair_with_a_missing_file_is_refused_before_the_first_step(tmp_path):
    reader = _ReaderWithAMissingFile(tiny_samples(4))
    nested = torch.utils.data.ConcatDataset(
        [tiny_samples(4), torch.utils.data.Subset(reader, [0, 1])]
    )
    with pytest.raises(InputError, match=r"1 with a file missing: kitti2015/000001_10: expected "
                       r"the right view"):  # fmt: skip
        train(TinyStereoNet(), tiny_loss, nested, config=_config(tmp_path, "a"), progress=False)
    assert not (tmp_path / "a" / "checkpoint.pt").exists()
    reader.problems = {}
    train(TinyStereoNet(), tiny_loss, nested, config=_config(tmp_path, "b"), progress=False)


def test_non_finite_loss_raises(tmp_path):
    def bad_loss(model, batch):
        return model(batch["left"], batch["right"]).sum() * float("nan")

    with pytest.raises(FloatingPointError, match="loss is nan"):
        train(
            TinyStereoNet(),
            bad_loss,
            tiny_samples(4),
            config=_config(tmp_path, "nan"),
            progress=False,
        )


def test_learning_rate_milestones(tmp_path):
    config = _config(tmp_path, "lr", epochs=2, lr_milestones=(3, 6), lr_gamma=0.1)
    result = train(TinyStereoNet(), tiny_loss, tiny_samples(10), config=config, progress=False)
    rates = [row["learning_rate"] for row in result.log if "learning_rate" in row]
    expected = [0.01] * 3 + [0.001] * 3 + [0.0001] * 4
    assert rates == pytest.approx(expected)


def test_resume_may_change_the_learning_rate_schedule(tmp_path):
    # 5 steps an epoch; the first epoch runs at 0.01, the resumed one decays from step 5 on.
    first = _config(tmp_path, "decay", epochs=1, learning_rate=0.01)
    train(TinyStereoNet(), tiny_loss, tiny_samples(10), config=first, progress=False)
    decayed = _config(tmp_path, "decay", epochs=2, lr_milestones=(5,), lr_gamma=0.1)
    with pytest.warns(UserWarning, match=r"new learning-rate schedule \(lr_gamma: .*from step 5"):
        result = train(
            TinyStereoNet(),
            tiny_loss,
            tiny_samples(10),
            config=decayed,
            resume=True,
            progress=False,
        )
    rates = [row["learning_rate"] for row in result.log if "learning_rate" in row]
    assert rates == pytest.approx([0.01] * 5 + [0.001] * 5)


def test_frozen_parameters_stay_fixed(tmp_path):
    model = TinyStereoNet()
    model.features.requires_grad_(False)
    before = model.features.weight.clone()
    train(
        model,
        tiny_loss,
        tiny_samples(4),
        config=_config(tmp_path, "frozen", epochs=1),
        progress=False,
    )
    assert torch.equal(model.features.weight, before)


def test_resuming_a_finished_max_steps_run_takes_no_step(tmp_path):
    first = _run(_config(tmp_path, "stopped", max_steps=4))
    again = _run(_config(tmp_path, "stopped", max_steps=4), resume=True)
    assert again.global_step == first.global_step == 4
    _assert_same_parameters(again.model, first.model)


def test_worker_processes_give_the_same_result(tmp_path):
    reference = _run(_config(tmp_path, "main_process", epochs=2))
    with_workers = _run(_config(tmp_path, "workers", epochs=2, num_workers=2))
    _assert_same_parameters(with_workers.model, reference.model)
